"""n-step returns of the MaskedReplayBuffer (``agent.n_steps``): γ^duration sums cut at episode
ends, checked against a walk along the written order; MaskedDQN and the config pass them on."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces
from hypothesis import given, settings
from hypothesis import strategies as st
from test_dqn import WorkedExampleEnv
from typer.testing import CliRunner

from gantry_sb3.cli.app import app
from gantry_sb3.config.run import AgentConfig, load_run_config
from gantry_sb3.learning.dqn import MaskedDQN, MaskedReplayBuffer

OBS = spaces.Box(-np.inf, np.inf, (1,), np.float32)
ACTIONS = spaces.Discrete(3)
GAMMA = 0.9


def filled(
    size: int, n: int, writes: list[tuple[float, float, bool, bool]], kept: int = 0
) -> tuple[MaskedReplayBuffer, list[int]]:
    """A buffer after ``writes`` (reward, duration, done, timeout), the k-th with obs k and next
    obs k + 0.5; and, per slot, the number of the write it holds."""
    buf = MaskedReplayBuffer(size, OBS, ACTIONS, device="cpu", gamma=GAMMA, n_steps=n)
    buf.kept = kept
    holder = [-1] * size
    for k, (r, d, done, timeout) in enumerate(writes):
        holder[buf.pos] = k
        buf.add(
            np.array([[k]], np.float32),
            np.array([[k + 0.5]], np.float32),
            np.array([k % 3]),
            np.array([r]),
            np.array([done]),
            [{"TimeLimit.truncated": timeout}],
            next_penalties=np.full((1, 3), float(k)),
            durations=np.array([d]),
        )
    return buf, holder


def walk(writes: list[tuple[float, float, bool, bool]], held: set[int], k: int, n: int):
    """The n-step sample of write k by following writes k, k+1, ... while they are still held."""
    ret, elapsed, j = 0.0, 0.0, k
    for step in range(n):
        r, d, done, timeout = writes[j]
        ret += GAMMA**elapsed * r
        elapsed += d
        if done or timeout or step == n - 1 or j + 1 not in held:
            return ret, GAMMA**elapsed, float(done and not timeout), j + 0.5, float(j)
        j += 1
    raise AssertionError("unreachable")


def test_sums_cut_at_the_episode_end_and_the_newest_entry() -> None:
    writes = [(1, 1, False, False), (2, 2, False, False), (3, 1, True, True), (4, 1, False, False)]
    writes += [(5, 1, True, False), (6, 3, False, False)]
    buf, _ = filled(10, 3, writes)
    s = buf._get_samples(np.array([0, 1, 2, 3, 5]))
    g = GAMMA
    np.testing.assert_allclose(
        s.rewards.numpy().ravel(), [1 + g * 2 + g**3 * 3, 2 + g**2 * 3, 3, 4 + g * 5, 6], rtol=1e-6
    )
    np.testing.assert_allclose(s.discounts.numpy().ravel(), [g**4, g**3, g, g**2, g**3], rtol=1e-6)
    # Truncation bootstraps (done 0), termination does not; next state and P(s') of the last taken
    assert s.dones.numpy().ravel().tolist() == [0, 0, 0, 1, 0]
    assert s.next_observations.numpy().ravel().tolist() == [2.5, 2.5, 2.5, 4.5, 5.5]
    assert s.next_penalties.numpy()[:, 0].tolist() == [2, 2, 2, 4, 5]
    assert s.observations.numpy().ravel().tolist() == [0, 1, 2, 3, 5]  # s and a: the first's
    assert s.actions.numpy().ravel().tolist() == [0, 1, 2, 0, 2]


@settings(max_examples=150, deadline=None)
@given(
    st.integers(4, 12),
    st.integers(1, 5),
    st.integers(0, 3),
    st.lists(
        st.tuples(st.floats(-5, 5), st.floats(0.1, 30), st.booleans(), st.booleans()).map(
            lambda w: (w[0], w[1], w[2] and w[3], w[2])
        ),  # a done or a truncation: rare-ish
        min_size=1,
        max_size=40,
    ),
)
def test_matches_a_walk_along_the_written_order(
    size: int, n: int, kept: int, writes: list[tuple[float, float, bool, bool]]
) -> None:
    """Wrap-around, kept demonstrations and overwritten successors: every slot's sample is the
    walk along the writes it still holds."""
    kept = min(kept, size - 1)
    writes = [(r, d, done and flag, flag and not done) for r, d, done, flag in writes]
    buf, holder = filled(size, n, writes, kept)
    slots = [i for i in range(size) if holder[i] >= 0]
    s = buf._get_samples(np.array(slots))
    held = {holder[i] for i in slots}
    for row, i in enumerate(slots):
        ret, discount, done, next_obs, next_penalty = walk(writes, held, holder[i], n)
        assert s.rewards[row, 0].item() == pytest.approx(ret, rel=1e-5, abs=1e-5)
        assert s.discounts[row, 0].item() == pytest.approx(discount, rel=1e-5, abs=1e-30)
        assert s.dones[row, 0].item() == done
        assert s.next_observations[row, 0].item() == next_obs
        assert s.next_penalties[row, 0].item() == next_penalty


def test_one_step_is_the_plain_sample() -> None:
    writes = [(float(k), 1.0 + k, k == 3, False) for k in range(6)]
    one, _ = filled(8, 1, writes)
    rows = np.arange(6)
    a = one._get_samples(rows)
    np.testing.assert_allclose(a.rewards.numpy().ravel(), np.arange(6))
    np.testing.assert_allclose(a.discounts.numpy().ravel(), GAMMA ** (1.0 + np.arange(6)), 1e-6)
    # n = 2 differs exactly where a next entry of the same episode exists
    two, _ = filled(8, 2, writes)
    b = two._get_samples(rows)
    changed = (b.rewards != a.rewards).numpy().ravel().tolist()
    assert changed == [True, True, True, False, True, False]


def test_model_and_config_pass_n_steps_on(tmp_path: Path) -> None:
    model = MaskedDQN("MlpPolicy", WorkedExampleEnv(), n_steps=3, learning_starts=0)
    assert model.replay_buffer.n_steps == 3 and model.n_steps == 1  # SB3's own wiring stays off
    model.save(tmp_path / "m.zip")
    assert MaskedDQN.load(tmp_path / "m.zip").replay_buffer.n_steps == 3
    model.save_replay_buffer(tmp_path / "buf.pkl")
    plain = MaskedDQN("MlpPolicy", WorkedExampleEnv())
    plain.load_replay_buffer(tmp_path / "buf.pkl")
    assert plain.replay_buffer.n_steps == 1  # the model decides, as for γ
    with pytest.raises(ValueError, match="munchausen"):
        MaskedDQN("MlpPolicy", WorkedExampleEnv(), n_steps=3, munchausen_tau=0.03)
    with pytest.raises(ValueError, match="duration_discount"):
        MaskedDQN("MlpPolicy", WorkedExampleEnv(), n_steps=3, duration_discount=False)
    with pytest.raises(ValueError, match="at least 1"):
        MaskedReplayBuffer(8, OBS, ACTIONS, gamma=GAMMA, n_steps=0)
    assert AgentConfig(n_steps=3).n_steps == 3
    with pytest.raises(ValueError, match="needs algo dqn"):
        AgentConfig(n_steps=3, algo="maskable-ppo")
    with pytest.raises(ValueError, match="excludes munchausen_tau"):
        AgentConfig(n_steps=3, munchausen_tau=0.03)
    # The single agent discounts per step: refused before a run directory is written
    with pytest.raises(ValueError, match="single agent"):
        load_run_config(
            "exp2-restricted", overrides={"agent": {"n_steps": 3}, "training": {"sarl": True}}
        )
    # ... unless it is told to discount by durations
    told = {"agent": {"n_steps": 3, "duration_discount": True}, "training": {"sarl": True}}
    assert load_run_config("exp2-restricted", overrides=told).duration_discount
    config = tmp_path / "line.yaml"
    config.write_text("agent:\n  n_steps: 3\n")
    run_dir = tmp_path / "run"
    r = CliRunner().invoke(app, ["train", "-c", str(config), "--sarl", "--run-dir", str(run_dir)])
    assert r.exit_code == 2, r.output
    assert "agent.n_steps needs duration discounting" in r.output, r.output
    assert len(r.output.strip().splitlines()) == 1
    assert not run_dir.exists()
