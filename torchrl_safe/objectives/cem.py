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
from tensordict.nn import TensorDictModule, dispatch
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, default_value_kwargs
from torchrl.objectives.value import GAE, TD0Estimator, TD1Estimator, TDLambdaEstimator, ValueEstimatorBase

from torchrl_safe.estimators.knn import (
    FeatureSelector,
    KNNEntropyEstimator,
    KNNGraph,
    knn_entropy,
    knn_kl,
    select_features,
)
from torchrl_safe.objectives.lazy_keys import LazyInKeys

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


COST_PER = ("episode", "trajectory")


def mean_episode_cost(cost: torch.Tensor, done: torch.Tensor, per: str = "episode") -> torch.Tensor:
    r"""The mean undiscounted episode cost :math:`\hat C` of eq 6.10 over a ``[n_traj, T]`` batch.

    ``per="episode"``: each trajectory row is cut into episodes at ``done``; episodes that the
    batch cuts off at its end count as episodes too. ``per="trajectory"``: the cost summed over
    each ``T``-step row, averaged over the ``n_traj`` rows, whatever resets happen inside a row:
    eq 6.10's :math:`\frac{1}{N_T}\sum_n \sum_{t=1}^T c_t` over :math:`N_T` trajectories of
    length ``T``. With fixed-horizon rollouts (BasicNav, MountainCar, CartPole without
    termination) every row is one episode and both agree; CartPole with termination has
    several short episodes per row, and only ``"trajectory"`` measures the cost of ``T`` steps.
    ``cost`` may carry a trailing constraint dim (``[n_traj, T, M]``); the result is ``[M]``
    (or a scalar without it).
    """
    if per not in COST_PER:
        raise ValueError(f"per={per!r} is not allowed; allowed: {', '.join(COST_PER)}.")
    if cost.ndim == 2:
        cost = cost.unsqueeze(-1)
        squeeze = True
    else:
        squeeze = False
    done = done.reshape(cost.shape[0], cost.shape[1])
    n_episodes = episode_starts(done).sum() if per == "episode" else cost.shape[0]
    out = cost.sum((0, 1)) / n_episodes
    return out.squeeze(-1) if squeeze else out


def _under_next(key: NestedKey, name: str) -> NestedKey:
    """``("next", *rest)`` -> ``rest``: torchrl's value estimators read rewards and dones under ``"next"``."""
    t = (key,) if isinstance(key, str) else tuple(key)
    if len(t) < 2 or t[0] != "next":
        raise ValueError(
            f"CEMLoss: the {name} key {key!r} is not allowed: it must be an entry of the step's 'next' "
            f"tensordict, such as ('next', {t[-1]!r}), where the value estimator reads it."
        )
    return t[1] if len(t) == 2 else t[1:]


