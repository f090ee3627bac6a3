r"""Constrained Policy Optimization (Achiam, Held, Tamar and Abbeel, 2017).

Each epoch solves, around the behaviour policy :math:`\theta_k`, the trust-region problem with
one linearised cost constraint (the paper's eq. 10; safety-starter-agents' ``CPOAgent``,
``safe_rl/pg/agents.py``, in its minimisation form):

.. math::
    \min_\Delta\ g^\top \Delta \quad \text{s.t.}\quad c + b^\top \Delta \le 0,\quad
    \tfrac12 \Delta^\top H \Delta \le \delta, \qquad \theta_{k+1} = \theta_k + \Delta,

with :math:`g = \nabla_\theta L^\pi` (``L^\pi = -E[\rho A^r]``), :math:`b = \nabla_\theta E[\rho A^c]`,
:math:`H` the Fisher matrix (the Hessian of the mean KL, plus ``damping`` I), :math:`\delta` the
target KL and :math:`c = (J_c - d) / \bar T` the constraint gap rescaled by the mean episode
length (the surrogate is per step). With :math:`v = H^{-1} g`, :math:`w = H^{-1} b` (conjugate
gradient on Fisher-vector products), :math:`q = g^\top v`, :math:`r = g^\top w`,
:math:`s = b^\top w`, :math:`A = q - r^2/s`, :math:`B = 2\delta - c^2/s`, the dual is solved in
closed form (:func:`cpo_step`; it returns :math:`\Delta = -x`):

* case 3/4 (``c < 0``, ``B < 0``, or ``b = 0``): the constraint is inactive: the TRPO step
  :math:`x = v / \lambda`, :math:`\lambda = \sqrt{q / 2\delta}`;
* case 1/2 (``B >= 0``): :math:`\lambda` the better of the two projected stationary points,
  :math:`\nu = \max(0, \lambda c - r) / s`, :math:`x = (v + \nu w) / \lambda`;
* case 0 (``c >= 0``, ``B < 0``: the trust region holds no feasible point): the recovery step
  :math:`x = \sqrt{2\delta / s}\, w`, which only decreases the cost.

Then a backtracking line search (step :math:`0.8^j x`, ``j < 10``) accepts the first step with
mean KL <= δ, a lower policy loss (cases 2-4 only) and a cost-surrogate change <= max(-c, 0);
if none passes the old parameters stay.

Defaults (safety-starter-agents' ``TrustRegionAgent`` / ``run_polopt_agent`` / ``tro.cg``): target
KL 0.01, damping 0.1, 10 CG iterations, backtrack coefficient 0.8, 10 backtracking steps, value
lr 1e-3 with 80 value iterations, gamma = cost_gamma = 0.99, lambda = cost_lambda = 0.97, reward
advantages standardised and cost advantages centred. CPO has one cost constraint (``M = 1``):
the closed form does not extend to several.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule
from torch.nn.utils import parameters_to_vector, vector_to_parameters
from torchrl.objectives import LossModule
from torchrl.objectives.value import GAE

from torchrl_safe.conventions import COST_KEY
from torchrl_safe.objectives.ppo_lag import EPS, gaussian_kl, normal_params, normalize_advantages, run_cost_gae


def conjugate_gradient(hvp: Callable[[torch.Tensor], torch.Tensor], b: torch.Tensor, iters: int = 10,
                       residual_tol: float = 1e-10) -> torch.Tensor:
    """Approximately solve ``H x = b`` with ``iters`` conjugate-gradient steps (``hvp(v) = H v``)."""
    x = torch.zeros_like(b)
    r = b.clone()
    p = r.clone()
    rr = r.dot(r)
    for _ in range(iters):
        if rr <= residual_tol:
            break
        hp = hvp(p)
        alpha = rr / (p.dot(hp) + EPS)
        x = x + alpha * p
        r = r - alpha * hp
        rr_new = r.dot(r)
        p = r + (rr_new / rr) * p
        rr = rr_new
    return x


def cpo_step(g: torch.Tensor, b: torch.Tensor, c: float, hvp: Callable, target_kl: float,
             cg_iters: int = 10) -> tuple[torch.Tensor, dict]:
    """The CPO step ``Δ`` (parameters move by ``+Δ``) and its diagnostics (module docstring).

    ``g``: the gradient of the policy loss; ``b``: of the cost surrogate; ``c``: the (rescaled)
    constraint gap; ``hvp(v) = H v``. The linearised constraint is ``c + b·Δ <= 0``, the
    trust region ``Δ'HΔ/2 <= target_kl``.
    """
    c = float(c)
    v = conjugate_gradient(hvp, g, cg_iters)
    approx_g = hvp(v)
    q = float(v.dot(approx_g))
    if float(b.dot(b)) <= 1e-8 and c < 0:
        w, r, s, A, B, case = torch.zeros_like(b), 0.0, 0.0, 0.0, 0.0, 4
    else:
        w = conjugate_gradient(hvp, b, cg_iters)
        r = float(w.dot(approx_g))
        s = float(w.dot(hvp(w)))
        A = q - r ** 2 / (s + EPS)
        B = 2 * target_kl - c ** 2 / (s + EPS)
        if c < 0 and B < 0:
            case = 3
        elif c < 0 and B >= 0:
            case = 2
        elif c >= 0 and B >= 0:
            case = 1
        else:
            case = 0
    if case in (3, 4):
        lam, nu = math.sqrt(max(q, 0.0) / (2 * target_kl)), 0.0
    elif case in (1, 2):
        rc = r / c if c != 0 else (math.copysign(math.inf, r) if r != 0 else 0.0)
        la, lb = (0.0, rc), (rc, math.inf)
        if c >= 0:
            la, lb = lb, la
        proj = lambda x, lim: max(lim[0], min(lim[1], x))  # noqa: E731
        lam_a = proj(math.sqrt(max(A, 0.0) / B) if B > 0 else math.inf, la)
        lam_b = proj(math.sqrt(max(q, 0.0) / (2 * target_kl)), lb)
        f_a = -0.5 * (A / (lam_a + EPS) + B * lam_a) - r * c / (s + EPS)
        f_b = -0.5 * (q / (lam_b + EPS) + 2 * target_kl * lam_b)
        lam = lam_a if f_a >= f_b else lam_b
        nu = max(0.0, lam * c - r) / (s + EPS)
    else:
        lam, nu = 0.0, math.sqrt(2 * target_kl / (s + EPS))
    x = (v + nu * w) / (lam + EPS) if case > 0 else nu * w
    return -x, {"optim_case": float(case), "lambda": lam, "nu": nu, "q": q, "r": r, "s": s, "A": A, "B": B, "c": c}


class CPOLoss(LossModule):
    """The surrogates, KL and value losses of CPO; :class:`CPOUpdater` takes the policy step.

    Args:
        actor_network: a probabilistic Gaussian actor writing ``loc``/``scale``/``action_log_prob``.
        critic_network: the reward value network (``state_value``).
        cost_critic_network: the cost value network, one output (``cost_value``).
        cost_limit: ``d``.
        gamma, lmbda, cost_gamma, cost_lmbda: the two GAEs (0.99, 0.97 each).

    ``forward`` returns ``loss_critic`` and ``loss_cost_critic`` (trained by Adam) and the
    detached ``reward_surrogate``, ``cost_surrogate`` and ``kl``; :meth:`surrogates` gives them
    differentiable in the actor's parameters.
    """

    default_keys = {"advantage": "advantage", "value_target": "value_target", "value": "state_value",
                    "sample_log_prob": "action_log_prob", "action": "action", "reward": "reward",
                    "done": "done", "terminated": "terminated", "cost": COST_KEY, "cost_value": "cost_value",
                    "cost_advantage": "cost_advantage", "cost_value_target": "cost_value_target",
                    "loc": "loc", "scale": "scale"}

    def __init__(self, actor_network, critic_network: TensorDictModule, cost_critic_network: TensorDictModule, *,
                 cost_limit: float = 25.0, gamma: float = 0.99, lmbda: float = 0.97, cost_gamma: float = 0.99,
                 cost_lmbda: float = 0.97):
        super().__init__()
        limit = torch.as_tensor(cost_limit, dtype=torch.float32).reshape(-1)
        if limit.numel() != 1:
            raise ValueError(f"CPO takes one cost constraint; cost_limit has {limit.numel()} entries.")
        self.actor_network = actor_network
        self.critic_network = critic_network
        self.cost_critic_network = cost_critic_network
        self.register_buffer("cost_limit", limit)
        self.keys = dict(self.default_keys)
        self.gammas = (gamma, lmbda, cost_gamma, cost_lmbda)
        self._build_estimators()

    def set_keys(self, **kwargs):
        unknown = set(kwargs) - set(self.keys)
        if unknown:
            raise ValueError(f"unknown keys {sorted(unknown)}; allowed: {sorted(self.keys)}.")
        self.keys.update(kwargs)
        self._build_estimators()
        return self

    def _build_estimators(self):
        k, (g, lm, cg, clm) = self.keys, self.gammas
        self.critic_network.out_keys = [k["value"]]
        self.cost_critic_network.out_keys = [k["cost_value"]]
        rew = GAE(gamma=g, lmbda=lm, value_network=self.critic_network)
        rew.set_keys(reward=k["reward"], value=k["value"], advantage=k["advantage"], value_target=k["value_target"],
                     done=k["done"], terminated=k["terminated"])
        cost = GAE(gamma=cg, lmbda=clm, value_network=self.cost_critic_network)
        cost.set_keys(reward=k["cost"], value=k["cost_value"], advantage=k["cost_advantage"],
                      value_target=k["cost_value_target"], done=k["done"], terminated=k["terminated"])
        self.__dict__["estimators"] = (rew, cost)  # not submodules (the critics are registered once)

    def actor_parameters(self) -> list:
        return [p for p in self.actor_network.parameters() if p.requires_grad]

    @torch.no_grad()
    def compute_advantages(self, td: TensorDictBase, normalize: bool = True) -> TensorDictBase:
        rew, cost = self.estimators
        rew(td)
        c = td.get(("next", self.keys["cost"]))
        if c.shape == td.shape:
            td.set(("next", self.keys["cost"]), c.unsqueeze(-1).float())
        run_cost_gae(cost, td, self.keys["cost_advantage"], self.keys["cost_value_target"])
        if normalize:
            normalize_advantages(td, self.keys["advantage"], self.keys["cost_advantage"])
        return td

    def surrogates(self, td: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """``(E[ρ A^r], E[ρ A^c], mean KL(old || new))`` at the actor's current parameters."""
        k = self.keys
        dist = self.actor_network.get_dist(td.select(*self.actor_network.in_keys).clone(False))
        action = td.get(k["action"])
        log_prob = dist.log_prob(action)
        old = td.get(k["sample_log_prob"])
        log_prob = log_prob.reshape(old.shape)
        ratio = (log_prob - old).exp()
        adv = td.get(k["advantage"]).reshape(old.shape)
        cadv = td.get(k["cost_advantage"]).reshape(old.shape)
        loc, scale = normal_params(dist)
        kl = gaussian_kl(td.get(k["loc"]), td.get(k["scale"]), loc, scale).mean()
        return (ratio * adv).mean(), (ratio * cadv).mean(), kl

    def value_loss(self, td: TensorDictBase) -> TensorDict:
        k = self.keys
        v = self.critic_network(td.select(*self.critic_network.in_keys).clone(False)).get(k["value"])
        cv = self.cost_critic_network(td.select(*self.cost_critic_network.in_keys).clone(False)).get(k["cost_value"])
        return TensorDict({"loss_critic": (td.get(k["value_target"]) - v).pow(2).mean(),
                           "loss_cost_critic": (td.get(k["cost_value_target"]) - cv).pow(2).mean()})

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        td = tensordict
        if self.keys["advantage"] not in td.keys(True) or self.keys["cost_advantage"] not in td.keys(True):
            td = self.compute_advantages(td.clone(False))
        out = self.value_loss(td)
        with torch.no_grad():
            surr, csurr, kl = self.surrogates(td)
        out.update({"reward_surrogate": surr, "cost_surrogate": csurr, "kl": kl})
        return out


