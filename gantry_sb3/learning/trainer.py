"""Independent learning: one model per loader, threaded or alternating.

threaded (the study's setting)
    Every agent runs its own, unmodified SB3 ``learn()`` in its own thread, on its own
    :class:`~gantry_sb3.wrappers.AgentView`. The views share one line and hand the turn to
    whichever loader requests next, so exactly one thread runs at a time and a fixed seed gives
    the same learning curves on every run. ε is shared by all agents.
alternating
    One thread. Each agent has its own line on which the other loaders are played by the other
    agents' current models; the agents take turns learning K episodes each. With a guide
    rule, a loader whose model has not yet had its warm-up is played by the rule.

Both write the same run directory (see :mod:`gantry_sb3.learning.rundir`). A new run writes a
checkpoint at episode 0, before its first step, so a run killed at any moment can be resumed.

With an external simulator (``external``, an :class:`~gantry_sb3.sim.external.ExternalLink`
that a transport feeds) the views' lines are :class:`~gantry_sb3.sim.external.ExternalLine`
objects and everything else is the same: the budget counts the twin's ``sim_end`` calls (a
dropped episode is truncated and not counted); in the alternating mode each agent's line runs
the twin's episodes of its turn and is parked between turns (see that module).
"""

from __future__ import annotations

import contextlib
import filecmp
import functools
import shutil
import threading
import traceback
from collections.abc import Callable
from typing import Any

import torch
from stable_baselines3.common.base_class import BaseAlgorithm
from stable_baselines3.common.monitor import Monitor

from gantry_sb3.config.files import ConfigError
from gantry_sb3.config.run import RunConfig
from gantry_sb3.learning.models import build_model, fit_to_budget, load_model
from gantry_sb3.learning.players import ModelCoPlayer, RuleUntilLearning
from gantry_sb3.learning.recorder import AgentEpisodeCallback, EpisodeRecorder
from gantry_sb3.learning.rundir import (
    Checkpoint,
    RunDirectory,
    atomic_write,
    atomic_write_text,
)
from gantry_sb3.learning.vec_env import ViewVecEnv
from gantry_sb3.sim.backend import Controller
from gantry_sb3.sim.external import ExternalLine, ExternalLink
from gantry_sb3.wrappers import AgentView, GlobalView, SharedLine, run_threads
from gantry_sb3.wrappers.decision import RuleAdvisor

# Seeds of the validations during training: apart from `evaluate`'s (10,000 on), so the final
# validation judges on episodes the selection never saw.
VALIDATION_SEED = 1_000_000
# learn() runs until the episode budget stops it through the callback.
_UNBOUNDED_STEPS = 10**12


class TrainingError(RuntimeError):
    """An agent's thread failed; the message carries its traceback."""


class TrainingIOError(TrainingError):
    """Writing the run failed (a full disk): one line, naming the last complete checkpoint."""


class TrainingInterrupted(KeyboardInterrupt):
    """Ctrl-C (or a stop request): the run was checkpointed and can be resumed."""


def _vec(env: Any) -> ViewVecEnv:
    return ViewVecEnv([lambda: Monitor(env)])


def _learning(model: BaseAlgorithm) -> Callable[[], bool]:
    """Whether ``model`` has begun to learn: its warm-up (``learning_starts``) is over."""
    return lambda: model.num_timesteps > getattr(model, "learning_starts", 0)


