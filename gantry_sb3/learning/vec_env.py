"""The VecEnv the trainers wrap each view in."""

from __future__ import annotations

import numpy as np
from stable_baselines3.common.vec_env import DummyVecEnv
from stable_baselines3.common.vec_env.base_vec_env import VecEnvObs, VecEnvStepReturn


class ViewVecEnv(DummyVecEnv):
    """``DummyVecEnv`` without the per-step ``deepcopy`` of the info dicts.

    SB3 copies the infos because an env might reuse and mutate its dicts. The project's views
    build fresh dicts and arrays on every step, so the copy only costs time: about a sixth of a
    decision's whole cost in MaskedDQN's learning loop (measured with cProfile). A plain Box
    observation also skips SB3's dict round trip on the way out (one array copy instead).
    """

    def step_wait(self) -> VecEnvStepReturn:
        for i, env in enumerate(self.envs):
            obs, self.buf_rews[i], terminated, truncated, info = env.step(self.actions[i])
            self.buf_dones[i] = terminated or truncated
            info["TimeLimit.truncated"] = truncated and not terminated
            if self.buf_dones[i]:
                info["terminal_observation"] = obs
                obs, self.reset_infos[i] = env.reset()
            self.buf_infos[i] = info
            self._save_obs(i, obs)
        return (
            self._obs_from_buf(),
            self.buf_rews.copy(),
            self.buf_dones.copy(),
            list(self.buf_infos),
        )

    def forget_seeds(self) -> None:
        """Drop the seeds the next reset would pass on, so the env's own seeding stands (SB3
        re-seeds the env of a model it loads with the model's seed)."""
        self._reset_seeds()

    def _obs_from_buf(self) -> VecEnvObs:
        if self.keys == [None]:
            obs: np.ndarray = self.buf_obs[None]
            return obs.copy()
        return super()._obs_from_buf()