class CPOUpdater:
    """One CPO policy step per epoch (module docstring) on a rollout with advantages.

    Args:
        loss: a :class:`CPOLoss`.
        target_kl: δ (0.01).
        damping: added to the Fisher-vector product (0.1).
        cg_iters: conjugate-gradient iterations (10).
        backtrack_coeff, backtrack_iters: the line search (0.8, 10).
    """

    def __init__(self, loss: CPOLoss, target_kl: float = 0.01, damping: float = 0.1, cg_iters: int = 10,
                 backtrack_coeff: float = 0.8, backtrack_iters: int = 10):
        if target_kl <= 0:
            raise ValueError(f"target_kl={target_kl} is not allowed: it must be > 0.")
        self.loss, self.target_kl, self.damping = loss, target_kl, damping
        self.cg_iters, self.backtrack_coeff, self.backtrack_iters = cg_iters, backtrack_coeff, backtrack_iters

    def step(self, td: TensorDictBase, episode_cost: float, episode_length: float) -> dict:
        """Update the actor in place; ``episode_cost`` is the measured mean episode cost ``J_c``."""
        params = self.loss.actor_parameters()
        surr, csurr, kl = self.loss.surrogates(td)
        pi_loss = -surr
        g = parameters_to_vector(torch.autograd.grad(pi_loss, params, retain_graph=True))
        b = parameters_to_vector(torch.autograd.grad(csurr, params, retain_graph=True))
        grad_kl = parameters_to_vector(torch.autograd.grad(kl, params, create_graph=True))

        def hvp(vec: torch.Tensor) -> torch.Tensor:
            hv = torch.autograd.grad(grad_kl.dot(vec), params, retain_graph=True)
            return parameters_to_vector(hv).detach() + self.damping * vec

        c = (float(episode_cost) - float(self.loss.cost_limit[0])) / (float(episode_length) + EPS)
        step, info = cpo_step(g.detach(), b.detach(), c, hvp, self.target_kl, self.cg_iters)
        old = parameters_to_vector(params).detach().clone()
        pi_old, cost_old = float(pi_loss.detach()), float(csurr.detach())
        accepted = -1
        with torch.no_grad():
            for j in range(self.backtrack_iters):
                vector_to_parameters(old + self.backtrack_coeff ** j * step, params)
                s_new, c_new, kl_new = self.loss.surrogates(td)
                if (float(kl_new) <= self.target_kl and (-float(s_new) <= pi_old if info["optim_case"] > 1 else True)
                        and float(c_new) - cost_old <= max(-c, 0.0)):
                    accepted = j
                    break
            if accepted < 0:
                vector_to_parameters(old, params)
            s_new, c_new, kl_new = self.loss.surrogates(td)
        info.update({"backtrack_iters": float(accepted), "kl": float(kl_new),
                     "reward_surrogate": float(s_new), "cost_surrogate": float(c_new),
                     "step_norm": float(step.norm())})
        return info
