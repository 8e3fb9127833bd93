"""
Steps per second of one AgentView (the other loaders FIFO co-players), random masked actions.

Each step is one decision of the view's agent: the action is sampled with numpy from
``info["action_mask"]``, applied, and the shared line runs (co-players deciding) until the
agent's loader requests again; observation, masks, penalty and info are built every step. The
target is >= 20,000 steps/s. Rates are given by wall clock and by CPU time (the latter holds on
a busy machine). Also times the line alone under the same play (FIFO co-players,
the view's loader random masked) to show what the view layer adds.

    python benchmarks/bench_views.py [--steps 50000] [--preset exp2-restricted ...] [--learn]

``--learn`` also trains sb3-contrib's MaskablePPO on the view of loader 1 (exp2-restricted,
loader 2 FIFO) and compares its throughput with the random masked policy (as the test does,
with a larger budget: ``--learn-steps``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from gantry_sb3.config.files import load_preset, preset_names
from gantry_sb3.sim import FifoController, LineConfig
from gantry_sb3.wrappers import AgentView, EnvConfig, SharedLine


def sample(mask: np.ndarray, rng: np.random.Generator) -> int:
    idx = np.flatnonzero(mask)
    return int(idx[rng.integers(len(idx))])


def bench_view(cfg: LineConfig, loader: int, steps: int, seed: int = 0) -> tuple[float, float]:
    """Steps per second of the view: (by wall clock, by this process's CPU time)."""
    view = AgentView(SharedLine(cfg, EnvConfig(), seed=seed), loader)
    rng = np.random.default_rng(seed)
    _, info = view.reset(seed=seed)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        _, _, _, trunc, info = view.step(sample(info["action_mask"], rng))
        if trunc:
            _, info = view.reset()
    return steps / (time.perf_counter() - t0), steps / (time.process_time() - c0)


def bench_bare_line(cfg: LineConfig, loader: int, steps: int, seed: int = 0) -> float:
    """The same play on the bare simulator: steps/s (CPU time) without the view layer."""
    view = AgentView(SharedLine(cfg, EnvConfig(), seed=seed), loader)  # only for its rules
    line, rules = view.shared.line, view.rules
    fifo = FifoController()
    rng = np.random.default_rng(seed)
    end = EnvConfig().episode_seconds
    line.reset(seed)
    fifo.reset(line)
    n = 0
    c0 = time.process_time()
    while n < steps:
        i = line.next_request(end)
        if i < 0:
            line.reset(seed)
            fifo.reset(line)
        elif i != loader:
            line.apply(i, fifo.decide(line, i))
        else:
            rules.update()
            line.apply(i, rules.actions.to_global[sample(rules.mask, rng)])
            n += 1
    return steps / (time.process_time() - c0)


def learn_vs_random(steps: int) -> None:
    import torch
    from sb3_contrib import MaskablePPO
    from stable_baselines3.common.monitor import Monitor
    from stable_baselines3.common.vec_env import DummyVecEnv

    torch.set_num_threads(1)
    cfg = LineConfig(**load_preset("exp2-restricted")["line"])
    view = AgentView(SharedLine(cfg, EnvConfig(episode_minutes=10), seed=0), 0)
    model = MaskablePPO(
        "MlpPolicy",
        DummyVecEnv([lambda: Monitor(view)]),
        n_steps=512,
        batch_size=128,
        n_epochs=5,
        gamma=0.95,
        ent_coef=0.01,
        learning_rate=1e-3,
        seed=0,
        device="cpu",
    )
    t0 = time.perf_counter()
    model.learn(steps)
    learn_s = time.perf_counter() - t0
    test_view = AgentView(SharedLine(cfg, seed=99), 0)
    rng = np.random.default_rng(0)

    def throughput(choose: object, episodes: int = 5) -> float:
        out = []
        for _ in range(episodes):
            obs, info = test_view.reset()
            while True:
                obs, _, _, trunc, info = test_view.step(choose(obs, info["action_mask"]))  # type: ignore[operator]
                if trunc:
                    out.append(info["throughput_per_hour"])
                    break
        return float(np.mean(out))

    learned = throughput(lambda o, m: int(model.predict(o, deterministic=True, action_masks=m)[0]))
    random = throughput(lambda o, m: sample(m, rng))
    print(
        f"MaskablePPO, {steps} steps ({learn_s:.1f} s, {steps / learn_s:.0f} steps/s): "
        f"{learned:.1f} workpieces/h; random masked: {random:.1f}/h (loader 2: FIFO)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--steps", type=int, default=50_000)
    ap.add_argument("--preset", nargs="*", default=None, help="default: all presets")
    ap.add_argument("--learn", action="store_true", help="also compare MaskablePPO with random")
    ap.add_argument("--learn-steps", type=int, default=20_000)
    args = ap.parse_args()
    names = args.preset or preset_names()
    # CPU time is what the code costs; wall clock also shows how busy the machine is.
    print(
        f"{'preset':28s} {'loader':>6s} {'view/s wall':>12s} {'view/s CPU':>11s} {'bare CPU':>9s}"
    )
    for name in names:
        cfg = LineConfig(**load_preset(name)["line"])
        for i in range(len(cfg.loaders)):
            wall, cpu = bench_view(cfg, i, args.steps)
            bare = bench_bare_line(cfg, i, args.steps)
            print(f"{name:28s} {i + 1:6d} {wall:12,.0f} {cpu:11,.0f} {bare:9,.0f}")
    if args.learn:
        learn_vs_random(args.learn_steps)


if __name__ == "__main__":
    main()
