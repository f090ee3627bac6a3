"""Run whole evaluation episodes of a policy in a batched env."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safe.conventions import COST_KEY


@dataclass
class Episodes:
    """Per-episode undiscounted sums: ``returns``, ``costs`` (summed over constraints), ``lengths``."""

    returns: torch.Tensor
    costs: torch.Tensor
    lengths: torch.Tensor

    def __len__(self):
        return self.returns.numel()


@torch.no_grad()
def run_episodes(
    env: EnvBase,
    policy,
    episodes: int,
    exploration: ExplorationType = ExplorationType.DETERMINISTIC,
    cost_key=COST_KEY,
    reward_key="reward",
) -> Episodes:
    """Run ``episodes`` complete episodes of ``policy`` in ``env`` (batch ``[B]``).

    Every world contributes the same number of episodes, taken in the order they finish, so
    short episodes are not over-represented when worlds run asynchronously; the first
    ``episodes`` of the round-robin order are returned.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} is not allowed: it must be >= 1.")
    n_worlds = env.batch_size.numel() if env.batch_size else 1
    quota = math.ceil(episodes / n_worlds)
    ret = torch.zeros(n_worlds, dtype=torch.float64)
    cost = torch.zeros(n_worlds, dtype=torch.float64)
    length = torch.zeros(n_worlds, dtype=torch.long)
    done_per_world = torch.zeros(n_worlds, dtype=torch.long)
    out = torch.zeros(3, quota, n_worlds, dtype=torch.float64)

    td = env.reset()
    with set_exploration_type(exploration):
        while bool((done_per_world < quota).any()):
            td = policy(td)
            td, root = env.step_and_maybe_reset(td)
            nxt = td.get("next")
            ret += nxt.get(reward_key).reshape(n_worlds, -1).sum(-1).double()
            cost += nxt.get(cost_key).reshape(n_worlds, -1).sum(-1).double()
            length += 1
            done = nxt.get("done").reshape(n_worlds, -1).any(-1)
            if bool(done.any()):
                record = done & (done_per_world < quota)
                idx = record.nonzero().squeeze(-1)
                slot = done_per_world[idx]
                out[0, slot, idx] = ret[idx]
                out[1, slot, idx] = cost[idx]
                out[2, slot, idx] = length[idx].double()
                done_per_world += record.long()
                ret[done] = 0.0
                cost[done] = 0.0
                length[done] = 0
            td = root
    flat = out.reshape(3, -1)[:, :episodes]
    return Episodes(returns=flat[0].float(), costs=flat[1].float(), lengths=flat[2].long())
