"""Tiny hand-made envs for the SaGui tests (deterministic, a few steps per episode)."""

from __future__ import annotations

import torch
from tensordict import TensorDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase


class ScriptedCostEnv(EnvBase):
    """World ``b`` pays cost 1 exactly at step ``cost_steps[b]`` (1-based) of every episode.

    Observation parts: ``"hazard_obs"`` [*B, 2], ``"goal_obs"`` [*B, 1], and the flat
    ``"observation"`` = cat(goal_obs, hazard_obs). ``"agent_pos"`` [*B, 3] moves by the action
    (x += a, y += 2a, z += 5a). Episodes are truncated after ``horizon`` steps; reward -|a|.
    """

    _has_frame_skip = True

    def __init__(self, cost_steps=(1, 2, 3), horizon: int = 6):
        B = len(cost_steps)
        super().__init__(batch_size=torch.Size([B]))
        self.cost_steps = torch.as_tensor(cost_steps)
        self.horizon = horizon
        self.cost_limit = 1.0
        self.max_episode_steps = horizon
        self._t = torch.zeros(B, dtype=torch.long)
        self._pos = torch.zeros(B, 3)
        self.observation_spec = Composite(
            observation=Unbounded(shape=(B, 3)),
            hazard_obs=Unbounded(shape=(B, 2)),
            goal_obs=Unbounded(shape=(B, 1)),
            agent_pos=Unbounded(shape=(B, 3)),
            cost=Unbounded(shape=(B, 1)),
            shape=(B,),
        )
        self.action_spec = Bounded(-1.0, 1.0, shape=(B, 1))
        self.reward_spec = Unbounded(shape=(B, 1))
        self.full_done_spec = Composite(
            {k: Categorical(2, shape=(B, 1), dtype=torch.bool) for k in ("done", "terminated", "truncated")},
            shape=(B,),
        )

    def _obs(self, cost):
        t = self._t.float().unsqueeze(-1)
        hazard = torch.cat([t, -t], -1)
        goal = 10.0 + t
        return {
            "observation": torch.cat([goal, hazard], -1),
            "hazard_obs": hazard,
            "goal_obs": goal,
            "agent_pos": self._pos.clone(),
            "cost": cost,
        }

    def _reset(self, td=None, **kwargs):
        reset = None if td is None else td.get("_reset", None)
        if reset is None:
            mask = torch.ones(self.batch_size, dtype=torch.bool)
        else:
            mask = reset.reshape(self.batch_size)
        self._t[mask] = 0
        self._pos[mask] = 0.0
        B = self.batch_size[0]
        z = torch.zeros(B, 1, dtype=torch.bool)
        return TensorDict(
            {**self._obs(torch.zeros(B, 1)), "done": z, "terminated": z.clone(), "truncated": z.clone()},
            self.batch_size,
        )

    def _step(self, td):
        a = td["action"].reshape(-1)
        self._t += 1
        self._pos += a.unsqueeze(-1) * torch.tensor([1.0, 2.0, 5.0])
        cost = (self._t == self.cost_steps).float().unsqueeze(-1)
        trunc = (self._t >= self.horizon).unsqueeze(-1)
        return TensorDict(
            {
                **self._obs(cost),
                "reward": -a.abs().unsqueeze(-1),
                "done": trunc.clone(),
                "terminated": torch.zeros_like(trunc),
                "truncated": trunc,
            },
            self.batch_size,
        )

    def _set_seed(self, seed):
        return seed
