r"""The on-policy loop of Algorithm 7 (CEM) and MEPOL: collect, weigh safety, fit V^c, trust-region steps.

Each epoch::

    batch = env.rollout(T, actor)                   # [n_traj, T], one fresh trajectory per world
    omega = loss.update_safety_weight(C_hat)        # eq 6.9-6.10 (MEPOL: stays 0)
    loss.fit_cost_value(batch, value_optimizer)     # the cost critic, every epoch (CEM only)
    loss.prepare(batch)                             # behaviour log-probs, k-NN graph, cost advantages
    trust_region.step(batch)                        # <= 30 steps while D_KL <= delta (eq 6.11-6.13)

Metrics per epoch: ``entropy`` (the on-policy k-NN estimate of the collected batch's state
entropy), ``entropy_after`` (the importance-weighted estimate at the new parameters),
``kl``, ``episode_cost``, ``safety_weight``, ``kept_steps``, ``backtracks`` and
``value_loss``. With a checkpointer the loop resumes from the last saved epoch.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass
from typing import Callable

import torch
from torchrl.envs import EnvBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from torchrl_safe.envs.state import env_state, set_env_state
from torchrl_safe.objectives.cem import CEMLoss, KNNTrustRegion, mean_episode_cost
from torchrl_safe.training.checkpoint import CheckpointError, maybe_kill_for_test
from torchrl_safe.training.guard import FiniteGuard, check_values


@dataclass
class CEMTrainer:
    r"""Run Algorithm 7 for ``loss`` (a :class:`CEMLoss`, or :class:`MEPOLLoss` for MEPOL).

    Args:
        env: a batched env with ``batch_size=[n_traj]`` (one trajectory per world per epoch).
        actor: the policy (the loss's actor).
        loss: the CEM / MEPOL loss.
        trust_region: the inner loop on the policy optimiser.
        horizon: ``T``, the steps of each trajectory.
        value_optimizer: the cost critic's optimiser (CEM only).
        value_steps, value_batch_size: the cost critic's minibatch steps per epoch.
        log: optional ``log(frames, metrics)`` (e.g. ``RunLogger.log``).
        checkpointer: optional object with ``save(dict)``, ``load()`` and ``exists()``.
        checkpoint_every: epochs between checkpoints (and one at the end).
        progress: print one line per ``print_every`` epochs.
        episode_cost_per: how eq 6.10's :math:`\hat C` counts: ``"trajectory"`` (default: the cost
            of each ``T``-step row, averaged over the ``n_traj`` rows, as eq 6.10's trajectories of
            length ``T``) or ``"episode"`` (rows cut into episodes at ``done``). They differ only
            for envs that terminate inside a row (CartPole with ``terminate_on_fall``).
    """

    env: EnvBase
    actor: torch.nn.Module
    loss: CEMLoss
    trust_region: KNNTrustRegion
    horizon: int
    value_optimizer: torch.optim.Optimizer | None = None
    value_steps: int = 50
    value_batch_size: int = 1024
    log: Callable[[int, dict], None] | None = None
    checkpointer: object | None = None
    checkpoint_every: int = 10
    progress: bool = True
    print_every: int = 10
    episode_cost_per: str = "trajectory"

    def __post_init__(self):
        if self.loss.uses_cost and self.value_optimizer is None:
            raise ValueError("CEMTrainer: the CEM loss has a cost value network, so value_optimizer is required.")
        if self.horizon < 2:
            raise ValueError(f"horizon={self.horizon} is not allowed: it must be >= 2.")
        self.epoch = 0
        self.frames = 0
        self.history: list[dict] = []
        # Stops at the first epoch with a non-finite metric or weight (torchrl_safe.training.guard).
        self.guard = FiniteGuard(self.loss, lambda: self.good_checkpoint, check_grads=False)
        self.good_checkpoint = None  # the checkpoint this run wrote or resumed from (a stale file is not one)

    # -- data ---------------------------------------------------------------------------
    @torch.no_grad()
    def collect(self):
        """``[n_traj, T]`` trajectories from the current (stochastic) policy."""
        with set_exploration_type(ExplorationType.RANDOM):
            return self.env.rollout(self.horizon, self.actor, break_when_any_done=False, auto_reset=True)

    def run_epoch(self) -> dict:
        start = time.perf_counter()
        batch = self.collect()
        keys = self.loss.tensor_keys
        cost = batch.get(keys.cost, None)
        if cost is None and not self.loss.uses_cost:  # MEPOL in a cost-free env
            episode_cost = torch.tensor(float("nan"))
        else:
            if cost is None:
                raise KeyError(f"CEMTrainer: the collected batch has no cost at {keys.cost!r}.")
            episode_cost = mean_episode_cost(cost, batch.get(keys.done), per=self.episode_cost_per)
        omega = self.loss.update_safety_weight(episode_cost)
        value_loss = float("nan")
        if self.loss.uses_cost:
            value_loss = self.loss.fit_cost_value(batch, self.value_optimizer, self.value_steps,
                                                  self.value_batch_size)
        self.loss.prepare(batch)
        info = self.trust_region.step(batch)
        self.epoch += 1
        self.frames += batch.numel()
        metrics = {
            "epoch": self.epoch,
            "entropy": info["entropy_start"],
            "entropy_after": info["entropy"],
            "kl": info["kl"],
            "episode_cost": float(episode_cost.mean()),
            "safety_weight": float(omega),
            "kept_steps": info["kept_steps"],
            "backtracks": info["backtracks"],
            "value_loss": value_loss,
            "epoch_seconds": time.perf_counter() - start,
        }
        self.history.append(metrics)
        return metrics

    def _check_finite(self, metrics: dict) -> None:
        """Stop at an epoch whose metrics or weights are NaN/inf (MEPOL's value_loss is NaN by design)."""
        checked = {k: v for k, v in metrics.items() if self.loss.uses_cost or k != "value_loss"}
        check_values(checked, self.guard, self.frames, self.epoch)
        self.guard.check_weights(self.frames, self.epoch, "epoch")

    # -- checkpoints ----------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {
            "epoch": self.epoch,
            "frames": self.frames,
            "history": self.history,
            "loss": self.loss.state_dict(),
            "policy_optimizer": self.trust_region.optimizer.state_dict(),
        }
        if self.value_optimizer is not None:
            state["value_optimizer"] = self.value_optimizer.state_dict()
        env = env_state(self.env)  # the full env state: a resumed run continues exactly
        if env is not None:
            state["env"] = env
        else:
            rng = getattr(getattr(self.env, "base_env", self.env), "_rng", None)
            if isinstance(rng, torch.Generator):
                state["env_rng"] = rng.get_state()
        return state

    def load_state_dict(self, state: dict) -> None:
        self.epoch, self.frames, self.history = state["epoch"], state["frames"], list(state["history"])
        self.loss.load_state_dict(state["loss"])
        self.trust_region.optimizer.load_state_dict(state["policy_optimizer"])
        if self.value_optimizer is not None:
            self.value_optimizer.load_state_dict(state["value_optimizer"])
        if state.get("env") is not None:
            try:
                set_env_state(self.env, state["env"])
            except (ValueError, KeyError, RuntimeError) as err:
                raise CheckpointError(f"the checkpoint's env state does not fit the env built from the current "
                                      f"settings ({err}); resume with the settings of the run that wrote it.") from None
            return
        warnings.warn(f"{type(self.env).__name__}: the checkpoint holds no env state, so the resumed run "
                      "continues from a re-seeded env and will differ from an uninterrupted run.", stacklevel=2)
        rng = getattr(getattr(self.env, "base_env", self.env), "_rng", None)
        if "env_rng" in state and isinstance(rng, torch.Generator):
            rng.set_state(state["env_rng"])

    def train(self, epochs: int, resume: bool = False) -> "CEMTrainer":
        """Run until ``epochs`` epochs are done (continuing a checkpoint with ``resume``)."""
        if resume:
            if self.checkpointer is None or not self.checkpointer.exists():
                raise FileNotFoundError("resume=True but there is no checkpoint to resume from.")
            self.load_state_dict(self.checkpointer.load())
            self.good_checkpoint = getattr(self.checkpointer, "path", None)
        while self.epoch < epochs:
            m = self.run_epoch()
            self._check_finite(m)
            if self.log is not None:
                self.log(self.frames, m)
            if self.progress and (self.epoch % self.print_every == 0 or self.epoch == epochs):
                print(f"epoch {self.epoch}/{epochs}: H={m['entropy']:.3f} cost={m['episode_cost']:.2f} "
                      f"ω={m['safety_weight']:.3f} kl={m['kl']:.3f} steps={m['kept_steps']} "
                      f"({m['epoch_seconds']:.1f}s)", flush=True)
            if self.checkpointer is not None and (self.epoch % self.checkpoint_every == 0 or self.epoch == epochs):
                saved = self.checkpointer.save(self.state_dict())
                self.good_checkpoint = saved if saved is not None else getattr(self.checkpointer, "path", None)
            maybe_kill_for_test(self.frames)
        return self
