"""The on-policy loop (PPO-Lag, CPO): one update per collected epoch, on the off-policy trainer's rails.

:class:`OnPolicyTrainer` is :class:`~torchrl_safe.training.off_policy.OffPolicyTrainer` with the
replay buffer replaced by the last rollout (:class:`RolloutHolder`, ``[num_envs, T]`` so that GAE
sees the time dim) and the gradient loop replaced by one call of an updater per batch
(:class:`PPOLagUpdater`, :class:`CPOTrainStep`). Collection, logging, periodic evaluation,
checkpoints (with the env and collector state, so that a resumed run is the uninterrupted one),
the NaN guard and resume are the off-policy trainer's. A rollout is not kept in the checkpoint:
checkpoints are taken at batch boundaries, after the update that consumed it.

The constraint value of an epoch is the mean undiscounted cost of the episodes that finished in
it (safety-starter-agents' ``EpCost``), and CPO's rescale is their mean length (``EpLen``). An
epoch in which no episode finished uses the running sums of the unfinished ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDictBase

from torchrl_safe.conventions import EPISODE_COST_KEY
from torchrl_safe.objectives.cpo import CPOLoss, CPOUpdater
from torchrl_safe.objectives.ppo_lag import PPOLagLoss
from torchrl_safe.training.off_policy import OffPolicyTrainer


class RolloutHolder:
    """Stands in for the replay buffer: keeps the last collected batch as ``[num_envs, T]``."""

    def __init__(self, num_envs: int):
        self.num_envs = int(num_envs)
        self.batch: TensorDictBase | None = None

    def extend(self, flat: TensorDictBase) -> None:
        self.batch = flat.reshape(self.num_envs, -1)

    def ready(self) -> bool:
        return self.batch is not None

    def take(self) -> TensorDictBase:
        batch, self.batch = self.batch, None
        return batch

    def __len__(self) -> int:
        return 0 if self.batch is None else self.batch.numel()

    def state_dict(self) -> dict:
        return {}

    def load_state_dict(self, state: dict) -> None:
        self.batch = None


class _NoTargets:
    def step(self) -> None:
        pass


def epoch_episode_stats(batch: TensorDictBase) -> tuple[torch.Tensor, float, int]:
    """``(mean episode cost [M], mean episode length, finished episodes)`` of a ``[B, T]`` rollout."""
    nxt = batch.get("next")
    done = nxt.get("done").reshape(batch.shape)
    cost = nxt.get(EPISODE_COST_KEY)
    cost = cost.reshape(*batch.shape, -1)
    length = nxt.get("step_count").reshape(batch.shape).float()
    n = int(done.sum())
    if n:
        return cost[done].mean(0), float(length[done].mean()), n
    return cost[:, -1].mean(0), float(length[:, -1].mean()), 0  # no finished episode: the running sums


def _param_groups(loss: torch.nn.Module) -> dict[str, list]:
    groups: dict[str, list] = {"actor": [], "value": [], "penalty": []}
    for name, p in loss.named_parameters():
        if not p.requires_grad:
            continue
        if name.startswith("actor_network"):
            groups["actor"].append(p)
        elif name.startswith(("critic_network", "cost_critic_network")):
            groups["value"].append(p)
        elif name.startswith("penalty_param"):
            groups["penalty"].append(p)
    return groups


def _scalars(prefix: str, value) -> dict:
    value = torch.as_tensor(value).detach().reshape(-1)
    if value.numel() == 1:
        return {prefix: float(value)}
    return {f"{prefix}_{i}": float(v) for i, v in enumerate(value)}


def _checked_step(total, losses, optimizer, guard, frames, step):
    if guard is not None:
        guard.check_loss(total, losses, frames, step)
    optimizer.zero_grad(set_to_none=True)
    total.backward()
    if guard is not None:
        guard.check_gradients(frames, step)
    optimizer.step()


class _Updater:
    def state_dict(self) -> dict:
        return {k: opt.state_dict() for k, opt in self.optimizers.items()}

    def load_state_dict(self, state: dict) -> None:
        for k, opt in self.optimizers.items():
            opt.load_state_dict(state[k])

    def _fit_values(self, batch, guard, frames, step) -> float:
        last = float("nan")
        for _ in range(self.train_v_iters):
            losses = self.loss.value_loss(batch)
            total = losses["loss_critic"] + losses["loss_cost_critic"]
            _checked_step(total, losses, self.optimizers["value"], guard, frames, step)
            last = float(total.detach())
        return last


@dataclass
class PPOLagUpdater(_Updater):
    """An epoch of PPO-Lag (safety-starter-agents' ``run_polopt_agent.update`` with ``PPOAgent``).

    Multiplier step (Adam, ``penalty_lr``), then up to ``train_pi_iters`` full-batch Adam steps on
    the policy, stopped early once the mean KL exceeds ``kl_margin * target_kl``, then
    ``train_v_iters`` full-batch Adam steps on both critics.
    Defaults: 3e-4, 1e-3, 5e-2, 80, 80, 0.01, 1.2 (safety-starter-agents).
    """

    loss: PPOLagLoss
    pi_lr: float = 3e-4
    vf_lr: float = 1e-3
    penalty_lr: float = 5e-2
    train_pi_iters: int = 80
    train_v_iters: int = 80
    target_kl: float = 0.01
    kl_margin: float = 1.2

    def __post_init__(self):
        groups = _param_groups(self.loss)
        self.optimizers = {"actor": torch.optim.Adam(groups["actor"], lr=self.pi_lr),
                           "value": torch.optim.Adam(groups["value"], lr=self.vf_lr),
                           "penalty": torch.optim.Adam(groups["penalty"], lr=self.penalty_lr)}

    def update(self, batch, episode_cost, episode_length, guard=None, frames=None, step=None) -> dict:
        loss = self.loss
        loss.compute_advantages(batch)
        pen = loss.multiplier_loss(episode_cost)
        _checked_step(pen, {"loss_multiplier": pen}, self.optimizers["penalty"], guard, frames, step)
        loss.project_multiplier()
        stop, first = self.train_pi_iters, None
        for i in range(self.train_pi_iters):
            out = loss.policy_loss(batch)
            if first is None:
                first = out
            if i > 0 and float(out["kl"]) > self.kl_margin * self.target_kl:
                stop = i
                break
            total = out["loss_objective"] + out.get("loss_entropy", 0.0)
            _checked_step(total, out, self.optimizers["actor"], guard, frames, step)
        with torch.no_grad():
            final = loss.policy_loss(batch)
        value = self._fit_values(batch, guard, frames, step)
        return {"loss_objective": float(first["loss_objective"].detach()), "loss_value": value,
                "kl": float(final["kl"]), "stop_iter": float(stop), "clip_fraction": float(final["clip_fraction"]),
                **_scalars("penalty", loss.penalty), **_scalars("cost_surrogate", first["cost_surrogate"])}


@dataclass
class CPOTrainStep(_Updater):
    """An epoch of CPO: the :class:`~torchrl_safe.objectives.cpo.CPOUpdater` policy step, then
    ``train_v_iters`` full-batch Adam steps (``vf_lr``) on both critics (1e-3, 80)."""

    loss: CPOLoss
    policy_step: CPOUpdater
    vf_lr: float = 1e-3
    train_v_iters: int = 80

    def __post_init__(self):
        self.optimizers = {"value": torch.optim.Adam(_param_groups(self.loss)["value"], lr=self.vf_lr)}

    def update(self, batch, episode_cost, episode_length, guard=None, frames=None, step=None) -> dict:
        self.loss.compute_advantages(batch)
        info = self.policy_step.step(batch, float(torch.as_tensor(episode_cost).reshape(-1)[0]), episode_length)
        if guard is not None:
            guard.check_weights(frames, step)
        value = self._fit_values(batch, guard, frames, step)
        return {**{k: float(v) for k, v in info.items()}, "loss_value": value}


class OnPolicyTrainer(OffPolicyTrainer):
    """:class:`OffPolicyTrainer` whose update is one on-policy epoch (module docstring).

    Build it with ``optimizer=`` a :class:`PPOLagUpdater` / :class:`CPOTrainStep`,
    ``replay=RolloutHolder(num_envs)`` and ``target_updater=None``.
    """

    def __post_init__(self):
        if self.target_updater is None:
            self.target_updater = _NoTargets()
        super().__post_init__()

    def _update(self) -> dict:
        batch = self.replay.take()
        cost, length, n = epoch_episode_stats(batch)
        info = self.optimizer.update(batch, cost, length, guard=self.guard, frames=self.frames,
                                     step=self.updates + 1)
        self.updates += 1
        info.update({**_scalars("epoch_episode_cost", cost), "epoch_episode_length": length,
                     "epoch_episodes": float(n)})
        return info
