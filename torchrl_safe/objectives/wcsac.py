r"""WCSAC and SAC-Lag: soft actor-critic under a Lagrangian constraint on a cost risk measure.

Chapter 3-4 of the dissertation. With a risk measure :math:`\Gamma_\pi(s, a, \alpha)` from any
:class:`~torchrl_safe.objectives.CostCriticLoss` (the CVaR of the cost-return at risk level
:math:`\alpha`), the losses are

* actor (eq 3.13; eq 2.6 when :math:`\Gamma = Q^c`), :math:`\tilde a \sim \pi(\cdot|s)` reparameterised:

  .. math:: J_\pi = \mathbb{E}\big[\beta \log\pi(\tilde a|s) - \min_i Q^r_i(s, \tilde a)
            + (\omega - \delta)\,\Gamma(s, \tilde a, \alpha)\big]

  where :math:`\delta = k_\delta\,\mathbb{E}_{\mathcal D}[\bar d - \Gamma(s, a, \alpha)]` is the
  optional published damping term (a proportional term added to the multiplier, ``k_δ = 10``);
* twin reward critics (eq 2.8), :math:`a' \sim \pi(\cdot|s')`, target networks :math:`\bar Q`:

  .. math:: J_R = \mathbb{E}\big[\tfrac12 (Q^r_i(s, a) - (r + \gamma (1 - \text{term})
            (\min_j \bar Q^r_j(s', a') - \beta \log\pi(a'|s'))))^2\big]

* the cost critic's own loss (eq 2.7, 3.8-3.10 or 4.3);
* entropy weight :math:`\beta = \mathrm{softplus}(\theta_\beta)` (eq 2.9):
  :math:`J_e = \mathbb{E}[-\beta(\log\pi(\tilde a|s) + h)]`, target entropy :math:`h = -|\mathcal A|`;
* safety weight :math:`\omega = \mathrm{softplus}(\theta_\omega)` (eq 3.14; eq 2.9 when
  :math:`\Gamma = Q^c`): :math:`J_s = \mathbb{E}[\omega(\bar d - \Gamma(s, a, \alpha))]` over buffer states. Eq 3.14
  draws :math:`a \sim \pi(\cdot|s)`; the published code (and the default here, ``safety_actions="buffer"``) uses the
  buffer's actions, which is the same in expectation once the buffer is on-policy. ``safety_actions="policy"`` is
  the text's form: with a behaviour policy other than :math:`\pi` (SaGui's guide/student switch) only it measures
  the policy's own risk (the published damping term follows the same setting).

Each loss reaches only its own parameters: the actor loss sees detached critic parameters
and weights, the weight losses see detached critic outputs. Summing the outputs and
calling ``backward`` once therefore gives every group its own gradient.

:math:`\bar d` is the per-step discounted limit (section 2.2), see
:func:`torchrl_safe.conventions.discounted_cost_limit`. With ``M`` constraints the cost
critic returns ``[*B, M]``, ``cost_limit`` and :math:`\omega` have ``M`` entries and the
penalty is summed over constraints.

Where these losses deliberately differ from torchrl's ``SACLoss`` (the contract they otherwise
follow: ``set_keys``, batch shapes, masks, ``priority_weight``/``td_error``, ``reduction``,
``in_keys``/``out_keys``, the keyword call, ``deactivate_vmap``, ``get_stateful_net``):

* the entropy weight's loss is ``loss_entropy`` (``SACLoss``: ``loss_alpha``) and the weight is
  :math:`\beta = \mathrm{softplus}(\theta)` (``SACLoss``: :math:`\alpha = e^{\theta}`), as published;
  ``alpha`` here is the *risk level*;
* the TD target is the one-step target of eq 2.8 / 4.1: ``make_value_estimator`` accepts only
  ``ValueEstimators.TD0`` (its ``gamma`` sets the reward critic's discount);
* ``td_error`` is the reward critics' :math:`\max_i |Q_i - y|`, as ``SACLoss`` writes it (the cost
  critic's error is not included);
* ``sample_weight`` (importance ratios, eq 5.8) scales the critic and actor rows with a plain
  mean, ``priority_weight`` every loss's rows with ``SACLoss``'s ``sum(w l) / sum(w)``;
* ``loss_function="l2"`` is :math:`\tfrac12 (Q - y)^2` (eq 2.8 as published; ``SACLoss``'s has no ½).

Not supported (and why): TD(1)/TD(:math:`\lambda`) targets (the Gaussian and quantile critics'
targets are one-step distributional backups, eq 3.5-3.6 and 4.1); ``skip_done_states`` (truncated
rows still bootstrap, and the cost critic needs :math:`a'` on every row); SAC v1's value network;
several action keys; entropy-weight clamps. The keyword call reads ``in_keys`` only (no weights).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule
from torchrl.objectives.utils import ValueEstimators, _vmap_func

from torchrl_safe.conventions import COST_KEY
from torchrl_safe.modules.functional import functional_network, functional_tanh_normal_actor
from torchrl_safe.objectives.lazy_keys import LazyInKeys
from torchrl_safe.objectives.cost_critic import (
    CostCriticLoss,
    ExpectedCostLoss,
    RowBatch,
    check_reduction,
    flatten_rows,
    per_row,
    require,
)

LOSS_KEYS = ("loss_actor", "loss_qvalue", "loss_cost", "loss_entropy", "loss_safety")
SAFETY_ACTIONS = ("buffer", "policy")
"""Where the safety weight's loss (eq 3.14) reads the risk: the buffer's actions (published) or a ~ pi (the text)."""
STAT_KEYS = ("entropy_weight", "safety_weight", "risk", "cost_limit", "entropy", "reward_value")
_DISTANCES = {
    "l2": lambda e: 0.5 * e.pow(2),
    "smooth_l1": lambda e: nn.functional.smooth_l1_loss(e, torch.zeros_like(e), reduction="none"),
    "l1": lambda e: e.abs(),
}
# keys a cost critic shares with the actor loss (the actor loss's names win, see set_keys)
_SHARED_KEYS = ("action", "cost", "terminated", "done", "sample_weight", "priority_weight")


def _inverse_softplus(x: float) -> float:
    if x <= 0:
        raise ValueError(f"A softplus weight must start positive, got {x}.")
    return x + math.log(-math.expm1(-x))


class WCSACLoss(LazyInKeys, LossModule):
    r"""Worst-Case SAC: SAC with a Lagrangian constraint on :math:`\Gamma(s, a, \alpha)` (Algorithm 1-2).

    Losses: actor eq 3.13, reward critics eq 2.8, the cost critic's own (eq 2.7, 3.7-3.10 or 4.3),
    entropy weight eq 2.9, safety weight eq 3.14; see the module docstring, also for where this
    loss differs from torchrl's ``SACLoss`` on purpose (``loss_entropy``, softplus weights, TD(0)).

    Args:
        actor_network: a probabilistic actor whose ``get_dist`` supports ``rsample`` and
            ``log_prob`` (any torchrl ``ProbabilisticActor``; e.g.
            :func:`~torchrl_safe.modules.build_tanh_normal_actor`). As in ``SACLoss``, its sample
            key becomes the loss's ``action`` key.
        qvalue_network: a reward critic reading the observation and action entries and writing
            ``"state_action_value"``; it is copied ``num_qvalue_nets`` times with independent parameters.
        cost_critic: the safety critic (:class:`ExpectedCostLoss` gives SAC-Lag). Its shared keys
            (action, cost, terminated, done, sample_weight, priority_weight) follow this loss's
            ``set_keys``.
        cost_limit: the per-step discounted limit :math:`\bar d`: a float (the same limit for each of
            the critic's ``M`` constraints, one :math:`\omega` each, where ``M`` is read from a
            library-structured network; with another network a float is one constraint) or ``M`` entries.
        alpha: the risk level in (0, 1]; 1 is risk-neutral.
        gamma: discount factor of the reward critics.
        num_qvalue_nets: number of reward critics (2).
        init_entropy_weight: starting :math:`\beta` (softplus(0) = 0.693 as published).
        fixed_entropy_weight: keep :math:`\beta` constant (SaGui's guide uses 1.0).
        target_entropy: :math:`h`; ``"auto"`` is :math:`-|\mathcal A|` (from ``action_dim``, else the
            actor's spec, else the first sampled action).
        init_safety_weight: starting :math:`\omega` (0.693).
        fixed_safety_weight: keep :math:`\omega` constant.
        damping_scale: :math:`k_\delta` of the damping term; 0 disables it.
        safety_lr_multiplier: how much larger the safety weight's learning rate is
            (read by :meth:`param_groups`).
        safety_actions: where eq 3.14's slack :math:`\bar d - \Gamma` (and the damping) reads the risk:
            ``"buffer"`` (the stored actions, as published) or ``"policy"`` (:math:`a \sim \pi`, the text).
        action_dim: size of the action, for the automatic target entropy.
        reduction: ``"mean"`` (default), ``"sum"`` or ``"none"`` (per-row losses in the input's
            batch shape; masked rows 0; the scalar statistics are left out, as ``SACLoss`` does).
        deactivate_vmap: run the generic path's reward-critic ensemble with a loop instead of ``vmap``.
        action_spec: the action spec, for ``target_entropy="auto"`` (as ``SACLoss``'s ``action_spec``).
        loss_function: the reward critics' distance: ``"l2"`` (default, :math:`\tfrac12(Q - y)^2` of
            eq 2.8 as published; ``SACLoss``'s ``"l2"`` has no ½), ``"smooth_l1"`` or ``"l1"``.
        scalar_output_mode: with ``reduction="none"``, ``"exclude"`` (default) leaves the scalar
            statistics out, ``"non_tensor"`` adds them as non-tensor entries (as ``SACLoss``).

    Speed: when the actor is a tanh-Gaussian ``ProbabilisticActor`` over an MLP and the reward
    critic an MLP ``ValueOperator`` (recognised by exact class, see
    :mod:`torchrl_safe.modules.functional`), the loss runs them as plain tensor functions over its
    parameter TensorDicts (the twin critics in one batched product); other modules take the
    generic TensorDict path. Both compute the same quantities (tested).
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads and writes.

        Attributes:
            action: the action taken (``"action"``; set from the actor's sample key).
            reward: the reward, read at ``("next", reward)``, ``[*B, 1]``.
            terminated: termination flag, read at ``("next", terminated)``.
            done: listed in ``in_keys`` as in ``SACLoss``; not read (``terminated`` bootstraps).
            cost: the per-step cost, read at ``("next", cost)`` by the cost critic, ``[*B, M]``.
            state_action_value: what the reward critic writes.
            sample_weight: optional per-sample weight ``[*B, 1]`` (importance ratios).
            priority_weight: torchrl's prioritized-replay weight (read when ``use_prioritized_weights``).
            priority: where the per-sample TD error is written (``"td_error"``).
            log_prob: where the actor's log-prob is written for logging.
        """

        action: str = "action"
        reward: str = "reward"
        terminated: str = "terminated"
        done: str = "done"
        cost: str = COST_KEY
        state_action_value: str = "state_action_value"
        sample_weight: str = "sample_weight"
        priority_weight: str = "priority_weight"
        priority: str = "td_error"
        log_prob: str = "action_log_prob"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0
    SUPPORTED_VALUE_ESTIMATORS = (ValueEstimators.TD0,)

    actor_network: TensorDictModule
    actor_network_params: TensorDict
    target_actor_network_params: TensorDict
    qvalue_network: TensorDictModule
    qvalue_network_params: TensorDict
    target_qvalue_network_params: TensorDict
    cost_network_params: TensorDict
    target_cost_network_params: TensorDict

    def __init__(
        self,
        actor_network: TensorDictModule,
        qvalue_network: TensorDictModule,
        cost_critic: CostCriticLoss,
        cost_limit: float | torch.Tensor,
        alpha: float = 1.0,
        gamma: float = 0.99,
        num_qvalue_nets: int = 2,
        init_entropy_weight: float = math.log(2.0),
        fixed_entropy_weight: bool = False,
        target_entropy: float | str = "auto",
        init_safety_weight: float = math.log(2.0),
        fixed_safety_weight: bool = False,
        damping_scale: float = 0.0,
        safety_lr_multiplier: float = 1.0,
        safety_actions: str = "buffer",
        action_dim: int | None = None,
        reduction: str | None = None,
        deactivate_vmap: bool = False,
        action_spec=None,
        loss_function: str = "l2",
        scalar_output_mode: str | None = None,
    ):
        super().__init__()
        if loss_function not in _DISTANCES:
            raise ValueError(f"loss_function={loss_function!r} is not allowed; allowed: {', '.join(_DISTANCES)}.")
        if scalar_output_mode not in (None, "exclude", "non_tensor"):
            raise ValueError(f"scalar_output_mode={scalar_output_mode!r} is not allowed; allowed: exclude, non_tensor.")
        self.loss_function = loss_function
        self.scalar_output_mode = scalar_output_mode or "exclude"
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha={alpha} is not allowed: the risk level must lie in (0, 1].")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
        if damping_scale < 0:
            raise ValueError(f"damping_scale={damping_scale} is not allowed: it must be >= 0.")
        if safety_actions not in SAFETY_ACTIONS:
            raise ValueError(f"safety_actions={safety_actions!r} is not allowed; allowed: {', '.join(SAFETY_ACTIONS)} "
                             "(the actions the safety weight's loss evaluates the risk at).")
        self.safety_actions = safety_actions
        if not isinstance(cost_critic, CostCriticLoss):
            raise TypeError(f"cost_critic must be a CostCriticLoss, got {type(cost_critic).__name__}.")
        self.alpha = float(alpha)
        self.gamma = float(gamma)
        self.num_qvalue_nets = int(num_qvalue_nets)
        self.damping_scale = float(damping_scale)
        self.safety_lr_multiplier = float(safety_lr_multiplier)
        self.reduction = check_reduction(reduction)
        self.deactivate_vmap = bool(deactivate_vmap)
        self._in_keys = None
        self._required_keys = None

        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(
            qvalue_network, "qvalue_network", expand_dim=self.num_qvalue_nets, create_target_params=True,
            compare_against=list(actor_network.parameters()),
        )
        self.cost_critic = cost_critic
        self._mirror_cost_critic_targets(cost_critic)

        cost_limit = self._cost_limit_entries(cost_limit, cost_critic.num_constraints)
        self.register_buffer("cost_limit", cost_limit)

        raw_beta = torch.tensor(_inverse_softplus(init_entropy_weight))
        raw_omega = torch.full_like(cost_limit, _inverse_softplus(init_safety_weight))
        if fixed_entropy_weight:
            self.register_buffer("raw_entropy_weight", raw_beta)
        else:
            self.raw_entropy_weight = nn.Parameter(raw_beta)
        if fixed_safety_weight:
            self.register_buffer("raw_safety_weight", raw_omega)
        else:
            self.raw_safety_weight = nn.Parameter(raw_omega)

        # The action key: the actor's sample key (as SACLoss), unless the critic was given another one.
        sample_keys = list(getattr(actor_network, "dist_sample_keys", None) or [])
        if len(sample_keys) == 1:
            self.tensor_keys.action = sample_keys[0]
        defaults = cost_critic.default_keys()
        for name in _SHARED_KEYS:
            if hasattr(defaults, name) and getattr(self.tensor_keys, name) == getattr(self.default_keys(), name):
                value = getattr(cost_critic.tensor_keys, name)
                if value != getattr(defaults, name):
                    setattr(self.tensor_keys, name, value)

        self._auto_target_entropy = False
        if target_entropy == "auto":
            if action_dim is None and action_spec is not None:
                action_dim = self._action_dim_from_spec(action_spec)
            if action_dim is None:
                action_dim = self._action_dim_from_spec(getattr(actor_network, "spec", None))
            if action_dim is None:  # resolved from the first sampled action
                self._auto_target_entropy = True
                target_entropy = float("nan")
            else:
                target_entropy = -float(action_dim)
        self.register_buffer("target_entropy", torch.tensor(float(target_entropy)))
        self._make_vmap()
        self._fast_actor = functional_tanh_normal_actor(actor_network)
        self._fast_q_candidate = functional_network(qvalue_network)
        self._forward_value_estimator_keys()

    # -- construction helpers ----------------------------------------------------------
    @staticmethod
    def _cost_limit_entries(cost_limit, num_constraints) -> torch.Tensor:
        limit = torch.as_tensor(cost_limit, dtype=torch.float32)
        if limit.ndim == 0:
            return limit.expand(num_constraints or 1).clone()
        limit = limit.reshape(-1)
        if num_constraints is not None and limit.numel() != num_constraints:
            raise ValueError(
                f"cost_limit has {limit.numel()} entries {limit.tolist()}, but the cost critic predicts "
                f"{num_constraints} constraint(s): give a float (the same limit for each) or {num_constraints} entries."
            )
        return limit

    def _action_dim_from_spec(self, spec) -> int | None:
        if spec is None:
            return None
        from torchrl.data import Composite

        if not isinstance(spec, Composite):
            action_spec = spec
        else:
            try:
                action_spec = spec.get(self.tensor_keys.action, None)
            except (KeyError, AttributeError):
                action_spec = None
        if action_spec is None or not action_spec.shape:
            return None
        return int(action_spec.shape[-1])

    def _mirror_cost_critic_targets(self, cost_critic: CostCriticLoss) -> None:
        """Expose every ``X_params`` / ``target_X_params`` of the critic on this loss.

        ``SoftUpdate(loss)`` finds targets among the loss's children, so the critic's pairs are
        registered here too (``cost_network`` keeps its name, other names get a ``cost_`` prefix).
        They are the critic's own modules: the state dict stores them once, under ``cost_critic.``
        (a hook drops the mirrored names, a load hook accepts state dicts with or without them).
        """
        self._mirrors = {}
        for name, child in list(cost_critic.named_children()):
            if not (name.startswith("target_") and name.endswith("_params")):
                continue
            base = name[len("target_") : -len("_params")]
            source = getattr(cost_critic, f"{base}_params", None)
            if source is None:
                continue
            mirror = base if base.startswith("cost") else f"cost_{base}"
            setattr(self, f"{mirror}_params", source)
            setattr(self, f"target_{mirror}_params", child)
            self._mirrors[f"{mirror}_params."] = f"cost_critic.{base}_params."
            self._mirrors[f"target_{mirror}_params."] = f"cost_critic.target_{base}_params."
            self._has_update_associated[mirror] = False
            cost_critic._has_update_associated[base] = True  # updated through this loss
        self.register_state_dict_post_hook(_drop_mirrored_state)
        self.register_load_state_dict_pre_hook(_fill_mirrored_state)

    # -- torchrl LossModule API --------------------------------------------------------
    def _make_vmap(self):
        self._vmap_q = _vmap_func(
            self.qvalue_network, (None, 0), randomness=self._vmap_randomness or "different",
            pseudo_vmap=self.deactivate_vmap,
        )

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None
        self._required_keys = None
        critic = self._modules.get("cost_critic")
        if critic is not None:
            names = {f.name for f in fields(critic.tensor_keys)}
            critic.set_keys(**{n: getattr(self.tensor_keys, n) for n in _SHARED_KEYS if n in names})
        fast = getattr(self, "_fast_q_candidate", None)
        ok = fast is not None and list(fast.out_keys) == [self.tensor_keys.state_action_value]
        self._fast_q = fast if ok else None

    def make_value_estimator(self, value_type: ValueEstimators | None = None, **hyperparams):
        """Only ``ValueEstimators.TD0`` (the one-step targets of eq 2.8 / 4.1); ``gamma=`` sets the reward discount.

        The cost critic keeps its own discount (its ``gamma``).
        """
        if value_type not in (None, ValueEstimators.TD0):
            raise NotImplementedError(
                f"{type(self).__name__} computes the one-step TD(0) targets of eq 2.8 (reward critics) and its cost "
                f"critic's own one-step targets; value_type={value_type} is not supported (only ValueEstimators.TD0)."
            )
        if "gamma" in hyperparams:
            gamma = float(hyperparams.pop("gamma"))
            if not 0.0 < gamma <= 1.0:
                raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
            self.gamma = gamma
        if hyperparams:
            raise TypeError(f"make_value_estimator got unsupported settings {sorted(hyperparams)}; only gamma.")
        return self

    def _set_in_keys(self):
        keys = self.tensor_keys
        obs = [k for k in [*self.actor_network.in_keys, *self.qvalue_network.in_keys,
                           *self.cost_critic.network_in_keys]
               if k != keys.action and k not in self.cost_critic._generated_keys()]
        obs = list(dict.fromkeys(obs))
        self._in_keys = list(
            dict.fromkeys(
                [keys.action, *obs, *[("next", k) for k in obs], ("next", keys.reward), ("next", keys.done),
                 ("next", keys.terminated), ("next", keys.cost), *self._extra_in_keys()]
            )
        )

    def _extra_in_keys(self) -> list:
        return []

    def _extra_out_keys(self) -> list:
        return []

    def _extra_loss_keys(self) -> list:
        """The names :meth:`_extra_losses` returns."""
        return []

    @property
    def out_keys(self):
        if getattr(self, "_out_keys", None) is None:
            losses = [*LOSS_KEYS, *self._extra_loss_keys()]
            if self.reduction == "none":
                return losses
            return [*losses, *STAT_KEYS, *self.cost_critic.stat_keys, *self._extra_out_keys()]
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values):
        self._out_keys = values

    def _owner_of(self, network_name: str):
        try:
            getattr(self, network_name)
            return self
        except AttributeError:
            return self.cost_critic

    def get_stateful_net(self, network_name: str, copy: bool | None = None):
        """As ``LossModule.get_stateful_net``; ``"cost_network"`` (and other critic networks) come from the critic."""
        owner = self._owner_of(network_name)
        if owner is self:
            return super().get_stateful_net(network_name, copy)
        return owner.get_stateful_net(network_name, copy)

    def from_stateful_net(self, network_name: str, stateful_net: nn.Module):
        owner = self._owner_of(network_name)
        if owner is self:
            return super().from_stateful_net(network_name, stateful_net)
        return owner.from_stateful_net(network_name, stateful_net)

    # -- weights ---------------------------------------------------------------------
    @property
    def entropy_weight(self) -> torch.Tensor:
        r""":math:`\beta = \mathrm{softplus}(\theta_\beta)`."""
        return nn.functional.softplus(self.raw_entropy_weight)

    @property
    def safety_weight(self) -> torch.Tensor:
        r""":math:`\omega = \mathrm{softplus}(\theta_\omega)`, one entry per constraint."""
        return nn.functional.softplus(self.raw_safety_weight)

    def param_groups(self, lr: float) -> list[dict]:
        """Optimizer parameter groups: everything at ``lr``, the safety weight at ``lr * multiplier``."""
        safety = [self.raw_safety_weight] if isinstance(self.raw_safety_weight, nn.Parameter) else []
        safety_ids = {id(p) for p in safety}
        rest = [p for p in self.parameters() if id(p) not in safety_ids]
        groups = [{"params": rest, "lr": lr}]
        if safety:
            groups.append({"params": safety, "lr": lr * self.safety_lr_multiplier})
        return groups

    # -- input checks ----------------------------------------------------------------
    def _check_action_key(self) -> None:
        """The reward critic and the cost critic must read the action key (checked once per key setting)."""
        keys = self.tensor_keys
        if self._required_keys is not None:
            return
        if keys.action not in self.qvalue_network.in_keys:
            raise ValueError(
                f"{type(self).__name__}: the loss's action key {keys.action!r} is not read by the reward critic "
                f"(in_keys {list(self.qvalue_network.in_keys)}); build it with that key or call set_keys(action=...)."
            )
        self.cost_critic._check_action_key()
        skip = {("next", keys.done), ("next", keys.action)}
        self._required_keys = [k for k in self.in_keys if k not in skip]

    def _check_inputs(self, tensordict: TensorDictBase) -> None:
        """Every entry the loss and its networks read is there (a KeyError names the missing one).

        Run when a forward fails, so that the happy path pays nothing for it.
        """
        self._check_action_key()
        owner = type(self).__name__
        for key in self._required_keys:
            if tensordict.get(key, None) is None:
                require(tensordict, key, owner)

    # -- pieces ------------------------------------------------------------------------
    def _q_values(self, tensordict: TensorDictBase, params, action=None, detach: bool = False) -> torch.Tensor:
        """``[num_qvalue_nets, n, 1]`` reward-critic values at the rows' ``s`` and ``action`` (default: their own)."""
        fast = self._fast_q
        if fast is not None:
            key = self.tensor_keys.action
            inputs = [action if (k == key and action is not None) else tensordict.get(k) for k in fast.in_keys]
            return fast(fast.params(params, detach), *inputs)
        td = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        if action is not None:
            td.set(self.tensor_keys.action, action)
        return self._vmap_q(td, params.detach() if detach else params).get(self.tensor_keys.state_action_value)

    def _policy_sample(self, tensordict: TensorDictBase, params):
        """Reparameterised action and log-prob ``[n, 1]`` of the current actor at the rows' states."""
        fast = self._fast_actor
        if fast is not None:
            return fast(fast.params(params), tensordict.get(fast.in_key))
        with set_exploration_type(ExplorationType.RANDOM), params.to_module(self.actor_network):
            dist = self.actor_network.get_dist(tensordict)
            action = dist.rsample()
            log_prob = dist.log_prob(action)
        if log_prob.ndim < action.ndim:
            log_prob = log_prob.unsqueeze(-1)
        return action, log_prob

    def _reward(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The reward in the critic target, ``[n, 1]`` (a hook: SaGui adds the KL-to-guide term here)."""
        key = ("next", self.tensor_keys.reward)
        return per_row(tensordict.get(key), tensordict.batch_size[0], key, type(self).__name__)

    def _target_entropy_weight(self) -> torch.Tensor:
        """The entropy weight in the critic target and actor loss (a hook for SaGui)."""
        return self.entropy_weight.detach()

    def _critic_weight(self, weight: torch.Tensor | None) -> torch.Tensor | None:
        """The per-sample weight of the critic losses (a hook: SaGui can square the ratios)."""
        return weight

    def _actor_extra(self, tensordict: TensorDictBase, action: torch.Tensor) -> torch.Tensor | None:
        """A per-sample term ``[n, 1]`` added to the actor loss (a hook for SaGui)."""
        return None

    def _extra_losses(self, tensordict: TensorDictBase) -> dict:
        """Extra per-row loss terms ``{"loss_<name>": [n]}``, reduced like the others and not sample-weighted
        (a hook: SaGui's student adds the guide's judgement of its blocked proposals here)."""
        return {}

    def _add_stats(self, rows: RowBatch, out: dict) -> None:
        """Extra scalar statistics (a hook for subclasses)."""

    # -- forward -----------------------------------------------------------------------
    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        self._check_action_key()
        try:
            return self._forward(tensordict)
        except Exception:
            self._check_inputs(tensordict)  # a missing entry gets a KeyError naming it
            raise

    def _forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        owner = type(self).__name__
        rows = flatten_rows(self, tensordict, owner)
        td, n, reduction = rows.td, rows.rows, self.reduction
        beta = self._target_entropy_weight()
        omega = self.safety_weight.detach()
        next_td = td.get("next").copy()

        # Next actions a' ~ pi(.|s') and the reward-critic target (eq 2.8).
        with torch.no_grad():
            next_action, next_log_prob = self._policy_sample(next_td, self.actor_network_params)
            next_td.set(keys.action, next_action)
            next_q = self._q_values(next_td, self.target_qvalue_network_params).min(0).values
            term_key = ("next", keys.terminated)
            not_done = (~per_row(next_td.get(keys.terminated), n, term_key, owner).bool()).to(next_q.dtype)
            target = self._reward(td) + self.gamma * not_done * (next_q - beta * next_log_prob)
        q = self._q_values(td, self.qvalue_network_params)  # [E, n, 1]
        error = q - target.unsqueeze(0)
        qvalue_rows = _DISTANCES[self.loss_function](error).sum(0).reshape(n)
        td_error = error.detach().abs().amax(0).reshape(n)

        # Actor sample (eq 3.13) and the cost critic: its own loss given the same next
        # actions, Gamma at the buffer actions and Gamma at the policy actions (detached critic).
        action, log_prob = self._policy_sample(td, self.actor_network_params)
        if self._auto_target_entropy:
            self.target_entropy.fill_(-float(action.shape[-1]))
            self._auto_target_entropy = False
        critic = self.cost_critic
        critic_td = td.copy()
        critic_td.set("next", next_td)
        cost_losses, cost_stats, risk_buffer, risk_pi = critic.terms_and_risks(critic_td, action, self.alpha)
        if risk_buffer.shape[-1] != self.cost_limit.numel():
            m = risk_buffer.shape[-1]
            if critic.num_constraints is None and self.cost_limit.numel() == 1:
                # a float was expanded to the critic's M where its network tells M; this one does not
                d = f"{float(self.cost_limit[0]):g}"
                raise ValueError(
                    f"{owner}: the cost critic predicts {m} constraint(s), but its network's width cannot be read "
                    f"when the loss is built, so the float cost_limit gave one limit and one safety weight; give "
                    f"one per constraint, e.g. cost_limit=[{', '.join([d] * m)}]."
                )
            raise ValueError(
                f"{owner}: the cost critic predicts {m} constraint(s) but cost_limit has "
                f"{self.cost_limit.numel()} entries; give one limit per constraint."
            )
        q_pi = self._q_values(td, self.qvalue_network_params, action=action, detach=True).min(0).values
        with torch.no_grad():  # eq 3.14's slack, at the buffer's actions (published) or the policy's (the text)
            slack_rows = self.cost_limit - (risk_buffer if self.safety_actions == "buffer" else risk_pi)  # [n, M]
            slack = slack_rows.mean(0)
            damping = self.damping_scale * slack if self.damping_scale else torch.zeros_like(slack)
        penalty = ((omega - damping) * risk_pi).sum(-1, keepdim=True)
        actor_rows = beta * log_prob - q_pi + penalty
        extra = self._actor_extra(td, action)
        if extra is not None:
            actor_rows = actor_rows + extra
        # Entropy weight and safety weight (eq 2.9, 3.14), per row.
        entropy_rows = -(self.entropy_weight * (log_prob.detach() + self.target_entropy))
        safety_rows = (self.safety_weight * slack_rows).sum(-1)

        weight = rows.sample_weight
        critic_weight = self._critic_weight(weight)
        out = {
            "loss_actor": rows.reduce(actor_rows.reshape(n), reduction, weight),
            "loss_qvalue": rows.reduce(qvalue_rows, reduction, critic_weight),
            "loss_cost": rows.reduce(cost_losses.pop("loss_cost"), reduction, critic_weight),
            "loss_entropy": rows.reduce(entropy_rows.reshape(n), reduction, None),
            "loss_safety": rows.reduce(safety_rows, reduction, None),
        }
        for key, value in self._extra_losses(td).items():
            out[key] = rows.reduce(value.reshape(n), reduction, None)
        tensordict.set(keys.priority, rows.scatter(td_error))
        if reduction == "none":
            td_out = TensorDict(out, rows.batch_size)
            if self.scalar_output_mode == "non_tensor":
                for key, value in (("entropy_weight", self.entropy_weight), ("safety_weight", omega.mean()),
                                   ("entropy", -log_prob.mean())):
                    td_out.set_non_tensor(key, value.detach())
            return td_out
        out.update(
            entropy_weight=self.entropy_weight.detach(),
            safety_weight=omega.mean(),
            risk=risk_buffer.mean().detach(),
            cost_limit=self.cost_limit.mean(),
            entropy=-log_prob.detach().mean(),
            reward_value=q.detach().mean(),
        )
        for key, value in cost_losses.items():  # the critic's diagnostics (e.g. its two Gaussian terms)
            out[key] = rows.reduce(value, "mean", critic_weight)
        out.update(cost_stats)
        self._add_stats(rows, out)
        return TensorDict(out, [])


def _drop_mirrored_state(module, state_dict, prefix, local_metadata):
    for key in [k for k in state_dict if k.startswith(prefix)]:
        rest = key[len(prefix):]
        if any(rest.startswith(m) for m in module._mirrors):
            del state_dict[key]


def _fill_mirrored_state(module, state_dict, prefix, local_metadata, strict, missing_keys, unexpected_keys,
                         error_msgs):
    for mirror, source in module._mirrors.items():
        for key in [k for k in state_dict if k.startswith(prefix + source)]:
            state_dict.setdefault(prefix + mirror + key[len(prefix + source):], state_dict[key])


class SACLagLoss(WCSACLoss):
    r"""SAC-Lag (section 2.2, eq 2.6-2.9): :class:`WCSACLoss` with the expected-cost critic at :math:`\alpha = 1`.

    Args:
        actor_network, qvalue_network: as in :class:`WCSACLoss`.
        cost_network: a module writing ``"cost_value"`` :math:`Q^c(s, a)`.
        cost_limit: the per-step discounted limit :math:`\bar d`.
        **kwargs: the other :class:`WCSACLoss` settings (``alpha`` is fixed to 1).
    """

    def __init__(self, actor_network, qvalue_network, cost_network, cost_limit, gamma: float = 0.99, **kwargs):
        if kwargs.pop("alpha", 1.0) != 1.0:
            raise ValueError("SACLagLoss is risk-neutral: use WCSACLoss for alpha < 1.")
        super().__init__(
            actor_network,
            qvalue_network,
            ExpectedCostLoss(cost_network, gamma=gamma),
            cost_limit=cost_limit,
            alpha=1.0,
            gamma=gamma,
            **kwargs,
        )