class Trainer:
    """Trains the agents of one run; ``run()`` returns when the budget is spent."""

    def __init__(
        self,
        cfg: RunConfig,
        run: RunDirectory,
        *,
        resume: bool = False,
        on_episode: Callable[[int, dict[str, Any]], None] | None = None,
        fault: Callable[[int, int], None] | None = None,
        external: ExternalLink | None = None,
    ) -> None:
        self.cfg = cfg
        self.run_dir = run
        self.resume = resume
        self.on_episode = on_episode
        self.fault = fault  # test hook: called as fault(agent, step) in the agents' callbacks
        self._stop = threading.Event()
        n_agents = 1 if cfg.training.sarl else len(cfg.line.loaders)
        # Checked whole before anything is written; None: the run stopped before its first
        # checkpoint and recorded no episode, so it starts again from episode 0.
        self.checkpoint: Checkpoint | None = run.verify_checkpoint(n_agents) if resume else None
        self.resume = self.checkpoint is not None
        self.state: dict[str, Any] = dict(self.checkpoint.state) if self.checkpoint else {}
        self.start_episode = int(self.state.get("episode", 0))
        self.external = external
        if external is not None:
            if cfg.training.sarl:
                raise ConfigError("an external simulator trains per-agent views, not --sarl")
            external.episodes_left = max(cfg.training.episodes - self.start_episode, 0)
        self._external_lines: list[ExternalLine] = []
        self._shared: list[SharedLine] = []

    # ---- building ---------------------------------------------------------------------------
    def _model(self, i: int, env: ViewVecEnv) -> BaseAlgorithm:
        cfg = self.cfg
        if self.checkpoint is not None:
            path = self.checkpoint.model_path(i)
            try:
                model = load_model(cfg.agent.algo, path, env=env)
                # The load re-seeded the env with the model's seed: its first reset would then
                # restart the line's episode seeds, replaying the run's first episodes
                env.forget_seeds()
                fit_to_budget(model, cfg.agent, cfg.training.episodes)
                path = self.checkpoint.replay_path(i)
                if path.is_file() and hasattr(model, "load_replay_buffer"):
                    model.load_replay_buffer(path)
            except Exception as exc:  # SB3 and pickle raise many kinds; the file is to blame
                raise ConfigError(f"{path} cannot be loaded: {exc!r}") from None
            return model
        return build_model(
            cfg.agent,
            env,
            penalty=cfg.env.penalty,
            seed=cfg.training.seed + i,
            tensorboard_log=self.run_dir.tensorboard,
            episodes=cfg.training.episodes,
            # resolved by the run: unset, off for the single agent only
            duration_discount=cfg.duration_discount,
        )

    def _rule(self) -> RuleAdvisor | None:
        """The guide rule's advisor for the views of one line (None: no guide rule)."""
        name = self.guide_rule
        return None if name == "none" else RuleAdvisor.named(name)

    @functools.cached_property
    def guide_rule(self) -> str:
        """``agent.guide_rule``, with ``auto`` resolved: the rule of higher mean throughput on
        the validation episodes (FIFO on a tie), deterministic, so a resume resolves it alike."""
        name = self.cfg.agent.guide_rule
        if name != "auto":
            return name
        from gantry_sb3.learning.evaluation import better_rule

        t = self.cfg.training
        return better_rule(
            self.cfg.line, t.validation_episodes, t.validation_minutes / 60.0, VALIDATION_SEED
        )

    def _shared_line(self) -> SharedLine:
        """A line for views: the built-in one, or one fed by the external simulator."""
        backend = None
        if self.external is not None:
            # Alternating: a line runs only its agent's turns (set per turn); else the budget.
            alternating = self.cfg.training.mode == "alternating"
            backend = ExternalLine(self.external, episodes=0 if alternating else None)
            self._external_lines.append(backend)
        shared = SharedLine(self.cfg.line, self.cfg.env, seed=self._line_seed(), backend=backend)
        self._shared.append(shared)
        return shared

    def _line_seed(self) -> int:
        # A resumed run continues with fresh episode seeds, still fixed by the run's seed.
        return self.cfg.training.seed + 1_000_003 * self.start_episode

    def _share_epsilon(self, models: list[BaseAlgorithm], all_drive: bool = False) -> None:
        """One ε for all agents, as in the study; in alternating mode each learner drives it."""
        from gantry_sb3.learning.dqn import MaskedDQN

        dqn = [m for m in models if isinstance(m, MaskedDQN)]
        if len(dqn) > 1:
            dqn[0].share_exploration(*dqn[1:])
            if all_drive:
                for m in dqn:
                    m.drive_exploration = True
        if self.resume and dqn and self.state.get("epsilon") is not None:
            dqn[0].exploration_rate = float(self.state["epsilon"])

    def _epsilon(self, models: list[BaseAlgorithm]) -> Callable[[], float]:
        return lambda: float(getattr(models[0], "exploration_rate", float("nan")))

    def _restore_best(self, n_models: int) -> None:
        """Put back the best models taken with the checkpoint: a best.zip saved after it comes
        from episodes that are trained again, or may be half written by a kill."""
        cp = self.checkpoint
        if cp is None or cp.legacy:
            return
        for i in range(n_models):
            best, copy = self.run_dir.model_path(i, "best"), cp.best_path(i)
            if copy is not None and copy.is_file():
                if not (best.is_file() and filecmp.cmp(copy, best, shallow=False)):
                    atomic_write(best, lambda tmp, c=copy: shutil.copyfile(c, tmp))
            elif int(self.state.get("best_episode", -1)) < 0 and self.state.get("interrupted"):
                best.unlink(missing_ok=True)

    def _recorder(
        self,
        models: list[BaseAlgorithm],
        n_loaders: int,
        validate_when: Callable[[], bool] = lambda: True,
    ) -> EpisodeRecorder:
        """The recorder, once the models are built: writes config.yaml, and a new run's
        checkpoint at episode 0."""
        # Also on resume: the budget may have been raised (--episodes), and config.yaml says so.
        atomic_write_text(self.run_dir.config_path, self.cfg.to_yaml())
        self._restore_best(len(models))
        t = self.cfg.training
        recorder = EpisodeRecorder(
            self.run_dir,
            models,
            n_loaders,
            target_episodes=t.episodes,
            start_episode=self.start_episode,
            best_window=t.best_window,
            tie_break_actions=t.best_tie_break_actions,
            checkpoint_every=t.checkpoint_every,
            save_replay=t.save_replay,
            best_state=self.state,
            epsilon=self._epsilon(models),
            on_episode=self.on_episode,
            validate=self._validator(models),
            validate_every=t.validate_every,
            validate_when=validate_when,
        )
        if self.checkpoint is None:
            try:
                recorder.checkpoint({"interrupted": True})
            except BaseException:
                recorder.close()
                raise
        return recorder

    def _validator(self, models: list[BaseAlgorithm]) -> Callable[[], float] | None:
        """Greedy, masked validation of the current models on fixed seeds (best_by: validation)."""
        t = self.cfg.training
        if t.best_by != "validation":
            return None
        from gantry_sb3.learning.evaluation import evaluate_agents

        def validate() -> float:
            result = evaluate_agents(
                models,
                self.cfg.line,
                self.cfg.env,
                t.sarl,
                episodes=t.validation_episodes,
                hours=t.validation_minutes / 60.0,
                seed=VALIDATION_SEED,
            )
            return result.throughput_per_hour.mean

        return validate

    def _callback(
        self, i: int, recorder: EpisodeRecorder, names: list[str]
    ) -> AgentEpisodeCallback:
        return AgentEpisodeCallback(
            i,
            recorder,
            names,
            first_episode=self.start_episode,
            should_stop=self._stop.is_set,
            fault=self.fault,
        )

    # ---- running ----------------------------------------------------------------------------
    def request_stop(self) -> None:
        """Stop at the next decision of every agent (Ctrl-C)."""
        self._stop.set()
        if self.external is not None:
            # The agents wait for the twin, not at a decision: wake them. The views' lines are
            # closed first, so the episode cut short is not recorded as one that ended.
            for shared in self._shared:
                shared.close()
            self.external.close("training stopped")

    def run(self) -> EpisodeRecorder:
        torch.set_num_threads(1)  # tiny networks: threads only add contention
        t = self.cfg.training
        if t.sarl:
            return self._run_single_agent()
        if t.mode == "threaded":
            return self._run_threaded()
        return self._run_alternating()

    def _learn(self, model: BaseAlgorithm, cb: AgentEpisodeCallback, fresh: bool) -> None:
        model.learn(
            total_timesteps=_UNBOUNDED_STEPS,
            callback=cb,
            log_interval=1,
            tb_log_name=f"agent_{cb.agent}",
            reset_num_timesteps=fresh,
        )

    def _finish(
        self,
        recorder: EpisodeRecorder,
        extra: dict[str, Any] | None = None,
        error: tuple[str, OSError] | None = None,
    ) -> EpisodeRecorder:
        """Checkpoint; then save the final models, or raise TrainingInterrupted if the budget
        is not spent (Ctrl-C, or a stop request), or TrainingIOError after a failed write."""
        error = error or recorder.io_error
        try:
            if error is not None or not recorder.done:
                # After a failed write this may fail too; the previous checkpoint stays whole.
                recorder.checkpoint({"interrupted": True, **(extra or {})})
            else:
                # Final models first: a checkpoint that says "complete" implies they exist.
                recorder.save_final()
                recorder._writing = "the guarded models"
                self._guard()
                recorder.checkpoint({"interrupted": False, **(extra or {})})
        except OSError as exc:
            error = error or (recorder._writing, exc)
        try:
            recorder.close()
        except OSError as exc:
            error = error or (str(self.run_dir.metrics_path), exc)
        if error is not None:
            raise TrainingIOError(self._io_message(*error)) from error[1]
        if not recorder.done:
            listen = " --listen HOST:PORT" if self.external is not None else ""
            raise TrainingInterrupted(
                f"stopped after episode {recorder.episode}; resume with "
                f"`gantry-sb3 train --resume {self.run_dir.root}{listen}`"
            )
        return recorder

    def _guard(self) -> None:
        """agent.rule_guard: calibrate the saved best and final models' guard."""
        if self.cfg.agent.rule_guard:
            from gantry_sb3.learning.guard_calibration import guard_run

            auto = self.cfg.agent.guide_rule == "auto"
            guard_run(self.cfg, self.run_dir, "auto" if auto else self.guide_rule, VALIDATION_SEED)

    def _io_message(self, writing: str, exc: OSError) -> str:
        reason = exc.strerror or str(exc) or type(exc).__name__
        where = f" ({exc.filename})" if exc.filename and str(exc.filename) not in writing else ""
        episode = self.run_dir.checkpoint_episode()
        root = self.run_dir.root
        if episode is None:
            after = f"{root} holds no checkpoint; start it again with --overwrite"
        else:
            after = (
                f"the last complete checkpoint (episode {episode}) is intact; "
                f"resume with `gantry-sb3 train --resume {root}`"
            )
        return f"cannot write {writing or root}: {reason}{where}; {after}"

    def _run_single_agent(self) -> EpisodeRecorder:
        """The single-agent reference: one model over the global view (γ per step as in the
        study unless ``agent.duration_discount`` is set)."""
        cfg = self.cfg
        view = GlobalView(cfg.line, cfg.env, seed=self._line_seed(), rule=self._rule())
        env = _vec(view)
        model = self._model(0, env)
        recorder = self._recorder([model], view.n_loaders)
        cb = self._callback(0, recorder, view.action_names)
        error = None
        try:
            with contextlib.suppress(KeyboardInterrupt):  # Ctrl-C: _finish checkpoints
                self._learn(model, cb, fresh=not self.resume)
        except OSError as exc:  # written outside the recorder (SB3's TensorBoard log)
            error = (str(self.run_dir.tensorboard), exc)
        return self._finish(recorder, error=error)

    def _run_threaded(self) -> EpisodeRecorder:
        cfg = self.cfg
        n = len(cfg.line.loaders)
        shared = self._shared_line()
        rule = self._rule()  # one for the line: its reservations coordinate the loaders
        views = [AgentView(shared, i, rule) for i in range(n)]
        envs = [_vec(v) for v in views]
        models = [self._model(i, envs[i]) for i in range(n)]
        self._share_epsilon(models)
        recorder = self._recorder(models, n)
        failures: dict[int, tuple[BaseException, str]] = {}

        def on_episode(e: int, row: dict[str, Any]) -> None:
            if recorder.done:
                shared.close()  # wake every view still waiting for its turn
            if self.on_episode is not None:
                self.on_episode(e, row)

        recorder.on_episode = on_episode

        def learn(i: int) -> None:
            cb = self._callback(i, recorder, views[i].action_names)
            try:
                self._learn(models[i], cb, fresh=not self.resume)
            except BaseException as exc:
                if shared.closed:
                    return  # the run is stopping: what a closed line makes learn() raise is moot
                failures[i] = (exc, traceback.format_exc())
                shared.abort(exc)
                raise
            finally:
                if self._stop.is_set() or recorder.stop_requested:
                    shared.close()

        try:
            # Ctrl-C: every agent stops at its next decision, then _finish checkpoints.
            run_threads(
                shared,
                [lambda i=i: learn(i) for i in range(n)],
                names=[f"agent_{i}" for i in range(n)],
                on_interrupt=self.request_stop,
            )
        except BaseException as exc:
            failed = next((i for i, (e, _) in failures.items() if e is exc), None)
            if failed is None:
                raise
            if isinstance(exc, OSError):  # SB3's TensorBoard log, outside the recorder
                return self._finish(recorder, error=(str(self.run_dir.tensorboard), exc))
            recorder.close()
            raise TrainingError(f"agent {failed} failed: {exc!r}\n{failures[failed][1]}") from exc
        return self._finish(recorder)

    def _run_alternating(self) -> EpisodeRecorder:
        cfg = self.cfg
        t = cfg.training
        n = len(cfg.line.loaders)
        # One line per agent: agent i's view, the other loaders played by the other models.
        lines = [self._shared_line() for _ in range(n)]
        rules = [self._rule() for _ in range(n)]
        views = [AgentView(lines[i], i, rules[i]) for i in range(n)]
        envs = [_vec(v) for v in views]
        models = [self._model(i, envs[i]) for i in range(n)]
        self._share_epsilon(models, all_drive=True)
        for i, line in enumerate(lines):
            for j in range(n):
                if j != i:
                    player: Controller = ModelCoPlayer(
                        models[j], j, cfg.env, deterministic=not t.co_player_epsilon
                    )
                    rule = rules[i]
                    if rule is not None:  # until j's first turn, its loader plays the rule
                        player = RuleUntilLearning(player, rule, _learning(models[j]))
                    line.set_co_player(j, player)
        # A validation before some model's first turn would judge its untrained network (0/h)
        learning = [_learning(m) for m in models]
        recorder = self._recorder(models, n, validate_when=lambda: all(f() for f in learning))
        callbacks = [self._callback(i, recorder, views[i].action_names) for i in range(n)]
        turn = int(self.state.get("turn", 0))
        error = None
        try:
            while not recorder.stop_requested and not self._stop.is_set():
                i = turn % n
                recorder.expect({i})
                end = min(recorder.episode + t.alternate_episodes, t.episodes)
                cb = callbacks[i]
                cb.episode = recorder.episode
                cb.should_stop = lambda end=end: self._stop.is_set() or recorder.episode >= end
                if self._external_lines:
                    self._external_turn(self._external_lines[i], end - recorder.episode)
                # Never reset the step count: each turn continues the agent's own learning.
                self._learn(models[i], cb, fresh=False)
                if recorder.episode >= end:
                    turn += 1
        except KeyboardInterrupt:
            self.request_stop()
        except OSError as exc:  # written outside the recorder (SB3's TensorBoard log)
            error = (str(self.run_dir.tensorboard), exc)
        return self._finish(recorder, {"turn": turn}, error=error)

    @staticmethod
    def _external_turn(line: ExternalLine, episodes: int) -> None:
        """Agent's turn on an external line: the twin's next ``episodes`` episodes (the line
        parked at the end of its previous turn goes on, see :mod:`gantry_sb3.sim.external`)."""
        line.episodes_left = episodes
