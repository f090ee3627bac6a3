r"""PPO-Lagrangian (Ray, Achiam and Amodei, 2019) on torchrl's :class:`~torchrl.objectives.ClipPPOLoss`.

A reward critic :math:`V^r` and a cost critic :math:`V^c` (``M`` outputs, one per constraint),
each with its own GAE (torchrl's :class:`~torchrl.objectives.value.GAE`), and one Lagrange
multiplier :math:`\nu_m \ge 0` per constraint. The policy objective is the *objective-penalised*
form of safety-starter-agents' ``ppo_lagrangian`` (``safe_rl/pg/algos.py``,
``objective_penalized=True``; ``safe_rl/pg/run_agent.py``):

.. math::
    L^\pi = -\frac{\mathrm{E}[\min(\rho A^r, \mathrm{clip}(\rho, 1 \pm \epsilon) A^r)]
                 - \sum_m \nu_m \mathrm{E}[\rho A^c_m]}{1 + \sum_m \nu_m}

(the reward surrogate clipped, the cost surrogate not), i.e. the penalised advantage
:math:`(A^r - \nu A^c) / (1 + \nu)`. ``penalty_form="advantage"`` instead puts that penalised
advantage inside PPO's clip (OmniSafe's form).

Advantages, as safety-starter-agents' ``CPOBuffer.get``: :math:`A^r` standardised over the
batch, :math:`A^c` centred but not rescaled (:func:`normalize_advantages`).

The multiplier, as safety-starter-agents (``penalty_param_loss=True``):
:math:`\nu = \mathrm{softplus}(\theta_\nu)`, :math:`\theta_\nu` initialised so that
:math:`\nu = ` ``penalty_init`` (1.0), and the loss :math:`-\theta_\nu (J_c - d)` with
:math:`J_c` the measured mean undiscounted episode cost of the epoch's finished episodes,
minimised by Adam at lr 0.05 once per epoch, before the policy update
(:meth:`PPOLagLoss.multiplier_loss`). ``multiplier="clamp"`` uses :math:`\nu = \theta_\nu`,
projected onto :math:`\nu \ge 0` after each step (:meth:`PPOLagLoss.project_multiplier`).

Defaults (safety-starter-agents, ``run_polopt_agent`` and ``PPOAgent``): clip ratio 0.2,
pi lr 3e-4, 80 policy iterations with early stop at KL > 1.2 x target_kl (0.01), vf lr 1e-3,
80 value iterations, gamma = cost_gamma = 0.99, lambda = cost_lambda = 0.97, entropy weight 0,
penalty_init 1, penalty lr 5e-2. Those that are optimiser settings live in
:class:`torchrl_safe.training.on_policy.PPOLagUpdater`.

Value targets are torchrl GAE's TD(lambda) returns (safety-starter-agents regresses on the plain
discounted reward-to-go); value losses are ``mean((target - V)^2)`` as there.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torchrl.objectives import ClipPPOLoss
from torchrl.objectives.value import GAE

from torchrl_safe.conventions import COST_KEY

EPS = 1e-8
PENALTY_FORMS = ("objective", "advantage")
MULTIPLIERS = ("softplus", "clamp")


def normalize_advantages(td: TensorDictBase, advantage_key="advantage", cost_advantage_key="cost_advantage") -> None:
    """Standardise the reward advantage and centre the cost advantage in place (safety-starter-agents)."""
    adv = td.get(advantage_key)
    td.set(advantage_key, (adv - adv.mean()) / (adv.std(unbiased=False) + EPS))
    if cost_advantage_key in td.keys(True):
        cadv = td.get(cost_advantage_key)
        flat = cadv.reshape(-1, cadv.shape[-1])
        td.set(cost_advantage_key, cadv - flat.mean(0))


def gaussian_kl(old_loc, old_scale, loc, scale) -> torch.Tensor:
    """KL(old || new) of diagonal Gaussians, summed over the action dim (also exact for tanh-squashed ones)."""
    var_ratio = (old_scale / scale) ** 2
    t = ((old_loc - loc) / scale) ** 2
    return (0.5 * (var_ratio + t - 1.0) - torch.log(old_scale / scale)).sum(-1)


def normal_params(dist) -> tuple[torch.Tensor, torch.Tensor]:
    """``(loc, scale)`` of the Gaussian under a torchrl ``IndependentNormal`` or ``TanhNormal``."""
    base = dist
    while not isinstance(base, torch.distributions.Normal):
        if not hasattr(base, "base_dist"):
            raise TypeError(f"{type(dist).__name__} is not a (squashed) diagonal Gaussian.")
        base = base.base_dist
    return base.loc, base.scale


def run_cost_gae(estimator, td: TensorDictBase, advantage_key, value_target_key) -> None:
    """Run a cost GAE on ``td``; with ``M > 1`` constraints the done flags are broadcast to ``[..., M]``."""
    m = estimator.value_network(td[..., :1].select(*estimator.value_network.in_keys).clone(False)).get(
        estimator.tensor_keys.value).shape[-1]
    if m == 1:
        estimator(td)
        return
    view = td.clone(False)
    nxt = view.get("next")
    for key in (estimator.tensor_keys.done, estimator.tensor_keys.terminated):
        flag = nxt.get(key)
        nxt.set(key, flag.expand(*flag.shape[:-1], m).clone())
    estimator(view)
    for key in (advantage_key, value_target_key, estimator.tensor_keys.value):
        td.set(key, view.get(key))


class PPOLagLoss(ClipPPOLoss):
    """PPO-Lagrangian loss (module docstring).

    Args:
        actor_network: a probabilistic actor writing ``loc``/``scale`` (e.g.
            :func:`~torchrl_safe.modules.build_gaussian_actor`).
        critic_network: the reward value network (writes ``state_value``).
        cost_critic_network: the cost value network with ``M`` outputs (writes ``cost_value``).
        cost_limit: the episode cost limit ``d``: a float or ``M`` values.
        clip_epsilon: PPO's clip ratio (0.2).
        gamma, lmbda: the reward GAE (0.99, 0.97).
        cost_gamma, cost_lmbda: the cost GAE (0.99, 0.97).
        penalty_init: the initial multiplier (1.0).
        multiplier: ``"softplus"`` (safety-starter-agents) or ``"clamp"``.
        penalty_form: ``"objective"`` (safety-starter-agents) or ``"advantage"``.
        entropy_coeff: entropy bonus weight (0: none, as safety-starter-agents' ``ent_reg``).

    ``forward`` returns ``loss_objective``, ``loss_critic`` and ``loss_cost_critic`` (and the
    entropy term if any) with diagnostics; :meth:`policy_loss` and :meth:`value_loss` give the
    two phases of an epoch's update separately. Extra keys (``set_keys``): ``cost``,
    ``cost_value``, ``cost_advantage``, ``cost_value_target``.
    """

    def __init__(
        self,
        actor_network,
        critic_network: TensorDictModule,
        cost_critic_network: TensorDictModule,
        *,
        cost_limit: float | list | torch.Tensor = 25.0,
        clip_epsilon: float = 0.2,
        gamma: float = 0.99,
        lmbda: float = 0.97,
        cost_gamma: float = 0.99,
        cost_lmbda: float = 0.97,
        penalty_init: float = 1.0,
        multiplier: str = "softplus",
        penalty_form: str = "objective",
        entropy_coeff: float = 0.0,
    ):
        if multiplier not in MULTIPLIERS:
            raise ValueError(f"multiplier={multiplier!r} is not allowed; allowed: {', '.join(MULTIPLIERS)}.")
        if penalty_form not in PENALTY_FORMS:
            raise ValueError(f"penalty_form={penalty_form!r} is not allowed; allowed: {', '.join(PENALTY_FORMS)}.")
        if penalty_init < 0:
            raise ValueError(f"penalty_init={penalty_init} is not allowed: it must be >= 0.")
        super().__init__(
            actor_network,
            critic_network,
            clip_epsilon=clip_epsilon,
            entropy_bonus=entropy_coeff > 0,
            entropy_coeff=entropy_coeff if entropy_coeff > 0 else None,
            critic_coeff=1.0,
            loss_critic_type="l2",
            normalize_advantage=False,
        )
        self.cost_critic_network = cost_critic_network
        limit = torch.as_tensor(cost_limit, dtype=torch.float32).reshape(-1)
        self.register_buffer("cost_limit", limit)
        self.multiplier = multiplier
        self.penalty_form = penalty_form
        if multiplier == "softplus":
            raw = math.log(max(math.expm1(penalty_init), 1e-8))  # softplus(raw) = penalty_init
        else:
            raw = float(penalty_init)
        self.penalty_param = torch.nn.Parameter(torch.full_like(limit, raw))
        self._cost_keys = {"cost": COST_KEY, "cost_value": "cost_value", "cost_advantage": "cost_advantage",
                           "cost_value_target": "cost_value_target"}
        self.make_value_estimator(gamma=gamma, lmbda=lmbda)
        self.cost_gamma, self.cost_lmbda = cost_gamma, cost_lmbda
        self._build_cost_estimator()

    # -- keys ------------------------------------------------------------------------------
    def set_keys(self, **kwargs):
        cost = {k: kwargs.pop(k) for k in list(kwargs) if k in self._cost_keys}
        self._cost_keys.update(cost)
        if kwargs:
            super().set_keys(**kwargs)
        if cost and hasattr(self, "cost_estimator"):
            self._build_cost_estimator()
        return self

    @property
    def cost_keys(self) -> dict:
        return dict(self._cost_keys)

    def _build_cost_estimator(self):
        k = self._cost_keys
        self.cost_critic_network.out_keys = [k["cost_value"]]
        est = GAE(gamma=self.cost_gamma, lmbda=self.cost_lmbda, value_network=self.cost_critic_network)
        est.set_keys(reward=k["cost"], value=k["cost_value"], advantage=k["cost_advantage"],
                     value_target=k["cost_value_target"], done=self.tensor_keys.done,
                     terminated=self.tensor_keys.terminated)
        self.__dict__["cost_estimator"] = est  # not a submodule: the cost critic is registered once

    # -- multiplier -------------------------------------------------------------------------
    @property
    def penalty(self) -> torch.Tensor:
        """The multipliers ν, ``[M]``."""
        if self.multiplier == "softplus":
            return torch.nn.functional.softplus(self.penalty_param)
        return self.penalty_param.clamp_min(0.0)

    def multiplier_loss(self, episode_cost) -> torch.Tensor:
        """``-θ_ν · (J_c - d)`` summed over constraints: a descent step raises ν when ``J_c > d``."""
        jc = torch.as_tensor(episode_cost, dtype=self.cost_limit.dtype).reshape(-1).expand_as(self.cost_limit)
        return -(self.penalty_param * (jc - self.cost_limit)).sum()

    @torch.no_grad()
    def project_multiplier(self) -> None:
        """Keep ν >= 0 (``multiplier="clamp"``; a no-op for softplus)."""
        if self.multiplier == "clamp":
            self.penalty_param.clamp_(min=0.0)

    # -- advantages ------------------------------------------------------------------------
    @torch.no_grad()
    def compute_advantages(self, td: TensorDictBase, normalize: bool = True) -> TensorDictBase:
        """Both GAEs on a ``[*B, T]`` rollout (in place), then :func:`normalize_advantages`."""
        self.value_estimator(td)
        cost = td.get(("next", self._cost_keys["cost"]))
        if cost.shape == td.shape:  # a [*B] cost: give it the trailing constraint dim
            td.set(("next", self._cost_keys["cost"]), cost.unsqueeze(-1).float())
        run_cost_gae(self.cost_estimator, td, self._cost_keys["cost_advantage"], self._cost_keys["cost_value_target"])
        if normalize:
            normalize_advantages(td, self.tensor_keys.advantage, self._cost_keys["cost_advantage"])
        return td

    # -- losses ----------------------------------------------------------------------------
    def policy_loss(self, td: TensorDictBase) -> TensorDict:
        """The penalised clipped surrogate (and entropy term); diagnostics ``kl``, ``clip_fraction``, ..."""
        adv = td.get(self.tensor_keys.advantage)
        cadv = td.get(self._cost_keys["cost_advantage"])
        nu = self.penalty.detach()
        total = nu.sum()
        # A shallow copy: ClipPPOLoss._log_weight runs the actor on the tensordict it gets, which would
        # write the current loc/scale over the behaviour policy's and make the KL below compare the
        # policy with itself (and the updater's early stop on it never fire).
        log_weight, dist, kl_approx, _ = self._log_weight(td.clone(False), adv_shape=adv.shape[:-1])
        ratio = log_weight.exp()
        low, high = self._clip_bounds
        if self.penalty_form == "advantage":
            adv = (adv - (cadv * nu).sum(-1, keepdim=True)) / (1.0 + total)
        gain = torch.minimum(ratio * adv, log_weight.clamp(low, high).exp() * adv).mean()
        cost_surrogate = (ratio * cadv).reshape(-1, cadv.shape[-1]).mean(0)  # [M]
        if self.penalty_form == "objective":
            objective = (gain - (nu * cost_surrogate).sum()) / (1.0 + total)
        else:
            objective = gain
        out = TensorDict({
            "loss_objective": -objective,
            "reward_surrogate": gain.detach(),
            "cost_surrogate": cost_surrogate.detach(),
            "kl_approx": kl_approx.detach().mean(),
            "clip_fraction": ((log_weight < low) | (log_weight > high)).float().mean(),
            "penalty": nu,
        })
        if self.entropy_bonus:
            entropy = self._get_entropy(dist, adv_shape=adv.shape[:-1])
            out.set("entropy", entropy.detach().mean())
            out.set("loss_entropy", self._weighted_loss_entropy(entropy).mean())
        if "loc" in td.keys() and "scale" in td.keys():
            loc, scale = normal_params(dist)
            out.set("kl", gaussian_kl(td.get("loc"), td.get("scale"), loc, scale).mean().detach())
        return out

    def value_loss(self, td: TensorDictBase) -> TensorDict:
        """``mean((target - V)^2)`` for the reward critic and (summed over M) the cost critic."""
        v_td = self.critic_network(td.select(*self.critic_network.in_keys).clone(False))
        value = v_td.get(self.tensor_keys.value)
        loss_v = (td.get(self.tensor_keys.value_target) - value).pow(2).mean()
        c_td = self.cost_critic_network(td.select(*self.cost_critic_network.in_keys).clone(False))
        cvalue = c_td.get(self._cost_keys["cost_value"])
        ctarget = td.get(self._cost_keys["cost_value_target"])
        loss_c = (ctarget - cvalue).pow(2).reshape(-1, cvalue.shape[-1]).mean(0).sum()
        return TensorDict({"loss_critic": loss_v, "loss_cost_critic": loss_c})

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict
        if self.tensor_keys.advantage not in td.keys(True) or self._cost_keys["cost_advantage"] not in td.keys(True):
            td = self.compute_advantages(td.clone(False))
        out = self.policy_loss(td)
        out.update(self.value_loss(td))
        return out
