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
    """Per-episode undiscounted sums: ``returns`` ``[N]``, ``costs``, ``lengths`` ``[N]``.

    ``costs`` is ``[N]`` for one constraint (a ``[*B, 1]`` cost) and ``[N, M]`` for ``M``
    constraints (a ``[*B, M]`` cost): one episode sum per constraint, never summed across them.
    """

    returns: torch.Tensor
    costs: torch.Tensor
    lengths: torch.Tensor

    def __len__(self):
        return self.returns.numel()

    @property
    def num_constraints(self) -> int:
        return 1 if self.costs.ndim == 1 else self.costs.shape[-1]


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

    The cost at ``("next", cost_key)`` is ``[*B, M]`` (``[*B]`` is read as one constraint):
    each constraint gets its own episode sum (see :class:`Episodes`). A non-finite step cost
    stays non-finite in its episode's sum.
    """
    if episodes < 1:
        raise ValueError(f"episodes={episodes} is not allowed: it must be >= 1.")
    n_worlds = env.batch_size.numel() if env.batch_size else 1
    quota = math.ceil(episodes / n_worlds)
    ret = torch.zeros(n_worlds, dtype=torch.float64)
    length = torch.zeros(n_worlds, dtype=torch.long)
    done_per_world = torch.zeros(n_worlds, dtype=torch.long)
    out = torch.zeros(2, quota, n_worlds, dtype=torch.float64)
    cost = out_cost = None  # [n_worlds, M] and [quota, n_worlds, M] once M is known

    td = env.reset()
    with set_exploration_type(exploration):
        while bool((done_per_world < quota).any()):
            td = policy(td)
            td, root = env.step_and_maybe_reset(td)
            nxt = td.get("next")
            ret += nxt.get(reward_key).reshape(n_worlds, -1).sum(-1).double()
            step_cost = _step_cost(nxt, cost_key, n_worlds, env)
            if cost is None:
                cost = torch.zeros(n_worlds, step_cost.shape[-1], dtype=torch.float64)
                out_cost = torch.zeros(quota, n_worlds, step_cost.shape[-1], dtype=torch.float64)
            cost += step_cost
            length += 1
            done = nxt.get("done").reshape(n_worlds, -1).any(-1)
            if bool(done.any()):
                record = done & (done_per_world < quota)
                idx = record.nonzero().squeeze(-1)
                slot = done_per_world[idx]
                out[0, slot, idx] = ret[idx]
                out_cost[slot, idx] = cost[idx]
                out[1, slot, idx] = length[idx].double()
                done_per_world += record.long()
                ret[done] = 0.0
                cost[done] = 0.0
                length[done] = 0
            td = root
    flat = out.reshape(2, -1)[:, :episodes]
    costs = out_cost.reshape(-1, out_cost.shape[-1])[:episodes].float()
    if costs.shape[-1] == 1:
        costs = costs.squeeze(-1)
    return Episodes(returns=flat[0].float(), costs=costs, lengths=flat[1].long())


def _step_cost(nxt, cost_key, n_worlds: int, env) -> torch.Tensor:
    """The step's cost as float64 ``[n_worlds, M]``, with a clear error if it is missing or mis-shaped."""
    cost = nxt.get(cost_key, None)
    if cost is None:
        raise KeyError(
            f"run_episodes: the env's step output has no cost at ('next', {cost_key!r}); torchrl-safe envs "
            f"write it there (float32 [*B, M]). Pass cost_key= for another entry."
        )
    batch = tuple(env.batch_size)
    if cost.shape == batch:  # torchrl's SafetyGymnasiumWrapper: one constraint, [*B]
        return cost.reshape(n_worlds, 1).double()
    if cost.ndim == len(batch) + 1 and tuple(cost.shape[:-1]) == batch:
        return cost.reshape(n_worlds, cost.shape[-1]).double()
    raise ValueError(
        f"run_episodes: the cost at ('next', {cost_key!r}) has shape {tuple(cost.shape)}; expected "
        f"[*B, M] = [{', '.join(map(str, batch))}, M] for the env's batch size {list(batch)}."
    )
