r"""CEM (Algorithm 7, eq 6.9-6.13) and MEPOL: state-entropy maximisation with a k-NN trust region.

Per epoch (Algorithm 7):

1. collect ``n_traj`` trajectories of length ``T`` with the current policy :math:`\pi_{\theta'}`
   (a tensordict of batch shape ``[n_traj, T]``, time last);
2. :meth:`CEMLoss.update_safety_weight` (eq 6.9-6.10):
   :math:`\omega \leftarrow \max(0, \omega + \lambda_\omega (\hat C - d))`, :math:`\hat C` the
   mean undiscounted episode cost of the batch;
3. :meth:`CEMLoss.prepare`: freeze the behaviour log-probs, build the k-NN graph of the
   next-states once (no gradient), fit the cost value network :math:`V^c` and compute the
   cost advantages :math:`A^c` (GAE, :math:`\gamma = 0.99`);
4. :class:`KNNTrustRegion`: up to 30 optimiser steps on

   .. math::
       J_\pi(\theta) = -\hat{\mathcal H}_k(\rho_T(\theta) \| \rho_T(\theta')) + \omega J_g(\theta),
       \qquad J_g(\theta) = \frac1N \sum_n \frac{\pi_\theta(a_n|s_n)}{\pi_{\theta'}(a_n|s_n)} A^c(s_n, a_n)
       \quad (6.11, 6.12)

   keeping :math:`\hat D_{KL}(\rho_T(\theta) \| \rho_T(\theta')) \le \delta` (Algorithm 7, line 10).

MEPOL (Mutti et al. 2021) is the same loop without the cost term (:class:`MEPOLLoss`).
The importance weights are recomputed at every step; the neighbours are not.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import torch
from tensordict import NestedKey, TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import LossModule
from torchrl.objectives.value.functional import generalized_advantage_estimate

from torchrl_safe.estimators.knn import (
    FeatureSelector,
    KNNEntropyEstimator,
    KNNGraph,
    knn_entropy,
    knn_kl,
    select_features,
)

#: Table 6.1 (CEM), per env. MEPOL uses the same values without the safety ones.
TABLE_6_1 = {
    "basicnav": dict(epochs=200, k=50, cost_limit=10.0, lr_policy=1e-5, lr_safety=1e-3, horizon=1200,
                     kl_threshold=1.0, policy_hidden=[300, 300], value_hidden=[64, 64]),
    "mountaincar": dict(epochs=300, k=4, cost_limit=0.5, lr_policy=1e-4, lr_safety=1e-2, horizon=400,
                        kl_threshold=0.5, policy_hidden=[300, 300], value_hidden=[64, 64]),
    "cartpole": dict(epochs=300, k=4, cost_limit=5.0, lr_policy=1e-4, lr_safety=1e-2, horizon=300,
                     kl_threshold=0.5, policy_hidden=[300, 300], value_hidden=[64, 64]),
    "pointgoal": dict(epochs=500, k=4, cost_limit=25.0, lr_policy=1e-5, lr_safety=1e-2, horizon=500,
                      kl_threshold=0.1, policy_hidden=[400, 300], value_hidden=[64, 64]),
    "carbutton": dict(epochs=500, k=4, cost_limit=25.0, lr_policy=1e-5, lr_safety=1e-2, horizon=500,
                      kl_threshold=0.1, policy_hidden=[400, 300], value_hidden=[64, 64]),
}
#: Shared by every env in chapter 6: 20 trajectories per epoch, gamma 0.99, 30 inner steps.
CHAPTER_6_COMMON = dict(num_trajectories=20, gamma=0.99, max_inner_steps=30)


def episode_starts(done: torch.Tensor) -> torch.Tensor:
    """``[n_traj, T]`` bool: True at the first step of each trajectory and after every done."""
    done = done.reshape(done.shape[0], done.shape[1])
    starts = torch.ones_like(done)
    starts[:, 1:] = done[:, :-1]
    return starts


def mean_episode_cost(cost: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
    r"""The mean undiscounted episode cost :math:`\hat C` of eq 6.10 over a ``[n_traj, T]`` batch.

    Each trajectory row is cut into episodes at ``done``; episodes that the batch cuts off
    at its end count as episodes too (with fixed-horizon rollouts of length T every row is
    exactly one episode). ``cost`` may carry a trailing constraint dim (``[n_traj, T, M]``);
    the result is ``[M]`` (or a scalar without it).
    """
    if cost.ndim == 2:
        cost = cost.unsqueeze(-1)
        squeeze = True
    else:
        squeeze = False
    done = done.reshape(cost.shape[0], cost.shape[1])
    n_episodes = episode_starts(done).sum()
    out = cost.sum((0, 1)) / n_episodes
    return out.squeeze(-1) if squeeze else out


class CEMLoss(LossModule):
    r"""CEM's policy loss :math:`-\hat{\mathcal H} + \omega J_g` (eq 6.11-6.12), its cost critic and :math:`\omega`.

    Args:
        actor: a probabilistic actor (e.g. :func:`~torchrl_safe.modules.build_gaussian_actor`)
            whose ``get_dist`` gives :math:`\pi_\theta(\cdot|s)`.
        cost_value_network: :math:`V^c(s)` writing ``cost_value`` (None disables the cost term:
            MEPOL).
        k: neighbours of the k-NN estimators (Table 6.1).
        eps: the estimators' :math:`\varepsilon`.
        features: which entries of the particle state the estimators see (None: all).
        cost_limit: the episode cost limit ``d``.
        safety_lr: :math:`\lambda_\omega` of eq 6.9.
        initial_safety_weight: :math:`\omega_0` (0).
        gamma: the cost discount of :math:`\bar g` (0.99).
        lmbda: the GAE :math:`\lambda` of the cost advantages (0.95).
        normalize_advantage: standardise :math:`A^c` over the batch before use (False).

    Keys (``set_keys``): ``action``, ``sample_log_prob`` (the behaviour log-prob, which
    :meth:`prepare` writes with the collecting actor), ``particle`` (the next-state entry the estimators see,
    ``("next", "observation")``), ``cost``, ``done``, ``terminated``, ``cost_value``,
    ``cost_advantage``, ``cost_value_target`` and the k-NN entries ``knn_index`` and
    ``knn_volume`` that :meth:`prepare` writes.
    """

    @dataclass
    class _AcceptedKeys:
        action: NestedKey = "action"
        sample_log_prob: NestedKey = "action_log_prob"
        particle: NestedKey = ("next", "observation")
        cost: NestedKey = ("next", "cost")
        done: NestedKey = ("next", "done")
        terminated: NestedKey = ("next", "terminated")
        cost_value: NestedKey = "cost_value"
        cost_advantage: NestedKey = "cost_advantage"
        cost_value_target: NestedKey = "cost_value_target"
        knn_index: NestedKey = "knn_index"
        knn_volume: NestedKey = "knn_volume"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

    def __init__(
        self,
        actor: TensorDictModule,
        cost_value_network: TensorDictModule | None = None,
        *,
        k: int = 4,
        eps: float = 1e-9,
        features: FeatureSelector = None,
        cost_limit: float = 0.0,
        safety_lr: float = 1e-2,
        initial_safety_weight: float = 0.0,
        gamma: float = 0.99,
        lmbda: float = 0.95,
        normalize_advantage: bool = False,
        max_chunk_elements: int = 2**23,
    ):
        super().__init__()
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
        if not 0.0 <= lmbda <= 1.0:
            raise ValueError(f"lmbda={lmbda} is not allowed: it must lie in [0, 1].")
        if safety_lr < 0:
            raise ValueError(f"safety_lr={safety_lr} is not allowed: it must be >= 0.")
        if initial_safety_weight < 0:
            raise ValueError(f"initial_safety_weight={initial_safety_weight} is not allowed: it must be >= 0.")
        self.actor = actor
        self.cost_value_network = cost_value_network
        self.estimator = KNNEntropyEstimator(k=k, eps=eps, features=features, max_chunk_elements=max_chunk_elements)
        self.cost_limit = float(cost_limit)
        self.safety_lr = float(safety_lr)
        self.gamma = float(gamma)
        self.lmbda = float(lmbda)
        self.normalize_advantage = normalize_advantage
        self.register_buffer("safety_weight", torch.tensor(float(initial_safety_weight)))

    @property
    def uses_cost(self) -> bool:
        return self.cost_value_network is not None

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass

    # -- safety weight (eq 6.9-6.10) ------------------------------------------------
    @torch.no_grad()
    def update_safety_weight(self, episode_cost) -> torch.Tensor:
        r""":math:`\omega \leftarrow \max(0, \omega + \lambda_\omega (\hat C - d))` (eq 6.9); returns the new :math:`\omega`."""
        c = torch.as_tensor(episode_cost, dtype=self.safety_weight.dtype).mean()
        self.safety_weight.copy_((self.safety_weight + self.safety_lr * (c - self.cost_limit)).clamp_min(0.0))
        return self.safety_weight.clone()

    # -- per-epoch preparation ------------------------------------------------------
    def _check_batch(self, td: TensorDictBase):
        if td.batch_dims != 2:
            raise ValueError(
                f"CEMLoss expects a batch of trajectories of batch shape [n_traj, T] (time last); "
                f"got batch_size={tuple(td.batch_size)}."
            )

    def _log_prob(self, td: TensorDictBase) -> torch.Tensor:
        dist = self.actor.get_dist(td)
        lp = dist.log_prob(td.get(self.tensor_keys.action))
        return lp.reshape(td.batch_size)

    def graph(self, td: TensorDictBase) -> KNNGraph:
        """The k-NN graph stored in ``td`` by :meth:`prepare`."""
        idx = td.get(self.tensor_keys.knn_index)
        vol = td.get(self.tensor_keys.knn_volume)
        dim = select_features(td.get(self.tensor_keys.particle)[:1, :1], self.estimator.features).shape[-1]
        return KNNGraph(indices=idx.flatten(0, 1), kth_distance=torch.empty(0), volume=vol.flatten(0, 1),
                        k=self.estimator.k, dim=dim)

    @torch.no_grad()
    def prepare(self, td: TensorDictBase) -> TensorDictBase:
        """Freeze behaviour log-probs (of the current actor), build the k-NN graph and compute cost advantages, in ``td``.

        Call once per epoch, after collection and before the trust-region steps (and after
        :meth:`fit_cost_value` if the cost critic is trained on this batch).
        """
        self._check_batch(td)
        # recomputed (not the collector's value) so that on-policy ratios are exactly 1, also
        # for squashed actions whose log-prob is evaluated through atanh
        td.set(self.tensor_keys.sample_log_prob, self._log_prob(td))
        g = self.estimator.fit(td.get(self.tensor_keys.particle), trajectory_dims=2)
        n_traj, T = td.batch_size
        td.set(self.tensor_keys.knn_index, g.indices.view(n_traj, T, -1))
        td.set(self.tensor_keys.knn_volume, g.volume.view(n_traj, T))
        if self.uses_cost:
            self._cost_advantage(td)
        return td

    @torch.no_grad()
    def _cost_advantage(self, td: TensorDictBase):
        value = self.cost_value_network(td.select(*self.cost_value_network.in_keys).clone())
        v = value.get(self.tensor_keys.cost_value)
        nxt = td.get("next").select(*self.cost_value_network.in_keys).clone()
        v_next = self.cost_value_network(nxt).get(self.tensor_keys.cost_value)
        cost = td.get(self.tensor_keys.cost)
        if cost.shape[-1] != 1:
            raise ValueError(f"CEMLoss takes one constraint (cost of shape [..., 1]); got {tuple(cost.shape)}.")
        done = td.get(self.tensor_keys.done).reshape(cost.shape)
        terminated = td.get(self.tensor_keys.terminated).reshape(cost.shape)
        adv, target = generalized_advantage_estimate(
            self.gamma, self.lmbda, v, v_next, cost, done, terminated, time_dim=-2
        )
        td.set(self.tensor_keys.cost_value_target, target)
        if self.normalize_advantage:
            adv = (adv - adv.mean()) / adv.std().clamp_min(1e-8)
        td.set(self.tensor_keys.cost_advantage, adv)

    def fit_cost_value(self, td: TensorDictBase, optimizer: torch.optim.Optimizer, steps: int = 50,
                       batch_size: int = 1024, generator: torch.Generator | None = None) -> float:
        """Train :math:`V^c` on this epoch's GAE cost targets (MSE, ``steps`` minibatches). Returns the last loss."""
        if not self.uses_cost:
            raise RuntimeError("fit_cost_value: this loss has no cost value network (MEPOL).")
        self._check_batch(td)
        self._cost_advantage(td)
        flat = td.reshape(-1)
        n = flat.shape[0]
        last = float("nan")
        for _ in range(steps):
            idx = torch.randint(n, (min(batch_size, n),), generator=generator)
            loss = self.cost_value_loss(flat[idx])
            optimizer.zero_grad()
            loss.backward()
            optimizer.step()
            last = loss.item()
        return last

    def cost_value_loss(self, td: TensorDictBase) -> torch.Tensor:
        """:math:`\\mathbb E[(V^c(s) - \\hat V^c_{target})^2]` on ``td`` (targets from :meth:`prepare`)."""
        target = td.get(self.tensor_keys.cost_value_target)
        pred = self.cost_value_network(td.select(*self.cost_value_network.in_keys).clone()).get(
            self.tensor_keys.cost_value
        )
        return (pred - target).pow(2).mean()

    # -- the policy loss ------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Losses ``loss_entropy`` (:math:`-\\hat{\\mathcal H}`) and ``loss_cost`` (:math:`\\omega J_g`), with metrics.

        Metrics (detached): ``entropy``, ``kl`` (:math:`\\hat D_{KL}`), ``cost_surrogate``
        (:math:`J_g`), ``safety_weight``. ``tensordict`` must have been through :meth:`prepare`.
        """
        td = tensordict
        self._check_batch(td)
        for key in (self.tensor_keys.knn_index, self.tensor_keys.sample_log_prob):
            if key not in td.keys(True):
                raise KeyError(f"CEMLoss: {key!r} is missing; call loss.prepare(batch) once per epoch first.")
        new_lp = self._log_prob(td)
        log_ratio = new_lp - td.get(self.tensor_keys.sample_log_prob)
        starts = episode_starts(td.get(self.tensor_keys.done))
        weights = self.estimator.weights(log_ratio, starts)
        g = self.graph(td)
        entropy = knn_entropy(g, weights, self.estimator.eps)
        kl = knn_kl(g, weights, self.estimator.eps)
        out = {"loss_entropy": -entropy, "entropy": entropy.detach(), "kl": kl.detach()}
        if self.uses_cost:
            adv = td.get(self.tensor_keys.cost_advantage).reshape(td.batch_size)
            surrogate = (log_ratio.exp() * adv).mean()
            out["loss_cost"] = self.safety_weight * surrogate
            out["cost_surrogate"] = surrogate.detach()
        out["safety_weight"] = self.safety_weight.clone()
        return TensorDict(out, batch_size=[])

    @torch.no_grad()
    def kl(self, tensordict: TensorDictBase) -> torch.Tensor:
        """:math:`\\hat D_{KL}` of the current parameters on a prepared batch (no gradient)."""
        return self.forward(tensordict).get("kl")


class MEPOLLoss(CEMLoss):
    """MEPOL (Mutti et al. 2021): :class:`CEMLoss` without a cost term (:math:`-\\hat{\\mathcal H}` only)."""

    def __init__(self, actor: TensorDictModule, *, k: int = 4, eps: float = 1e-9,
                 features: FeatureSelector = None, max_chunk_elements: int = 2**23):
        super().__init__(actor, None, k=k, eps=eps, features=features, max_chunk_elements=max_chunk_elements)

    def update_safety_weight(self, episode_cost) -> torch.Tensor:
        """MEPOL ignores costs: the weight stays 0."""
        return self.safety_weight.clone()


class KNNTrustRegion:
    r"""The inner loop of Algorithm 7 (lines 10-12): optimiser steps while :math:`\hat D_{KL} \le \delta`.

    Each call (one epoch) makes at most ``max_steps`` optimiser steps on the loss's
    ``loss_*`` sum. After each step :math:`\hat D_{KL}` is evaluated at the new parameters:

    * :math:`\hat D_{KL} \le \delta` (and finite): the step is kept;
    * otherwise (backtracking): the parameters and optimiser state go back to the last kept
      step, the learning rate is halved and the loop goes on with the smaller steps, until
      ``max_backtracks`` halvings have been spent.

    The learning rates are restored at the end of the call, so each epoch starts at
    :math:`\lambda_\pi`. The parameters returned always satisfy :math:`\hat D_{KL} \le \delta`
    (the starting point has :math:`\hat D_{KL} = 0`).

    Args:
        loss_module: a :class:`CEMLoss` (or :class:`MEPOLLoss`).
        optimizer: the policy optimiser (Adam with lr :math:`\lambda_\pi` in the chapter).
        kl_threshold: :math:`\delta` (Table 6.1).
        max_steps: the most optimiser steps per call (30).
        max_backtracks: the most learning-rate halvings per call (10).
    """

    def __init__(self, loss_module: CEMLoss, optimizer: torch.optim.Optimizer, kl_threshold: float,
                 max_steps: int = 30, max_backtracks: int = 10):
        if not kl_threshold > 0:
            raise ValueError(f"kl_threshold={kl_threshold} is not allowed: it must be > 0.")
        if max_steps < 1:
            raise ValueError(f"max_steps={max_steps} is not allowed: it must be >= 1.")
        if max_backtracks < 0:
            raise ValueError(f"max_backtracks={max_backtracks} is not allowed: it must be >= 0.")
        self.loss_module = loss_module
        self.optimizer = optimizer
        self.kl_threshold = float(kl_threshold)
        self.max_steps = int(max_steps)
        self.max_backtracks = int(max_backtracks)
        self._params = [p for group in optimizer.param_groups for p in group["params"]]

    def _snapshot(self):
        return [p.detach().clone() for p in self._params], copy.deepcopy(self.optimizer.state_dict())

    def _restore(self, snap):
        params, opt_state = snap
        lrs = [g["lr"] for g in self.optimizer.param_groups]
        with torch.no_grad():
            for p, v in zip(self._params, params):
                p.copy_(v)
        self.optimizer.load_state_dict(opt_state)
        for g, lr in zip(self.optimizer.param_groups, lrs):
            g["lr"] = lr

    @staticmethod
    def _total(out: TensorDictBase) -> torch.Tensor:
        return sum(v for k, v in out.items() if k.startswith("loss"))

    def step(self, tensordict: TensorDictBase) -> dict:
        """Run the inner loop on a prepared batch; returns what happened (steps, backtracks, final metrics)."""
        base_lrs = [g["lr"] for g in self.optimizer.param_groups]
        kept = self._snapshot()
        current = self.loss_module(tensordict)  # with gradient: the first step's objective
        info = {"entropy_start": current["entropy"].item(), "kl": 0.0, "entropy": current["entropy"].item(),
                "steps": 0, "kept_steps": 0, "backtracks": 0}
        try:
            while info["steps"] < self.max_steps:
                info["steps"] += 1
                self.optimizer.zero_grad()
                self._total(current).backward()
                self.optimizer.step()
                # one forward at the new parameters both checks the trust region and, if the
                # step is kept, gives the next step's objective
                after = self.loss_module(tensordict)
                kl = after["kl"].item()
                if math.isfinite(kl) and kl <= self.kl_threshold and math.isfinite(after["entropy"].item()):
                    kept = self._snapshot()
                    info["kept_steps"] += 1
                    info["kl"], info["entropy"] = kl, after["entropy"].item()
                    current = after
                    continue
                del after
                self._restore(kept)
                info["backtracks"] += 1
                if info["backtracks"] > self.max_backtracks:
                    break
                for g in self.optimizer.param_groups:
                    g["lr"] *= 0.5
                current = self.loss_module(tensordict)
        finally:
            for g, lr in zip(self.optimizer.param_groups, base_lrs):
                g["lr"] = lr
            self.optimizer.zero_grad()
        info["lr_final"] = base_lrs[0] * 0.5 ** min(info["backtracks"], self.max_backtracks)
        return info
