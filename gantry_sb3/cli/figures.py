"""Figures of training runs, as in the study (``gantry-sb3 plot RUN [RUN ...]``).

``training_throughput.png``
    Throughput per training episode (faint) and its 50-episode moving average, with a dotted
    line at the episode where the "best" models were saved; the runs overlaid.
``deliveries.png``
    Seconds between consecutive deliveries at Conveyor_Out over the first 600 s of a greedy
    validation episode, one series per run, FIFO on the same line as the reference.
``actions_<run>.png``
    Share of each local action per agent: from the replay memory if every agent saved one
    (``--save-replay``, the study's figure), else counted in a greedy validation of 2 × 2 h.

Validation is greedy and masked, with episode seeds ``seed, seed+1, ...`` (as in
:mod:`gantry_sb3.learning.evaluation`). A single-agent run (``training.sarl``) is stepped on its own
:class:`~gantry_sb3.wrappers.GlobalView`, whose episode seeds are drawn from ``seed``, so on a
line with failures its episodes differ from FIFO's. Runs without the chosen model zips get
only the training curve (with a warning).

The figures render with matplotlib's Agg canvas, never pyplot, so no display and no global
state are touched. Heavy imports (matplotlib, torch) are made inside the functions.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from gantry_sb3.config.files import ConfigError
from gantry_sb3.learning.players import accepts_masks
from gantry_sb3.learning.rundir import RunDirectory, read_metrics

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from gantry_sb3.cli.options import Which
    from gantry_sb3.config.run import RunConfig
    from gantry_sb3.sim import LineConfig

TRAINING_WINDOW = 50  # episodes of the moving average (the study's)
DELIVERY_SECONDS = 600.0  # the study's window on a validation episode
VALIDATION_EPISODES = 2
VALIDATION_HOURS = 2.0


class MissingModelsError(ConfigError):
    """A run lacks the model zips to validate (its training curve can still be drawn)."""


@dataclass(frozen=True)
class TrainingRun:
    """A run directory's config and training curve."""

    name: str
    run: RunDirectory
    config: RunConfig
    episodes: np.ndarray
    throughput: np.ndarray
    best_episode: int | None  # None: no "best" saved from a moving average

    @property
    def n_agents(self) -> int:
        return self.config.n_agents


@dataclass(frozen=True)
class ActionCounts:
    """How often each agent chose each of its actions, and where the counts come from."""

    per_agent: list[dict[str, int]]  # per loader: action name -> count, in action order
    source: str
    single_agent: bool = False  # one model decided for every loader


@dataclass(frozen=True)
class Validation:
    deliveries: list[float]  # delivery times (s) of the first validation episode
    actions: ActionCounts


# ---- reading runs -----------------------------------------------------------------------------
def load_training_run(path: Path, name: str | None = None) -> TrainingRun:
    """Config, metrics and best episode of a run directory; ConfigError if it is not one."""
    from gantry_sb3.config.run import run_config_from_file

    if not path.is_dir():
        raise ConfigError(f"{path} is not a run directory (no such directory)")
    run = RunDirectory(path)
    missing = [p.name for p in (run.config_path, run.metrics_path) if not p.is_file()]
    if missing:
        raise ConfigError(f"{path} is not a run directory (no {' or '.join(missing)})")
    config = run_config_from_file(run.config_path)
    try:
        rows = read_metrics(run.metrics_path)
        episodes = np.array([r["episode"] for r in rows], dtype=int)
        throughput = np.array([r["throughput_per_hour"] for r in rows], dtype=float)
    except (KeyError, ValueError) as exc:
        raise ConfigError(f"{run.metrics_path}: unreadable ({exc})") from exc
    if len(rows) == 0:
        raise ConfigError(f"{run.metrics_path} has no episodes")
    return TrainingRun(
        name=name or path.name,
        run=run,
        config=config,
        episodes=episodes,
        throughput=throughput,
        best_episode=_best_episode(run),
    )


def _best_episode(run: RunDirectory) -> int | None:
    try:
        best = int(run.read_state().get("best_episode", -1))
    except (OSError, ValueError, TypeError):
        return None
    # -1 or 0: too few episodes for a moving average, "best" is just the final model
    return best if best > 0 else None


def run_labels(paths: Sequence[Path]) -> list[str]:
    """Directory names, or parent/name where names repeat (they name files and legends)."""
    names = [p.resolve().name for p in paths]
    if len(set(names)) == len(names):
        return names
    return [f"{p.resolve().parent.name}/{p.resolve().name}" for p in paths]


