"""Per-episode bookkeeping shared by both training modes.

Each agent's :class:`AgentEpisodeCallback` reports its own side of an episode (loss, actions);
when every learning agent has reported episode e, :class:`EpisodeRecorder` writes the metrics row,
the line's TensorBoard curves, the progress bar, "best" models and checkpoints.

An OSError while writing (a full disk) does not escape into the agents' learning loops: the
recorder keeps it in ``io_error`` and asks every agent to stop, so the trainer can end the run
with one line and the last complete checkpoint intact.
"""

from __future__ import annotations

import shutil
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.callbacks import BaseCallback

from gantry_sb3.learning.rundir import (
    Checkpoint,
    MetricsWriter,
    RunDirectory,
    save_models_atomic,
)
from gantry_sb3.sim import LineStats


@dataclass
class _Pending:
    stats: LineStats | None = None
    losses: dict[int, float] = field(default_factory=dict)


class EpisodeRecorder:
    """Writes one metrics row per episode once all learning agents have reported it."""

    def __init__(
        self,
        run: RunDirectory,
        models: Sequence[BaseAlgorithm],
        n_loaders: int,
        *,
        target_episodes: int,
        start_episode: int = 0,
        best_window: int = 10,
        tie_break_actions: bool = False,
        checkpoint_every: int = 50,
        save_replay: bool = False,
        best_state: dict[str, Any] | None = None,
        epsilon: Callable[[], float] = lambda: float("nan"),
        on_episode: Callable[[int, dict[str, Any]], None] | None = None,
        validate: Callable[[], float] | None = None,
        validate_every: int = 50,
        validate_when: Callable[[], bool] = lambda: True,
        tensorboard: bool = True,
    ) -> None:
        self.run = run
        self.models = list(models)
        self.n_loaders = n_loaders
        self.target = target_episodes
        self.episode = start_episode  # episodes completed and recorded
        self.window = best_window
        self.tie_break_actions = tie_break_actions
        self.checkpoint_every = checkpoint_every
        self.save_replay = save_replay
        self.epsilon = epsilon
        self.on_episode = on_episode
        # With a validator, best.zip is the best validated model, not the best moving average.
        self.validate = validate
        self.validate_every = validate_every
        # Whether the models are worth validating yet (alternating mode: each has had its first
        # turn); the last episode's validation runs regardless, so best.zip always exists.
        self.validate_when = validate_when
        self.last_validation: tuple[int, float] | None = None  # (episode, throughput per hour)
        best = best_state or {}
        # None: not reached yet (a checkpoint before the first moving average)
        score, actions = best.get("best_score"), best.get("best_actions")
        self.best_score = float(score) if score is not None else -np.inf
        self.best_actions = float(actions) if actions is not None else np.inf
        self.best_episode = int(best.get("best_episode", -1))
        self.recent: deque[tuple[float, float]] = deque(
            (tuple(r) for r in best.get("recent") or []), maxlen=best_window
        )
        self.stop_requested = False
        # (what was being written, the error): set instead of raising, see the module docstring
        self.io_error: tuple[str, OSError] | None = None
        self._expected: set[int] = set(range(len(self.models)))
        self._pending: dict[int, _Pending] = {}
        self._lock = threading.Lock()
        self._start = time.perf_counter()
        self._wall_offset = float(best.get("wall_seconds", 0.0) or 0.0)
        self._writing = ""
        self.metrics = MetricsWriter(
            run.metrics_path, n_loaders, keep_episodes=start_episode if start_episode else None
        )
        self._tb = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(run.tensorboard / "line"))

    def expect(self, agents: set[int]) -> None:
        """Which agents report the coming episodes (alternating mode: only the learner)."""
        self._expected = set(agents)

    @property
    def done(self) -> bool:
        return self.episode >= self.target

    @property
    def wall_seconds(self) -> float:
        return self._wall_offset + time.perf_counter() - self._start

    def report(self, agent: int, episode: int, stats: LineStats | None, loss: float) -> None:
        """Agent ``agent`` saw the end of its ``episode``-th episode (0-based, of this run)."""
        with self._lock:
            if self.io_error is not None:
                return
            p = self._pending.setdefault(episode, _Pending())
            if stats is not None and p.stats is None:
                p.stats = stats
            p.losses[agent] = loss
            while self.episode in self._pending:
                q = self._pending[self.episode]
                if q.stats is None or not self._expected <= set(q.losses):
                    break
                del self._pending[self.episode]
                try:
                    self._record(q)
                except OSError as exc:
                    self.io_error = (self._writing, exc)
                    self.stop_requested = True
                    break

    def _record(self, p: _Pending) -> None:
        assert p.stats is not None
        st = p.stats
        e = self.episode + 1
        hours = st.sim_time / 3600.0 if st.sim_time else 1.0
        row: dict[str, Any] = {
            "episode": e,
            "throughput_per_hour": round(st.throughput_per_hour, 4),
            "finished": st.finished,
            "destroyed": st.destroyed,
            "epsilon": round(self.epsilon(), 6),
            "wall_seconds": round(self.wall_seconds, 2),
        }
        actions_total = 0.0
        for i in range(self.n_loaders):
            n_act = sum(st.actions[i].values())
            actions_total += n_act / hours
            row[f"actions_{i}"] = n_act
            row[f"blocked_seconds_{i}"] = round(st.blocked_time[i], 3)
            row[f"invalid_{i}"] = st.invalid[i]
            loss = p.losses.get(i, float("nan"))
            row[f"loss_{i}"] = "" if np.isnan(loss) else round(loss, 6)
        self._writing = str(self.run.metrics_path)
        self.metrics.write(row)
        self.episode = e  # the row is written: episode e is recorded
        if self._tb is not None:
            tb = self._tb
            tb.add_scalar("line/throughput_per_hour", st.throughput_per_hour, e)
            tb.add_scalar("line/finished", st.finished, e)
            tb.add_scalar("line/epsilon", row["epsilon"], e)
            for i in range(self.n_loaders):
                tb.add_scalar(
                    f"line/actions_per_hour/loader_{i}", sum(st.actions[i].values()) / hours, e
                )
                tb.add_scalar(f"line/blocked_seconds/loader_{i}", st.blocked_time[i], e)
            tb.flush()
        self.recent.append((st.throughput_per_hour, actions_total))
        if self.validate is None:
            self._maybe_save_best(e)
        elif self.done or (e % self.validate_every == 0 and self.validate_when()):
            self._validate(e)
        if e % self.checkpoint_every == 0 and not self.done:
            self.checkpoint()
        if self.on_episode is not None:
            self.on_episode(e, row)
        if self.done:
            self.stop_requested = True

    def _maybe_save_best(self, e: int) -> None:
        if len(self.recent) < min(self.window, self.target):
            return
        score = float(np.mean([t for t, _ in self.recent]))
        actions = float(np.mean([a for _, a in self.recent]))
        better = score > self.best_score or (
            self.tie_break_actions and score == self.best_score and actions < self.best_actions
        )
        if better:
            self._save_best(score, actions, e)

    def _validate(self, e: int) -> None:
        """Validate the current models; keep them as best if no earlier validation beat them."""
        assert self.validate is not None
        score = float(self.validate())
        self.last_validation = (e, score)
        if self._tb is not None:
            self._tb.add_scalar("line/validated_throughput_per_hour", score, e)
            self._tb.flush()
        # Ties take the later model: it plays the validation alike after more training. A
        # rule-anchored learner validates alike all run, and its model of episode 50 fell 4%
        # below its final one on 50 other episodes (g3-stoch-fail, g3-stoch-overhead).
        if score >= self.best_score:
            self._save_best(score, np.inf, e)

    def _save_best(self, score: float, actions: float, e: int) -> None:
        self._writing = "the best models"
        save_models_atomic(
            [(model, self.run.model_path(i, "best")) for i, model in enumerate(self.models)]
        )
        # Only once every agent's best.zip is in place: the state names their episode.
        self.best_score, self.best_actions, self.best_episode = score, actions, e

    def state(self) -> dict[str, Any]:
        return {
            "episode": self.episode,
            "epsilon": self.epsilon(),
            "best_score": self.best_score if np.isfinite(self.best_score) else None,
            "best_actions": self.best_actions if np.isfinite(self.best_actions) else None,
            "best_episode": self.best_episode,
            "recent": list(self.recent),
            "wall_seconds": self.wall_seconds,
            "num_timesteps": [int(m.num_timesteps) for m in self.models],
        }

    def checkpoint(self, extra: dict[str, Any] | None = None) -> None:
        """Every model (and replay buffer), a copy of the best models, and state.json, written
        as one unit (see :meth:`RunDirectory.write_checkpoint`)."""
        state = self.state()
        state["save_replay"] = self.save_replay
        state.update(extra or {})
        state = {
            k: (None if isinstance(v, float) and not np.isfinite(v) else v)
            for k, v in state.items()
        }

        def write_files(cp: Checkpoint) -> None:
            for i, model in enumerate(self.models):
                model.save(cp.model_path(i))
                if self.save_replay and hasattr(model, "save_replay_buffer"):
                    model.save_replay_buffer(cp.replay_path(i))
                best, copy = self.run.model_path(i, "best"), cp.best_path(i)
                if self.best_episode > 0 and best.is_file() and copy is not None:
                    shutil.copyfile(best, copy)

        self._writing = f"a checkpoint in {self.run.root}"
        self.run.write_checkpoint(state, write_files)

    def save_final(self) -> None:
        saves = [(m, self.run.model_path(i, "final")) for i, m in enumerate(self.models)]
        if self.best_episode < 0:  # too few episodes for a moving average: best = final
            saves += [(m, self.run.model_path(i, "best")) for i, m in enumerate(self.models)]
        self._writing = "the final models"
        save_models_atomic(saves)

    def close(self) -> None:
        try:
            self.metrics.close()
        finally:
            if self._tb is not None:
                self._tb.close()