class CEMLoss(LazyInKeys, LossModule):
    r"""CEM's policy loss :math:`-\hat{\mathcal H} + \omega J_g` (eq 6.11-6.12), its cost critic and :math:`\omega`.

    Args:
        actor: a probabilistic actor whose ``get_dist`` gives :math:`\pi_\theta(\cdot|s)`: the
            library's :func:`~torchrl_safe.modules.build_gaussian_actor` or any torchrl
            ``ProbabilisticActor`` (e.g. ``TanhNormal``). A distribution without an event
            dimension has its per-dimension log-probs summed.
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
        reduction: how the cost surrogate's per-step terms :math:`\omega\, r_n A^c_n` are
            reduced into ``loss_cost``: ``"mean"`` (default: eq 6.12, and what
            :class:`KNNTrustRegion` needs), ``"sum"`` or ``"none"`` (``[n_traj, T]``).
            ``loss_entropy`` is one estimate over the whole batch (the k-NN graph couples all
            particles), so it is a scalar under every reduction.
        cost_units: the units of :math:`J_g`. ``"episode"`` (default): each per-step term is
            multiplied by ``T``, so :math:`J_g = \frac{1}{n_{traj}} \sum_{n,t} r_{n,t} A^c_{n,t}`
            estimates the change of the *episode* cost, the quantity :math:`\hat g` of eq 6.10 whose
            sign and size move :math:`\omega` (eq 6.9): both halves of the Lagrangian (eq 6.3-6.4)
            then share one unit, and :math:`\omega` is the exchange rate of nats per unit of episode
            cost. ``"step"``: the text's eq 6.12-6.13, the per-sample mean
            :math:`\frac1N \sum_n r_n A^c_n` (about :math:`\bar g = g / (T(1-\gamma))` by eq 6.7, so
            :math:`\omega` must grow about ``T`` times larger before the constraint bites; by
            Theorem 6.1 both have the same solutions, with :math:`\omega` rescaled).
        cost_estimate: ``"advantage"`` (default, eq 6.12: per-step ratios times :math:`A^c`) or
            ``"trajectory"``: the batch's cost reweighted with the entropy's self-normalised
            trajectory importance weights :math:`w_i` (Mutti et al.'s, cumulative along each
            trajectory), :math:`J_g = T \sum_i w_i c_i - \hat C(\theta')` in episode units
            (divided by ``T`` in step units). It credits every earlier action of a trajectory
            with a later cost (MountainCar's energy builds over ~100 steps, beyond GAE's horizon),
            at the price of the variance of trajectory-level importance weights.
        multiplier: how :math:`\omega` follows the episode cost. ``"gradient"`` (default): eq 6.9's
            projected ascent. ``"pid"``: a departure from the text, the PID Lagrangian of Stooke, Achiam
            and Abbeel (2020): with :math:`\Delta_t = \hat C_t - d`, the integral
            :math:`I \leftarrow \max(0, I + \lambda_\omega \Delta_t)` (eq 6.9's own update) and
            :math:`\omega = \max(0, I + K_p \Delta_t + K_d \max(0, \hat C_t - \hat C_{t-1}))`. With
            :math:`K_p = K_d = 0` it is eq 6.9 step for step. The proportional term lets :math:`\omega` rise
            as soon as the cost exceeds ``d`` and fall as soon as it is back under, where eq 6.9 needs the
            epochs it took to accumulate (on BasicNav an early cost of 30-70 drove :math:`\omega` to 0.2,
            the entropy fell below its initial value, and :math:`\omega` took 25-40 epochs to decay while
            the cost sat near 0). Measured on MountainCar (:math:`K_p = 0.08`, :math:`\lambda_\omega =
            0.001`, 100 epochs, 3 seeds; ``benchmarks/results/cem_mountaincar.md``) it ended with a six times
            smaller :math:`\omega` but no higher entropy and three times the cost of eq 6.9.
        pid_kp: :math:`K_p` (``multiplier="pid"``), in :math:`\omega` per unit of episode cost over ``d``.
        pid_kd: :math:`K_d` (``multiplier="pid"``), on the epoch-to-epoch rise of :math:`\hat C`.

    The cost advantage: the text defines :math:`A^c = Q^c(s, a) - V^c(s)` (eq 6.12) and trains both
    critics. With :math:`Q^c` fitted to :math:`c + \gamma V^c(s')` on the same on-policy data,
    :math:`Q^c - V^c` is in expectation the one-step TD advantage
    :math:`c + \gamma V^c(s') - V^c(s)`, which ``make_value_estimator(ValueEstimators.TD0)``
    gives without a second network (the recipe's ``algo.advantage=td0``). The default is GAE
    (:math:`\lambda = 0.95`), a lower-variance mix of the n-step forms.

    The batch (Algorithm 7) is ``[n_traj, T]``, time last, and no other shape: the k-NN graph
    is built over all ``n_traj * T`` next-states of the batch and the importance weights are
    cumulative products along each trajectory, so a flat ``[N]`` batch or extra leading dims
    would change the estimator, not just its layout. ``env.rollout(T)`` in an env of batch size
    ``[n_traj]`` gives that shape (a ``Collector`` batch ``[n_envs, T]`` too).

    Keys (``set_keys``): ``action``, ``sample_log_prob`` (the behaviour log-prob, which
    :meth:`prepare` writes with the collecting actor), ``particle`` (the next-state entry the
    estimators see, ``("next", "observation")``), ``cost`` (``("next", "cost")``, float
    ``[n_traj, T, 1]`` of the cost value network's dtype: CEM has one constraint), ``done``,
    ``terminated``, ``cost_value`` (the key the cost value network writes), ``cost_advantage``,
    ``cost_value_target`` and the k-NN entries ``knn_index`` and ``knn_volume`` that
    :meth:`prepare` writes. ``cost``, ``done`` and ``terminated`` must lie under ``"next"``.

    Value estimator: the cost advantages and targets come from ``self.value_estimator``,
    torchrl's :class:`~torchrl.objectives.value.GAE` by default (``gamma``, ``lmbda``);
    :meth:`make_value_estimator` takes ``ValueEstimators.TD0``, ``TD1``, ``TDLambda`` or a
    ready estimator instead (``VTrace`` is refused: it needs behaviour log-probs per step that
    the estimator, not this loss, would own).

    Differences from torchrl's losses, on purpose: the outputs are ``loss_entropy`` (the
    negated entropy estimate) and ``loss_cost``, not ``loss_actor``; ``forward`` needs a batch
    that went through :meth:`prepare` (the k-NN graph and frozen behaviour log-probs are per
    epoch, not per call); there are no target networks, masks or priorities (on-policy, whole
    trajectories).

    The tensordict-free call takes the :attr:`in_keys` as keyword arguments, nested keys
    joined by ``_`` (``next_observation``, ``next_done``, ``knn_index``, ...), and returns
    the :attr:`out_keys` in order.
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
    default_value_estimator = ValueEstimators.GAE
    REDUCTIONS = ("mean", "sum", "none")
    COST_UNITS = ("episode", "step")
    COST_ESTIMATES = ("advantage", "trajectory")
    MULTIPLIERS = ("gradient", "pid")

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
        reduction: str | None = None,
        cost_units: str = "episode",
        cost_estimate: str = "advantage",
        multiplier: str = "gradient",
        pid_kp: float = 0.0,
        pid_kd: float = 0.0,
    ):
        super().__init__()
        if multiplier not in self.MULTIPLIERS:
            raise ValueError(f"multiplier={multiplier!r} is not allowed; allowed: {', '.join(self.MULTIPLIERS)}.")
        for name, gain in (("pid_kp", pid_kp), ("pid_kd", pid_kd)):
            if not gain >= 0:
                raise ValueError(f"{name}={gain} is not allowed: it must be >= 0.")
        if cost_units not in self.COST_UNITS:
            raise ValueError(f"cost_units={cost_units!r} is not allowed; allowed: {', '.join(self.COST_UNITS)}.")
        if cost_estimate not in self.COST_ESTIMATES:
            raise ValueError(
                f"cost_estimate={cost_estimate!r} is not allowed; allowed: {', '.join(self.COST_ESTIMATES)}."
            )
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
        if not 0.0 <= lmbda <= 1.0:
            raise ValueError(f"lmbda={lmbda} is not allowed: it must lie in [0, 1].")
        if safety_lr < 0:
            raise ValueError(f"safety_lr={safety_lr} is not allowed: it must be >= 0.")
        if initial_safety_weight < 0:
            raise ValueError(f"initial_safety_weight={initial_safety_weight} is not allowed: it must be >= 0.")
        reduction = "mean" if reduction is None else reduction
        if reduction not in self.REDUCTIONS:
            raise ValueError(f"reduction={reduction!r} is not allowed; allowed: {', '.join(self.REDUCTIONS)}.")
        if not hasattr(actor, "get_dist"):
            raise TypeError(
                f"CEMLoss: the actor ({type(actor).__name__}) has no get_dist: give a probabilistic actor "
                "(torchrl's ProbabilisticActor or torchrl_safe.modules.build_gaussian_actor)."
            )
        self.actor = actor
        self.cost_value_network = cost_value_network
        self.estimator = KNNEntropyEstimator(k=k, eps=eps, features=features, max_chunk_elements=max_chunk_elements)
        self.cost_limit = float(cost_limit)
        self.safety_lr = float(safety_lr)
        self.gamma = float(gamma)
        self.lmbda = float(lmbda)
        self.normalize_advantage = normalize_advantage
        self.reduction = reduction
        self.cost_units = cost_units
        self.cost_estimate = cost_estimate
        self._in_keys = None
        self._out_keys = None
        self.register_buffer("safety_weight", torch.tensor(float(initial_safety_weight)))
        self.multiplier = multiplier
        self.pid_kp, self.pid_kd = float(pid_kp), float(pid_kd)
        if multiplier == "pid":  # only then: a gradient-mode state_dict is what it always was
            self.register_buffer("pid_integral", torch.tensor(float(initial_safety_weight)))
            self.register_buffer("pid_previous_cost", torch.tensor(float("nan")))

    @property
    def uses_cost(self) -> bool:
        return self.cost_value_network is not None

    # -- keys -----------------------------------------------------------------------
    def _estimator_keys(self) -> dict:
        k = self.tensor_keys
        return {
            "value": k.cost_value,
            "reward": _under_next(k.cost, "cost"),
            "done": _under_next(k.done, "done"),
            "terminated": _under_next(k.terminated, "terminated"),
            "advantage": k.cost_advantage,
            "value_target": k.cost_value_target,
        }

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None
        if self.uses_cost:
            keys = self._estimator_keys()  # checks the cost/done keys lie under "next"
            if self._value_estimator is not None:
                self._value_estimator.set_keys(**keys)

    def _set_in_keys(self):
        k = self.tensor_keys
        keys = [*self.actor.in_keys, k.action, k.sample_log_prob, k.particle, k.done, k.knn_index, k.knn_volume]
        if self.uses_cost:
            keys.append(k.cost_advantage if self.cost_estimate == "advantage" else k.cost)
        self._in_keys = list(dict.fromkeys(keys))

    @property
    def out_keys(self):
        if self._out_keys is None:
            keys = ["loss_entropy", "entropy", "kl", "safety_weight"]
            if self.uses_cost:
                keys[1:1] = ["loss_cost"]
                keys.append("cost_surrogate")
            self._out_keys = keys
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def _get(self, td: TensorDictBase, key: NestedKey, what: str, hint: str = "") -> torch.Tensor:
        value = td.get(key, None)
        if value is None:
            raise KeyError(
                f"{type(self).__name__}: the batch has no {key!r} ({what}).{(' ' + hint) if hint else ''} "
                f"Rename the key with loss.set_keys(...) if the data uses another name."
            )
        return value

    # -- value estimator ------------------------------------------------------------
    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """The estimator of the cost advantages :math:`A^c` and the targets of :math:`V^c`.

        ``ValueEstimators.GAE`` (default, with this loss's ``gamma`` and ``lmbda``), ``TD0``,
        ``TD1``, ``TDLambda``, or a torchrl ``ValueEstimatorBase`` instance or subclass.
        ``gamma``/``lmbda`` given here replace the loss's. Returns the loss.
        """
        if not self.uses_cost:
            raise RuntimeError(
                f"{type(self).__name__} has no cost value network, so no value estimator: MEPOL's loss has no TD "
                "target (give CEMLoss a cost_value_network for the cost advantages)."
            )
        if value_type is None:
            value_type = self.default_value_estimator
        if isinstance(value_type, ValueEstimatorBase) or (
            isinstance(value_type, type) and issubclass(value_type, ValueEstimatorBase)
        ):
            if isinstance(value_type, type):
                hyperparams.setdefault("value_network", self.cost_value_network)
            LossModule.make_value_estimator(self, value_type, **hyperparams)
            if isinstance(value_type, type):
                self._value_estimator.set_keys(**self._estimator_keys())
            return self
        classes = {ValueEstimators.GAE: GAE, ValueEstimators.TD0: TD0Estimator,
                   ValueEstimators.TD1: TD1Estimator, ValueEstimators.TDLambda: TDLambdaEstimator}
        if value_type not in classes:
            raise NotImplementedError(
                f"CEMLoss: value estimator {value_type} is not supported; use ValueEstimators.GAE (the default), "
                "TD0, TD1 or TDLambda, or pass an estimator instance."
            )
        hp = dict(default_value_kwargs(value_type))
        hp["gamma"] = self.gamma
        if "lmbda" in hp:
            hp["lmbda"] = self.lmbda
        hp.update(hyperparams)
        self.gamma = float(hp["gamma"])
        if "lmbda" in hp:
            self.lmbda = float(hp["lmbda"])
        hp.setdefault("skip_existing", False)  # V^c changes between calls in one epoch: never reuse values
        self.value_type = value_type
        self._value_estimator = classes[value_type](value_network=self.cost_value_network, **hp)
        self._value_estimator.set_keys(**self._estimator_keys())
        return self

    # -- safety weight (eq 6.9-6.10) ------------------------------------------------
    @torch.no_grad()
    def update_safety_weight(self, episode_cost) -> torch.Tensor:
        r""":math:`\omega \leftarrow \max(0, \omega + \lambda_\omega (\hat C - d))` (eq 6.9), or the PID form
        (``multiplier="pid"``, see the class); returns the new :math:`\omega`."""
        c = torch.as_tensor(episode_cost, dtype=self.safety_weight.dtype).mean()
        if self.multiplier == "gradient":
            self.safety_weight.copy_((self.safety_weight + self.safety_lr * (c - self.cost_limit)).clamp_min(0.0))
            return self.safety_weight.clone()
        error = c - self.cost_limit
        self.pid_integral.copy_((self.pid_integral + self.safety_lr * error).clamp_min(0.0))
        prev = self.pid_previous_cost
        rise = torch.zeros_like(c) if torch.isnan(prev) else (c - prev).clamp_min(0.0)
        self.pid_previous_cost.copy_(c)
        self.safety_weight.copy_((self.pid_integral + self.pid_kp * error + self.pid_kd * rise).clamp_min(0.0))
        return self.safety_weight.clone()

    # -- per-epoch preparation ------------------------------------------------------
    def _check_batch(self, td: TensorDictBase):
        if td.batch_dims != 2:
            raise ValueError(
                f"{type(self).__name__} expects a batch of trajectories of batch shape [n_traj, T] (time last); "
                f"got batch_size={tuple(td.batch_size)}. The k-NN graph spans every next-state of the batch and "
                f"the importance weights accumulate along each trajectory, so the trajectory layout is part of "
                f"the estimator: collect with env.rollout(T) in an env of batch size [n_traj], or reshape a "
                f"flat batch of whole trajectories with td.reshape(n_traj, T)."
            )
        names = td.names if td._has_names() else [None, None]
        if names[0] == "time":
            raise ValueError(
                f"{type(self).__name__}: the batch's time dimension is first (names={names}); it must be last, "
                "[n_traj, T]: transpose it with td.transpose(0, 1)."
            )

    def _log_prob(self, td: TensorDictBase) -> torch.Tensor:
        action = self._get(td, self.tensor_keys.action, "the action taken")
        dist = self.actor.get_dist(td)
        lp = dist.log_prob(action)
        if lp.dim() > td.batch_dims:  # a distribution without an event dim: independent action entries
            lp = lp.flatten(td.batch_dims).sum(-1)
        if lp.shape != td.batch_size:
            raise ValueError(
                f"{type(self).__name__}: the actor's log-prob has shape {tuple(lp.shape)}; expected the batch "
                f"shape {tuple(td.batch_size)} (one log-prob per step)."
            )
        return lp

    def graph(self, td: TensorDictBase) -> KNNGraph:
        """The k-NN graph stored in ``td`` by :meth:`prepare`."""
        hint = "call loss.prepare(batch) once per epoch first."
        idx = self._get(td, self.tensor_keys.knn_index, "the k-NN neighbours", hint)
        vol = self._get(td, self.tensor_keys.knn_volume, "the k-NN ball volumes", hint)
        particle = self._get(td, self.tensor_keys.particle, "the next-states the estimators see")
        dim = select_features(particle[:1, :1], self.estimator.features).shape[-1]
        return KNNGraph(indices=idx.flatten(0, 1), kth_distance=torch.empty(0), volume=vol.flatten(0, 1),
                        k=self.estimator.k, dim=dim)

    @torch.no_grad()
    def prepare(self, td: TensorDictBase) -> TensorDictBase:
        """Freeze behaviour log-probs (of the current actor), build the k-NN graph and compute cost advantages, in ``td``.

        Call once per epoch, after collection and before the trust-region steps (and after
        :meth:`fit_cost_value` if the cost critic is trained on this batch).
        """
        self._check_batch(td)
        if self.uses_cost:
            self._checked_cost(td)  # before any network runs: a wrong cost is named, not a matmul dtype error
        # recomputed (not the collector's value) so that on-policy ratios are exactly 1, also
        # for squashed actions whose log-prob is evaluated through atanh
        td.set(self.tensor_keys.sample_log_prob, self._log_prob(td))
        particle = self._get(td, self.tensor_keys.particle, "the next-states the estimators see")
        g = self.estimator.fit(particle, trajectory_dims=2)
        n_traj, T = td.batch_size
        td.set(self.tensor_keys.knn_index, g.indices.view(n_traj, T, -1))
        td.set(self.tensor_keys.knn_volume, g.volume.view(n_traj, T))
        if self.uses_cost:
            self._cost_advantage(td)
        return td

    def _value_dtype(self) -> torch.dtype:
        for p in self.cost_value_network.parameters():
            return p.dtype
        return torch.get_default_dtype()

    def _checked_cost(self, td: TensorDictBase) -> torch.Tensor:
        key = self.tensor_keys.cost
        cost = self._get(td, key, "the per-step cost")
        expected = (*td.batch_size, 1)
        dtype = self._value_dtype()
        if not cost.is_floating_point() or cost.dtype != dtype:
            raise TypeError(
                f"{type(self).__name__}: the cost at {key!r} is {cost.dtype} of shape {tuple(cost.shape)}; expected "
                f"{dtype} (the cost value network's dtype) of shape {list(expected)}. torchrl's "
                "SafetyGymnasiumWrapper writes a float64 [*B] cost: add "
                "torchrl_safe.transforms.SafetyGymnasiumCostAdapter to the env."
            )
        if tuple(cost.shape) != expected:
            more = (f" CEM takes one constraint; this cost has {cost.shape[-1]}."
                    if cost.ndim == len(expected) and tuple(cost.shape[:-1]) == tuple(td.batch_size) else "")
            raise ValueError(
                f"{type(self).__name__}: the cost at {key!r} has shape {tuple(cost.shape)}; expected "
                f"[n_traj, T, 1] = {list(expected)}.{more}"
            )
        return cost

    @torch.no_grad()
    def _cost_advantage(self, td: TensorDictBase):
        cost = self._checked_cost(td)
        work = td.copy()  # the estimator writes the values it computes into its input: keep them out of td
        for key, what in ((self.tensor_keys.done, "the done flags"),
                          (self.tensor_keys.terminated, "the termination flags")):
            flag = self._get(td, key, what)
            if flag.numel() != cost.numel():
                raise ValueError(
                    f"{type(self).__name__}: {key!r} has shape {tuple(flag.shape)}; expected [n_traj, T, 1] = "
                    f"{list(cost.shape)}."
                )
            work.set(key, flag.reshape(cost.shape))
        self.value_estimator(work)
        adv = work.get(self.tensor_keys.cost_advantage)
        td.set(self.tensor_keys.cost_value_target, work.get(self.tensor_keys.cost_value_target))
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
        target = self._get(td, self.tensor_keys.cost_value_target, "the cost value targets",
                           "call loss.prepare(batch) first.")
        pred = self.cost_value_network(td.select(*self.cost_value_network.in_keys).clone()).get(
            self.tensor_keys.cost_value
        )
        return (pred - target).pow(2).mean()

    # -- the policy loss ------------------------------------------------------------
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Losses ``loss_entropy`` (:math:`-\\hat{\\mathcal H}`, eq 6.11) and ``loss_cost``
        (:math:`\\omega J_g`, eq 6.12).

        Metrics (detached): ``entropy``, ``kl`` (:math:`\\hat D_{KL}`, Algorithm 7 line 10),
        ``cost_surrogate`` (:math:`J_g`), ``safety_weight``. ``tensordict`` must have been
        through :meth:`prepare`.
        """
        td = tensordict
        self._check_batch(td)
        hint = "call loss.prepare(batch) once per epoch first."
        behaviour = self._get(td, self.tensor_keys.sample_log_prob, "the behaviour log-probs", hint)
        g = self.graph(td)
        new_lp = self._log_prob(td)
        log_ratio = new_lp - behaviour.reshape(td.batch_size)
        starts = episode_starts(self._get(td, self.tensor_keys.done, "the done flags"))
        weights = self.estimator.weights(log_ratio, starts)
        entropy = knn_entropy(g, weights, self.estimator.eps)
        kl = knn_kl(g, weights, self.estimator.eps)
        out = {"loss_entropy": -entropy, "entropy": entropy.detach(), "kl": kl.detach()}
        if self.uses_cost:
            T = td.batch_size[1]
            # "episode": J_g in episode-cost units, the units of eq 6.10's g that moves omega;
            # "step": eq 6.12-6.13's per-sample mean (about g / T, eq 6.7 up to 1 / (1 - gamma))
            unit = float(T) if self.cost_units == "episode" else 1.0
            if self.cost_estimate == "advantage":
                adv = self._get(td, self.tensor_keys.cost_advantage, "the cost advantages", hint)
                terms = unit * log_ratio.exp() * adv.reshape(td.batch_size)
            else:
                # the importance-weighted cost of the batch under theta, with the entropy's
                # self-normalised trajectory weights (every earlier action of a trajectory is
                # credited); minus its on-policy value, so that J_g(theta') = 0
                cost = self._checked_cost(td).reshape(td.batch_size)
                n = cost.numel()
                terms = unit * (n * weights.reshape(td.batch_size) - 1.0) * cost
            surrogate = terms.mean()
            reduced = {"mean": surrogate, "sum": terms.sum(), "none": terms}[self.reduction]
            out["loss_cost"] = self.safety_weight * reduced
            out["cost_surrogate"] = surrogate.detach()
        out["safety_weight"] = self.safety_weight.clone()
        return TensorDict(out, batch_size=[])

    @torch.no_grad()
    def kl(self, tensordict: TensorDictBase) -> torch.Tensor:
        """:math:`\\hat D_{KL}` of the current parameters on a prepared batch (no gradient)."""
        return self.forward(tensordict).get("kl")


class MEPOLLoss(CEMLoss):
    """MEPOL (Mutti et al. 2021): :class:`CEMLoss` without a cost term.

    Only :math:`-\\hat{\\mathcal H}` (eq 6.11 with :math:`\\omega = 0`).

    Same keys, batch shape and tensordict-free call as :class:`CEMLoss`; it reads no cost and
    has no value estimator (:meth:`make_value_estimator` raises).
    """

    def __init__(self, actor: TensorDictModule, *, k: int = 4, eps: float = 1e-9,
                 features: FeatureSelector = None, max_chunk_elements: int = 2**23, reduction: str | None = None):
        super().__init__(actor, None, k=k, eps=eps, features=features, max_chunk_elements=max_chunk_elements,
                         reduction=reduction)

    def update_safety_weight(self, episode_cost) -> torch.Tensor:
        """MEPOL ignores costs: the weight stays 0."""
        return self.safety_weight.clone()


class KNNTrustRegion:
    r"""The inner loop of Algorithm 7 (lines 10-12): optimiser steps while :math:`\hat D_{KL} \le \delta`.

    Each call (one epoch) makes at most ``max_steps`` optimiser steps on the loss's
    ``loss_*`` sum. After each step :math:`\hat D_{KL}` is evaluated at the new parameters:

    * :math:`\hat D_{KL} \le \delta` (and finite): the step is kept;
    * otherwise, with ``semantics="mepol"`` (default; MEPOL's own code, Mutti et al. 2021):
      the parameters (only) go back to the last kept step and the step is retried from there
      at half, a quarter, ... of the learning rate (at most ``max_backtracks`` halvings) until
      one retry is valid, which is kept; then the epoch's inner loop **ends**. Rejected retries
      do not count toward ``max_steps``. Algorithm 7's line 10 ("while
      :math:`D_{KL} \le \delta`") reads the same way: stepping stops at the trust region's
      boundary;
    * with ``semantics="continue"`` (the library's earlier loop): the parameters and
      optimiser state go back to the last kept step, the learning rate is halved and the loop
      goes on with the smaller steps (rejected attempts count toward ``max_steps``), until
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
        semantics: ``"mepol"`` or ``"continue"`` (above).
    """

    SEMANTICS = ("mepol", "continue")

    def __init__(self, loss_module: CEMLoss, optimizer: torch.optim.Optimizer, kl_threshold: float,
                 max_steps: int = 30, max_backtracks: int = 10, semantics: str = "mepol"):
        if semantics not in self.SEMANTICS:
            raise ValueError(f"semantics={semantics!r} is not allowed; allowed: {', '.join(self.SEMANTICS)}.")
        self.semantics = semantics
        if not kl_threshold > 0:
            raise ValueError(f"kl_threshold={kl_threshold} is not allowed: it must be > 0.")
        if max_steps < 1:
            raise ValueError(f"max_steps={max_steps} is not allowed: it must be >= 1.")
        if max_backtracks < 0:
            raise ValueError(f"max_backtracks={max_backtracks} is not allowed: it must be >= 0.")
        if getattr(loss_module, "reduction", "mean") != "mean":
            raise ValueError(
                f"KNNTrustRegion needs a loss with reduction='mean' (eq 6.12's surrogate); this one has "
                f"reduction={loss_module.reduction!r}."
            )
        self.loss_module = loss_module
        self.optimizer = optimizer
        self.kl_threshold = float(kl_threshold)
        self.max_steps = int(max_steps)
        self.max_backtracks = int(max_backtracks)
        self._params = [p for group in optimizer.param_groups for p in group["params"]]

    def _snapshot(self):
        return [p.detach().clone() for p in self._params], copy.deepcopy(self.optimizer.state_dict())

    def _restore(self, snap, optimizer_state: bool = True):
        params, opt_state = snap
        lrs = [g["lr"] for g in self.optimizer.param_groups]
        with torch.no_grad():
            for p, v in zip(self._params, params):
                p.copy_(v)
        if not optimizer_state:
            return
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
                if self._valid(after):
                    kept = self._snapshot()
                    info["kept_steps"] += 1
                    info["kl"], info["entropy"] = after["kl"].item(), after["entropy"].item()
                    current = after
                    continue
                del after
                if self.semantics == "mepol":
                    self._mepol_backtrack(tensordict, kept, base_lrs, info)
                    break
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

    def _valid(self, out: TensorDictBase) -> bool:
        kl = out["kl"].item()
        return math.isfinite(kl) and kl <= self.kl_threshold and math.isfinite(out["entropy"].item())

    def _mepol_backtrack(self, tensordict, kept, base_lrs, info):
        """MEPOL's recovery: parameters back to ``kept``; retry at lr / 2, / 4, ... until one step is valid."""
        self._restore(kept, optimizer_state=False)
        for b in range(1, self.max_backtracks + 1):
            info["backtracks"] += 1
            for g, lr in zip(self.optimizer.param_groups, base_lrs):
                g["lr"] = lr * 0.5**b
            current = self.loss_module(tensordict)
            self.optimizer.zero_grad()
            self._total(current).backward()
            self.optimizer.step()
            after = self.loss_module(tensordict)
            if self._valid(after):
                info["kept_steps"] += 1
                info["kl"], info["entropy"] = after["kl"].item(), after["entropy"].item()
                return
            self._restore(kept, optimizer_state=False)
