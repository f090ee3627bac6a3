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
  :math:`\Gamma = Q^c`), on buffer actions: :math:`J_s = \mathbb{E}_{\mathcal D}[\omega(\bar d - \Gamma(s, a, \alpha))]`.

Each loss reaches only its own parameters: the actor loss sees detached critic parameters
and weights, the weight losses see detached critic outputs. Summing the outputs and
calling ``backward`` once therefore gives every group its own gradient.

:math:`\bar d` is the per-step discounted limit (section 2.2), see
:func:`torchrl_safe.conventions.discounted_cost_limit`. With ``M`` constraints the cost
critic returns ``[*B, M]``, ``cost_limit`` and :math:`\omega` have ``M`` entries and the
penalty is summed over constraints.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import LossModule
from torchrl.objectives.utils import _vmap_func

from torchrl_safe.modules.functional import functional_network, functional_tanh_normal_actor
from torchrl_safe.objectives.cost_critic import CostCriticLoss, ExpectedCostLoss, weighted_mean


def _inverse_softplus(x: float) -> float:
    if x <= 0:
        raise ValueError(f"A softplus weight must start positive, got {x}.")
    return x + math.log(-math.expm1(-x))


class WCSACLoss(LossModule):
    r"""Worst-Case SAC: SAC with a Lagrangian constraint on :math:`\Gamma(s, a, \alpha)` (Algorithm 1-2).

    Args:
        actor_network: a probabilistic actor (e.g.
            :func:`~torchrl_safe.modules.build_tanh_normal_actor`) whose ``get_dist``
            supports ``rsample`` and ``log_prob``.
        qvalue_network: a reward critic writing ``"state_action_value"``; it is copied
            ``num_qvalue_nets`` times with independent parameters.
        cost_critic: the safety critic (:class:`ExpectedCostLoss` gives SAC-Lag).
        cost_limit: the per-step discounted limit :math:`\bar d` (float or ``[M]`` tensor).
        alpha: the risk level in (0, 1]; 1 is risk-neutral.
        gamma: discount factor of the reward critics.
        num_qvalue_nets: number of reward critics (2).
        init_entropy_weight: starting :math:`\beta` (softplus(0) = 0.693 as published).
        fixed_entropy_weight: keep :math:`\beta` constant (SaGui's guide uses 1.0).
        target_entropy: :math:`h`; ``"auto"`` is :math:`-|\mathcal A|`.
        init_safety_weight: starting :math:`\omega` (0.693).
        fixed_safety_weight: keep :math:`\omega` constant.
        damping_scale: :math:`k_\delta` of the damping term; 0 disables it.
        safety_lr_multiplier: how much larger the safety weight's learning rate is
            (read by :meth:`param_groups`).
        action_dim: size of the action, for the automatic target entropy; inferred from
            the actor's spec when possible.

    Speed: when the actor is a tanh-Gaussian ``ProbabilisticActor`` over an MLP and the reward
    critic an MLP ``ValueOperator`` (the :mod:`torchrl_safe.modules.networks` builders), the
    loss runs them as plain tensor functions over its parameter TensorDicts (the twin critics
    in one batched product, see :mod:`torchrl_safe.modules.functional`); other modules take the
    generic TensorDict path. Both compute the same quantities.
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys the loss reads.

        Attributes:
            action: the action taken (``"action"``).
            reward: the reward, read at ``("next", reward)``.
            terminated: termination flag, read at ``("next", terminated)``.
            state_action_value: what the reward critic writes.
            sample_weight: optional per-sample weight ``[*B, 1]`` (importance ratios).
            log_prob: where the actor's log-prob is written for logging.
        """

        action: str = "action"
        reward: str = "reward"
        terminated: str = "terminated"
        state_action_value: str = "state_action_value"
        sample_weight: str = "sample_weight"
        log_prob: str = "action_log_prob"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys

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
        action_dim: int | None = None,
    ):
        super().__init__()
        if not 0.0 < alpha <= 1.0:
            raise ValueError(f"alpha={alpha} is not allowed: the risk level must lie in (0, 1].")
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
        if damping_scale < 0:
            raise ValueError(f"damping_scale={damping_scale} is not allowed: it must be >= 0.")
        self.alpha = float(alpha)
        self.gamma = float(gamma)
        self.num_qvalue_nets = int(num_qvalue_nets)
        self.damping_scale = float(damping_scale)
        self.safety_lr_multiplier = float(safety_lr_multiplier)

        self.convert_to_functional(actor_network, "actor_network")
        self.convert_to_functional(
            qvalue_network, "qvalue_network", expand_dim=self.num_qvalue_nets, create_target_params=True,
            compare_against=list(actor_network.parameters()),
        )
        self.cost_critic = cost_critic
        # Mirror every ``X_params`` / ``target_X_params`` pair of the critic so that
        # ``SoftUpdate(loss)`` finds its targets (``cost_network`` keeps its name, other
        # names get a ``cost_`` prefix).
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
            self._has_update_associated[mirror] = False
            cost_critic._has_update_associated[base] = True  # updated through this loss

        cost_limit = torch.as_tensor(cost_limit, dtype=torch.float32).reshape(-1)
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

        if target_entropy == "auto":
            if action_dim is None:
                spec = getattr(actor_network, "spec", None)
                action_spec = spec.get(self.tensor_keys.action, None) if spec is not None else None
                if action_spec is None:
                    raise ValueError("target_entropy='auto' needs action_dim= or an actor with an action spec.")
                action_dim = action_spec.shape[-1]
            target_entropy = -float(action_dim)
        self.register_buffer("target_entropy", torch.tensor(float(target_entropy)))
        self._vmap_q = _vmap_func(self.qvalue_network, (None, 0), randomness="different")
        self._fast_actor = functional_tanh_normal_actor(actor_network)
        self._fast_q = functional_network(qvalue_network)
        if self._fast_q is not None and list(self._fast_q.out_keys) != [self.tensor_keys.state_action_value]:
            self._fast_q = None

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

    # -- pieces ------------------------------------------------------------------------
    def _q_values(self, tensordict: TensorDictBase, params, action=None, detach: bool = False) -> torch.Tensor:
        """``[num_qvalue_nets, *B, 1]`` reward-critic values at the batch's ``s`` and ``action`` (default: its own)."""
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
        """Reparameterised action and log-prob ``[*B, 1]`` of the current actor at the batch's states."""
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
        """The reward in the critic target (a hook: SaGui adds the KL-to-guide term here)."""
        return tensordict.get(("next", self.tensor_keys.reward))

    def _target_entropy_weight(self) -> torch.Tensor:
        """The entropy weight in the critic target and actor loss (a hook for SaGui)."""
        return self.entropy_weight.detach()

    def _critic_weight(self, weight: torch.Tensor | None) -> torch.Tensor | None:
        """The per-sample weight of the critic losses (a hook: SaGui can square the ratios)."""
        return weight

    def _actor_extra(self, tensordict: TensorDictBase, action: torch.Tensor) -> torch.Tensor | None:
        """A per-sample term added to the actor loss (a hook for SaGui)."""
        return None

    # -- forward -----------------------------------------------------------------------
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        keys = self.tensor_keys
        weight = tensordict.get(keys.sample_weight, None)
        beta = self._target_entropy_weight()
        omega = self.safety_weight.detach()
        next_td = tensordict.get("next").copy()

        # Next actions a' ~ pi(.|s') and the reward-critic target (eq 2.8).
        with torch.no_grad():
            next_action, next_log_prob = self._policy_sample(next_td, self.actor_network_params)
            next_td.set(keys.action, next_action)
            next_q = self._q_values(next_td, self.target_qvalue_network_params).min(0).values
            not_done = (~next_td.get(keys.terminated)).to(next_q.dtype)
            target = self._reward(tensordict) + self.gamma * not_done * (next_q - beta * next_log_prob)
        q = self._q_values(tensordict, self.qvalue_network_params)
        critic_weight = self._critic_weight(weight)
        q_weight = None if critic_weight is None else critic_weight.unsqueeze(0)  # q has a leading critic dimension
        loss_qvalue = weighted_mean(0.5 * (q - target.unsqueeze(0)).pow(2), q_weight) * self.num_qvalue_nets

        # Actor sample (eq 3.13) and the cost critic: its own loss given the same next
        # actions, Gamma at the buffer actions and Gamma at the policy actions (detached critic).
        action, log_prob = self._policy_sample(tensordict, self.actor_network_params)
        critic_td = tensordict.copy()
        critic_td.set("next", next_td)
        if critic_weight is not weight:
            critic_td.set(keys.sample_weight, critic_weight)
        cost_out, risk_buffer, risk_pi = self.cost_critic.loss_and_risks(critic_td, action, self.alpha)
        q_pi = self._q_values(tensordict, self.qvalue_network_params, action=action, detach=True).min(0).values
        with torch.no_grad():
            slack = self.cost_limit - risk_buffer.mean(0)
            damping = self.damping_scale * slack if self.damping_scale else torch.zeros_like(slack)
        penalty = ((omega - damping) * risk_pi).sum(-1, keepdim=True)
        actor_per_sample = beta * log_prob - q_pi + penalty
        extra = self._actor_extra(tensordict, action)
        if extra is not None:
            actor_per_sample = actor_per_sample + extra
        loss_actor = weighted_mean(actor_per_sample, weight)

        # Entropy weight and safety weight (eq 2.9, 3.14).
        loss_entropy = -(self.entropy_weight * (log_prob.detach() + self.target_entropy)).mean()
        loss_safety = (self.safety_weight * slack).sum()

        out = TensorDict(
            {
                "loss_actor": loss_actor,
                "loss_qvalue": loss_qvalue,
                "loss_cost": cost_out.get("loss_cost"),
                "loss_entropy": loss_entropy,
                "loss_safety": loss_safety,
                "entropy_weight": self.entropy_weight.detach(),
                "safety_weight": omega.mean(),
                "risk": risk_buffer.mean().detach(),
                "cost_limit": self.cost_limit.mean(),
                "entropy": -log_prob.detach().mean(),
                "reward_value": q.detach().mean(),
            },
            [],
        )
        for key, value in cost_out.items():
            if not key.startswith("loss"):
                out.set(key, value)
        return out

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass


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