def moving_average(values: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` values (shorter at the start, so no gap)."""
    c = np.concatenate(([0.0], np.cumsum(values, dtype=float)))
    i = np.arange(1, len(values) + 1)
    lo = np.maximum(i - window, 0)
    return (c[i] - c[lo]) / (i - lo)


def delivery_intervals(deliveries: Sequence[float], until: float) -> tuple[np.ndarray, np.ndarray]:
    """Delivery times up to ``until`` from the second on, and the seconds since the previous."""
    t = np.asarray([d for d in deliveries if d <= until], dtype=float)
    return t[1:], np.diff(t)


# ---- validation -------------------------------------------------------------------------------
def _load_models(tr: TrainingRun, which: Which) -> list[Any]:
    from gantry_sb3.learning.models import load_model

    paths = [tr.run.model_path(i, which.value) for i in range(tr.n_agents)]
    missing = [str(p.relative_to(tr.run.root)) for p in paths if not p.is_file()]
    if missing:
        raise MissingModelsError(f"{tr.run.root} has no {' and no '.join(missing)}")
    try:
        return [load_model(tr.config.agent.algo, p) for p in paths]
    except Exception as exc:  # a zip SB3 cannot read: say which one, no traceback
        raise ConfigError(f"cannot load the models of {tr.run.root}: {exc}") from exc


def _counts_by_name(names: Sequence[str], counts: Counter[int]) -> dict[str, int]:
    by_name = {n: counts[k] for k, n in enumerate(names)}
    if counts[-1]:  # unmasked models may choose actions outside the loader's area
        by_name["outside area"] = counts[-1]
    return by_name


def _validate_per_loader(
    tr: TrainingRun, models: Sequence[Any], episodes: int, hours: float, seed: int
) -> tuple[list[float], list[Counter[int]]]:
    from gantry_sb3.learning.evaluation import run_episodes
    from gantry_sb3.learning.players import ModelCoPlayer, PerLoader

    class CountingCoPlayer(ModelCoPlayer):
        """A greedy model co-player that also counts its local actions."""

        def __init__(self, model: Any, loader: int) -> None:
            super().__init__(model, loader, tr.config.env, deterministic=True)
            self.counts: Counter[int] = Counter()

        def decide(self, line: Any, loader: int) -> int:
            action = super().decide(line, loader)
            assert self.decision is not None  # set by decide
            self.counts[self.decision.actions.to_local(action)] += 1
            return action

    players = [CountingCoPlayer(m, i) for i, m in enumerate(models)]
    ev = run_episodes(tr.config.line, PerLoader(players), episodes, hours, seed)
    return ev.episodes[0].deliveries, [p.counts for p in players]


def _validate_global_view(
    tr: TrainingRun, model: Any, episodes: int, hours: float, seed: int
) -> tuple[list[float], list[Counter[int]]]:
    from gantry_sb3.wrappers import GlobalView
    from gantry_sb3.wrappers.restrictions import LocalActions

    env_config = tr.config.env.model_copy(update={"episode_minutes": hours * 60.0})
    env = GlobalView(tr.config.line, env_config)
    local = [LocalActions(env.line, i) for i in range(env.n_loaders)]
    counts: list[Counter[int]] = [Counter() for _ in local]
    masks = accepts_masks(model)
    first: list[float] | None = None
    for ep in range(episodes):
        obs, _ = env.reset(seed=seed + ep)
        while (j := env.requesting_loader) >= 0:
            kw = {"action_masks": env.action_masks()} if masks else {}
            action = int(np.asarray(model.predict(obs, deterministic=True, **kw)[0]).item())
            counts[j][local[j].to_local(action)] += 1
            obs, *_ = env.step(action)
        if first is None:
            first = list(env.line.stats().deliveries)
    return first or [], counts


def _replay_counts(tr: TrainingRun, names: list[list[str]]) -> ActionCounts | None:
    """Action counts in every agent's saved replay memory, None unless all have one."""
    paths = [tr.run.replay_path(i) for i in range(tr.n_agents)]
    # A single agent's replay holds global actions of every loader: not split here.
    if tr.config.training.sarl or not all(p.is_file() for p in paths):
        return None
    from stable_baselines3.common.save_util import load_from_pkl

    per_agent = []
    sizes = []
    for i, p in enumerate(paths):
        buffer = load_from_pkl(p)
        n = buffer.buffer_size if buffer.full else buffer.pos
        actions = np.asarray(buffer.actions[:n]).reshape(-1).astype(int)
        per_agent.append(_counts_by_name(names[i], Counter(actions.tolist())))
        sizes.append(n)
    return ActionCounts(per_agent, f"replay memory, last {' / '.join(map(str, sizes))} transitions")


def _local_action_names(line_config: LineConfig) -> list[list[str]]:
    from gantry_sb3.sim import Line
    from gantry_sb3.wrappers.restrictions import LocalActions

    line = Line(line_config)
    return [LocalActions(line, i).names for i in range(line.n_loaders)]


def validate(
    tr: TrainingRun,
    which: Which,
    seed: int,
    episodes: int = VALIDATION_EPISODES,
    hours: float = VALIDATION_HOURS,
) -> Validation:
    """Greedy validation of the run's models; MissingModelsError without their zips."""
    models = _load_models(tr, which)
    if tr.config.training.sarl:
        deliveries, counts = _validate_global_view(tr, models[0], episodes, hours, seed)
    else:
        deliveries, counts = _validate_per_loader(tr, models, episodes, hours, seed)
    names = _local_action_names(tr.config.line)
    actions = _replay_counts(tr, names) or ActionCounts(
        [_counts_by_name(names[i], c) for i, c in enumerate(counts)],
        f"greedy {which.value} model{'' if len(models) == 1 else 's'}, "
        f"{episodes} × {hours:g} h, seed {seed}",
        single_agent=tr.config.training.sarl,
    )
    return Validation(deliveries, actions)


def fifo_deliveries(line_config: LineConfig, seed: int) -> list[float]:
    from gantry_sb3.learning.evaluation import run_episodes
    from gantry_sb3.sim import FifoController

    ev = run_episodes(line_config, FifoController(), 1, DELIVERY_SECONDS / 3600.0, seed)
    return ev.episodes[0].deliveries


# ---- figures ----------------------------------------------------------------------------------
def _figure(width: float = 10.0, height: float = 5.5, ncols: int = 1) -> tuple[Figure, Any]:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(1, ncols, sharey=True, squeeze=False)[0]
    for ax in axes:
        ax.grid(True, alpha=0.3)
    return fig, axes


def plot_training(runs: Sequence[TrainingRun], path: Path) -> Figure:
    from matplotlib.ticker import MaxNLocator

    fig, (ax,) = _figure()
    for tr in runs:
        (raw,) = ax.plot(tr.episodes, tr.throughput, lw=0.5, alpha=0.25)
        color = raw.get_color()
        average = moving_average(tr.throughput, TRAINING_WINDOW)
        ax.plot(tr.episodes, average, color=color, lw=1.8, label=tr.name)
        if tr.best_episode is not None:
            ax.axvline(tr.best_episode, color=color, ls=":", lw=1.2)
            at = np.flatnonzero(tr.episodes == tr.best_episode)
            if at.size:
                ax.plot(tr.best_episode, average[at[0]], "v", color=color, ms=8,
                        label=f'{tr.name}: "best" saved at episode {tr.best_episode}')  # fmt: skip
    ax.xaxis.set_major_locator(MaxNLocator(integer=True))
    ax.set_xlabel("training episode")
    ax.set_ylabel("throughput (parts/h)")
    ax.set_ylim(bottom=0)
    ax.set_title(
        f"Training throughput ({TRAINING_WINDOW}-episode moving average; faint: per episode)"
    )
    ax.legend(loc="lower right")
    fig.savefig(path, dpi=120)
    return fig


def _delivered(deliveries: Sequence[float]) -> str:
    n = sum(d <= DELIVERY_SECONDS for d in deliveries)
    return f"{n} deliver{'y' if n == 1 else 'ies'} in {DELIVERY_SECONDS:g} s"


def plot_deliveries(
    series: Sequence[tuple[str, Sequence[float]]],
    references: Sequence[tuple[str, Sequence[float]]],
    path: Path,
    seed: int,
) -> Figure:
    fig, (ax,) = _figure()
    styles = [
        *({"marker": "o^Dv<>"[k % 6], "ls": "-", "ms": 4.0} for k in range(len(series))),
        *({"marker": "s", "ls": "--", "ms": 3.0, "color": "0.45"} for _ in references),
    ]
    for (label, deliveries), style in zip([*series, *references], styles, strict=True):
        t, gap = delivery_intervals(deliveries, DELIVERY_SECONDS)
        (line,) = ax.plot(t, gap, lw=1.0, label=f"{label}, {_delivered(deliveries)}", **style)
        if deliveries and deliveries[0] <= DELIVERY_SECONDS:
            # The first delivery has no predecessor: a tick on the time axis shows the settling.
            ax.plot(deliveries[0], 0, "|", ms=16, mew=2, color=line.get_color(), clip_on=False)
    ax.set_xlim(0, DELIVERY_SECONDS)
    ax.set_ylim(bottom=0)
    ax.set_xlabel("delivery time at Conveyor_Out (s)   (| on the axis: first delivery)")
    ax.set_ylabel("seconds since the previous delivery")
    ax.set_title(
        f"Time between deliveries of finished workpieces, first {DELIVERY_SECONDS:g} s "
        f"of a greedy validation episode (seed {seed})"
    )
    fig.legend(loc="outside lower center", ncols=min(3, len(styles)))
    fig.savefig(path, dpi=120)
    return fig


def plot_actions(name: str, counts: ActionCounts, path: Path) -> Figure:
    n = len(counts.per_agent)
    fig, axes = _figure(width=max(6.0, 5.0 * n), height=5.0, ncols=n)
    for i, (ax, by_name) in enumerate(zip(axes, counts.per_agent, strict=True)):
        total = sum(by_name.values())
        share = [100.0 * c / total if total else 0.0 for c in by_name.values()]
        bars = ax.bar(list(by_name), share, color=f"C{i}")
        ax.bar_label(bars, labels=[f"{s:.1f}" for s in share], fontsize=8)
        ax.tick_params(axis="x", labelrotation=45)
        for label in ax.get_xticklabels():
            label.set_horizontalalignment("right")
        who = f"loader {i + 1}" if counts.single_agent else f"agent {i} (loader {i + 1})"
        ax.set_title(f"{who}: {total} actions")
        if i == 0:
            ax.set_ylabel("share of the agent's actions (%)")
    fig.suptitle(f"Action frequency, {name} ({counts.source})")
    fig.savefig(path, dpi=120)
    return fig