class AgentEpisodeCallback(BaseCallback):
    """Reports an agent's episodes to the recorder; stops ``learn`` when training is over.

    Also logs per-agent curves to the model's own logger (its TensorBoard run): episode reward
    and the frequency of each action.
    """

    def __init__(
        self,
        agent: int,
        recorder: EpisodeRecorder,
        action_names: Sequence[str],
        first_episode: int = 0,
        should_stop: Callable[[], bool] | None = None,
        fault: Callable[[int, int], None] | None = None,
    ) -> None:
        super().__init__()
        self.fault = fault  # test hook: called as fault(agent, num_timesteps) on every step
        self.agent = agent
        self.recorder = recorder
        self.action_names = list(action_names)
        self.episode = first_episode
        self.should_stop = should_stop or (lambda: False)
        self._counts = np.zeros(len(self.action_names), dtype=np.int64)
        self._reward = 0.0
        self._losses: list[float] = []
        self._n_updates = -1

    def _on_step(self) -> bool:
        if self.fault is not None:
            self.fault(self.agent, self.num_timesteps)
        loc = self.locals
        actions = loc.get("actions")
        if actions is not None:
            a = int(np.asarray(actions).reshape(-1)[0])
            if 0 <= a < len(self._counts):
                self._counts[a] += 1
        rewards = loc.get("rewards")
        if rewards is not None:
            self._reward += float(np.asarray(rewards).reshape(-1)[0])
        n_updates = getattr(self.model, "_n_updates", 0)
        if n_updates != self._n_updates:
            if self._n_updates >= 0:
                loss = self.model.logger.name_to_value.get("train/loss")
                if loss is not None:
                    self._losses.append(float(loss))
            self._n_updates = n_updates
        dones = loc.get("dones")
        if dones is not None and bool(np.asarray(dones).reshape(-1)[0]):
            info = loc["infos"][0]
            if getattr(info.get("episode_stats"), "dropped", False):
                # An external simulator abandoned it: truncated, learned from, not counted.
                self._counts[:] = 0
                self._reward = 0.0
                self._losses.clear()
                return self._go_on()
            total = max(int(self._counts.sum()), 1)
            for name, c in zip(self.action_names, self._counts, strict=True):
                self.logger.record(f"actions/{name}", float(c) / total)
            self.logger.record("rollout/episode_reward", self._reward)
            loss = float(np.mean(self._losses)) if self._losses else float("nan")
            self.recorder.report(self.agent, self.episode, info.get("episode_stats"), loss)
            self.episode += 1
            self._counts[:] = 0
            self._reward = 0.0
            self._losses.clear()
        return self._go_on()

    def _go_on(self) -> bool:
        """False stops ``learn``. SB3 stops before it has finished the step it just took, so the
        step is finished here as SB3 would have (stored, counted, the model's ``_on_step``): a
        later ``learn`` (the alternating mode's next turn) goes on from the step's new
        observation, not from a stale one, and nothing played is lost."""
        if not (self.recorder.stop_requested or self.should_stop()):
            return True
        loc = self.locals
        if "new_obs" not in loc:
            return False
        model = self.model
        dones = loc["dones"]
        if bool(dones[0]) and loc["infos"][0].get("episode_stats") is None:
            return False  # cut short by the stop itself (the line closed): not a step it played
        if "replay_buffer" in loc:  # off-policy: as in OffPolicyAlgorithm.collect_rollouts
            model._update_info_buffer(loc["infos"], dones)
            model._store_transition(
                loc["replay_buffer"],
                loc["buffer_actions"],
                loc["new_obs"],
                loc["rewards"],
                dones,
                loc["infos"],
            )
            model._on_step()
            model._episode_num += int(np.sum(dones))
        else:  # on-policy: the unfinished rollout is dropped; go on from the new observation
            model._last_obs = loc["new_obs"]
            model._last_episode_starts = dones
        return False
