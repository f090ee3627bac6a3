r"""S independent WCSAC / SAC-Lag runs as one batched update (issue 16).

:class:`VectorizedWCSAC` takes ``S`` :class:`~torchrl_safe.objectives.WCSACLoss` modules (one per
run: same architecture, any seeds, per-run risk level ``alpha``, cost limit :math:`\bar d`, damping
and starting weights) and stacks every parameter with a leading run dimension: actor weights
``[S, out, in]``, twin reward critics ``[S, E, out, in]``, cost critic ``[S, ...]``, the entropy
weights :math:`\theta_\beta` ``[S]`` and safety weights :math:`\theta_\omega` ``[S, M]``. One call
computes, for every run ``s`` on its own batch ``[S, B]``, the losses of eq 2.8 (reward critics),
eq 2.7 / 3.7-3.10 / 4.3 (the cost critic), eq 3.13 (actor), eq 2.9 (entropy weight) and eq 3.14
(safety weight) exactly as ``WCSACLoss`` does for one run (tested against ``S`` single-run modules
fed the same batches, parameters and noise), with one batched matrix product per layer for all runs
(``torch.baddbmm`` over ``[S, B, in]``; the twin critics as ``S * E`` members).

Every run's losses depend only on its own parameters, so the gradient of the sum over runs is each
run's own gradient, and one Adam over the stacked tensors is, element by element, the ``S`` Adams of
``S`` single runs (Adam is elementwise; all runs take the same number of steps). Polyak averaging is
one ``torch._foreach_lerp_`` (as :class:`~torchrl_safe.objectives.FusedSoftUpdate`).

Random draws (the reparameterised actions, the quantile fractions, the collection actions): with
:attr:`VectorizedWCSAC.generators` set (one ``torch.Generator`` per run, what
:class:`~torchrl_safe.training.VectorizedOffPolicyTrainer` does) run ``s`` draws its slice from its own
generator, with the shape and in the order a single run's ``WCSACLoss`` draws them from the global
generator, so a run continues the stream its seed started whatever else shares the process;
without them, one draw of ``[S, ...]`` per kind from the process's generator (each run's samples have a
single run's distribution, not its numbers). :meth:`VectorizedWCSAC.forward` also takes ``noise`` (a
callable) to feed given draws (the tests do).

Supported: the library's networks on their tensor-level paths (a tanh-Gaussian MLP actor, MLP reward
critics, :class:`~torchrl_safe.objectives.ExpectedCostLoss`,
:class:`~torchrl_safe.objectives.GaussianCostLoss`, :class:`~torchrl_safe.objectives.QuantileCostLoss`
with a linear head), mean reduction, no masks or sample weights (what the recipes use). Anything else
is refused when the group is built, naming what is not supported. SaGui's student (``DistillationLoss``: the
KL-to-guide reward, the importance ratios) is :class:`~torchrl_safe.objectives.VectorizedDistillation`, which
fills this class's hooks (``_reward``, ``_target_entropy_weight``, ``_row_weights``).

Device-agnostic: the stacked tensors live where the losses' parameters are (``.to(device)`` moves them);
``write_back`` copies them into the per-run modules (for collection, checkpoints, ``policy.pt``).
"""

from __future__ import annotations

import math
from typing import Callable, Sequence

import torch
from tensordict.nn import TensorDictModuleBase
from torch import nn

from torchrl_safe.modules.quantile_network import cosine_table
from torchrl_safe.modules.risk import gaussian_cvar_coefficient
from torchrl_safe.objectives.cost_critic import ExpectedCostLoss
from torchrl_safe.objectives.gaussian_cost_critic import GaussianCostLoss
from torchrl_safe.objectives.quantile_cost_critic import QuantileCostLoss
from torchrl_safe.objectives.wcsac import _DISTANCES, WCSACLoss

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)
Noise = Callable[[str, tuple, torch.Tensor], torch.Tensor]
"""``noise(kind, shape, like) -> tensor``: ``kind`` is ``next_action`` / ``action`` (standard normal) or
``online`` / ``target`` / ``tail`` (uniform [0, 1) fractions of the quantile critic)."""


def _default_noise(kind: str, shape: tuple, like: torch.Tensor) -> torch.Tensor:
    if kind in ("next_action", "action"):
        return torch.randn(shape, device=like.device, dtype=like.dtype)
    return torch.rand(shape, device=like.device, dtype=like.dtype)


def stacked_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``x`` ``[R, n, in]`` through per-member weights ``[R, out, in]``: ``[R, n, out]`` (one ``baddbmm``)."""
    if bias is None:
        return torch.bmm(x, weight.transpose(-1, -2))
    return torch.baddbmm(bias.unsqueeze(-2), x, weight.transpose(-1, -2))


def _check(cond: bool, message: str) -> None:
    if not cond:
        raise ValueError(f"VectorizedWCSAC: {message}")


class GroupSampler(TensorDictModuleBase):
    """The collection policy of a batched env ``[S * B]``: run ``s``'s actor on its ``B`` rows (a random draw).

    With ``random_phase`` (a callable, true while the runs collect their uniformly random first frames) and
    the env's ``action_spec`` (bounded), it also draws those random actions, per run from the group's
    generators (the collector is then built without ``init_random_frames``).
    """

    def __init__(self, group: "VectorizedWCSAC", random_phase=None, action_spec=None):
        super().__init__()
        self.group = [group]  # not a submodule
        fa = group.losses[0]._fast_actor
        self.in_keys = [fa.in_key]
        self.out_keys = [group.losses[0].tensor_keys.action]
        self.random_phase = random_phase
        self._bounds = None
        if action_spec is not None:
            self.set_action_spec(action_spec)

    def set_action_spec(self, action_spec) -> None:
        """The env's (bounded) action spec: the range of the random first frames."""
        space = getattr(action_spec, "space", None)
        if space is None or not hasattr(space, "low"):
            raise ValueError(f"GroupSampler: random first frames need a bounded action spec, got {action_spec}.")
        self._bounds = (space.low, space.high)

    def forward(self, tensordict):
        obs = tensordict.get(self.in_keys[0])
        group = self.group[0]
        if self.random_phase is not None and self.random_phase():
            if self._bounds is None:
                raise ValueError("GroupSampler: random first frames need the env's action spec (set_action_spec).")
            S = group.num_runs
            low, high = (x.expand(*tensordict.batch_size, *x.shape[len(tensordict.batch_size):]).reshape(
                S, -1, x.shape[-1]) for x in self._bounds)
            action = group.random_actions(low, high).reshape(*tensordict.batch_size, low.shape[-1])
        else:
            action = group.sample_actions(obs)
        tensordict.set(self.out_keys[0], action)
        return tensordict


class VectorizedWCSAC(nn.Module):
    r"""``S`` runs of :class:`~torchrl_safe.objectives.WCSACLoss` as one module with stacked parameters.

    Args:
        losses: the ``S`` per-run losses (built the same way, possibly with different seeds,
            ``alpha``, ``cost_limit``, ``damping_scale``, starting weights). Their current parameters,
            target parameters and weights are copied into the stacked tensors.
        lr: the optimizer's learning rate (the safety weights at ``lr * safety_lr_multiplier``, as
            :meth:`WCSACLoss.param_groups`).
        tau: the Polyak step of the target networks (``FusedSoftUpdate``'s ``tau``).

    Call :meth:`update` with a stacked batch (a ``[S, B]`` TensorDict) for one gradient step of every
    run, or :meth:`forward` for the losses ``[S]`` without stepping.
    """

    generators: list[torch.Generator] | None = None
    """One generator per run for every random draw of the group (see the module docstring), or None."""
    loss_class = WCSACLoss
    """The per-run loss type this group computes (exactly this type: its hooks are the group's)."""

    def __init__(self, losses: Sequence[WCSACLoss], lr: float, tau: float = 0.005):
        super().__init__()
        losses = list(losses)
        _check(len(losses) >= 1, "needs at least one loss.")
        self.num_runs = len(losses)
        first = losses[0]
        for i, loss in enumerate(losses):
            _check(type(loss) is self.loss_class,
                   f"run {i} is a {type(loss).__name__}; this group vectorizes {self.loss_class.__name__} itself "
                   "(a subclass with its own hooks needs its own group, e.g. VectorizedDistillation for SaGui's "
                   "student).")
            _check(loss._fast_actor is not None and loss._fast_q is not None,
                   f"run {i}'s actor or reward critic is not on the tensor-level path (a tanh-Gaussian MLP actor "
                   "and MLP critics from torchrl_safe.modules are needed).")
            _check(loss.reduction == "mean", f"run {i} has reduction={loss.reduction!r}; only 'mean'.")
            _check(not loss._auto_target_entropy, f"run {i}'s target entropy is unresolved; pass action_dim.")
            for name in ("gamma", "num_qvalue_nets", "loss_function", "safety_lr_multiplier", "safety_actions"):
                _check(getattr(loss, name) == getattr(first, name),
                       f"{name} differs between runs ({getattr(first, name)!r} vs {getattr(loss, name)!r}); "
                       "only alpha, cost_limit, damping_scale and the starting weights may.")
            _check(type(loss.cost_critic) is type(first.cost_critic), "the runs have different cost critics.")
            for fixed in ("raw_entropy_weight", "raw_safety_weight"):
                _check(isinstance(getattr(loss, fixed), nn.Parameter) == isinstance(getattr(first, fixed), nn.Parameter),
                       f"{fixed} is learned in some runs and fixed in others.")
        critic = first.cost_critic
        self.critic_kind = {ExpectedCostLoss: "expected", GaussianCostLoss: "gaussian",
                            QuantileCostLoss: "iqn"}.get(type(critic))
        _check(self.critic_kind is not None, f"the cost critic {type(critic).__name__} is not supported.")
        if self.critic_kind == "iqn":
            _check(critic._parts is not None and critic._parts.linear_head,
                   "the quantile critic must be the library's QuantileCostNetwork with a linear head "
                   "(head_hidden_sizes=[]).")
            settings = ("gamma", "num_quantiles", "num_target_quantiles", "num_cvar_quantiles", "kappa", "fractions",
                        "quantile_floor", "share_fractions")
        else:
            _check(critic._fn is not None, "the cost critic's network is not on the tensor-level path.")
            settings = ("gamma",) + (("mask_variance_target", "var_min", "var_max")
                                     if self.critic_kind == "gaussian" else ())
        for loss in losses[1:]:
            for name in settings:
                _check(getattr(loss.cost_critic, name) == getattr(critic, name),
                       f"the cost critic's {name} differs between runs.")
        self.gamma, self.E = first.gamma, first.num_qvalue_nets
        self.distance = _DISTANCES[first.loss_function]
        self.c_gamma = critic.gamma
        self.safety_lr_multiplier = first.safety_lr_multiplier
        self.safety_actions = first.safety_actions
        self.lr, self.tau = float(lr), float(tau)
        if self.critic_kind == "iqn":
            for name in settings[1:]:
                setattr(self, name, getattr(critic, name))
            parts = critic._parts
            self.embedding_dim, self.embedding_act = parts.embedding_dim, parts.embedding_act
            self._iqn_split = (len(parts.trunk_paths), len(parts.trunk_paths) + len(parts.emb_paths))
            self._trunk_fn = parts.trunk_fn
        elif self.critic_kind == "gaussian":
            self.mask_variance_target, self.var_min, self.var_max = (
                critic.mask_variance_target, critic.var_min, critic.var_max)

        # -- the stacked parameters, in the order of each run's optimizer (param_groups) ----
        groups = [loss.param_groups(self.lr) for loss in losses]
        shapes = [[tuple(p.shape) for g in gs for p in g["params"]] for gs in groups]
        _check(all(s == shapes[0] for s in shapes), "the runs' networks have different shapes.")
        index = {}
        stacked = []
        self._group_sizes = [len(g["params"]) for g in groups[0]]
        for k, p0 in enumerate([p for g in groups[0] for p in g["params"]]):
            index[id(p0)] = k
            stacked.append(nn.Parameter(torch.stack([
                [p for g in gs for p in g["params"]][k].detach() for gs in groups]).clone()))
        self.params = nn.ParameterList(stacked)
        self._run_params = [[p for g in gs for p in g["params"]] for gs in groups]

        def slots(plist):
            missing = [tuple(p.shape) for p in plist if id(p) not in index]
            _check(not missing, f"parameters of shapes {missing} are not among the loss's optimizer parameters.")
            return [index[id(p)] for p in plist]

        cc = critic
        self._actor_slots = slots(first._fast_actor.params(first.actor_network_params))
        self._actor_fn = first._fast_actor.net.fn
        self._q_slots = slots(first._fast_q.params(first.qvalue_network_params))
        self._q_fn = first._fast_q.fn
        self._q_in_keys = list(first._fast_q.in_keys)
        if self.critic_kind == "iqn":
            c_paths = cc._parts._all_paths
            self._c_slots = slots([cc.cost_network_params.get(p) for p in c_paths])
        else:
            c_paths = cc._fn.paths
            self._c_fn = cc._fn.fn
            self._c_slots = slots([cc.cost_network_params.get(p) for p in c_paths])
        self._q_paths, self._c_paths = list(first._fast_q.paths), list(c_paths)
        self.target_q_params = [torch.stack([loss.target_qvalue_network_params.get(p).detach() for loss in losses])
                                .clone() for p in self._q_paths]
        self.target_c_params = [torch.stack([loss.cost_critic.target_cost_network_params.get(p).detach()
                                             for loss in losses]).clone() for p in self._c_paths]
        for name in ("raw_entropy_weight", "raw_safety_weight"):
            p0 = getattr(first, name)
            if isinstance(p0, nn.Parameter):
                setattr(self, f"_{name}_slot", index[id(p0)])
            else:
                setattr(self, f"_{name}_slot", None)
                self.register_buffer(f"_{name}", torch.stack([getattr(loss, name).detach() for loss in losses]).clone())
        self.register_buffer("cost_limit", torch.stack([loss.cost_limit for loss in losses]).clone())  # [S, M]
        self.register_buffer("target_entropy", torch.stack([loss.target_entropy for loss in losses]).clone())
        self.register_buffer("damping_scale", torch.tensor([loss.damping_scale for loss in losses]))
        self.alphas = [loss.alpha for loss in losses]
        self.register_buffer("alpha", torch.tensor(self.alphas))
        self.register_buffer("cvar_coefficient", torch.tensor([gaussian_cvar_coefficient(a) for a in self.alphas]))
        self.losses = losses  # the per-run modules (a plain list: not submodules, their state is theirs)
        self._keys = first.tensor_keys
        k, obs = self._keys, first._fast_actor.in_key
        self.in_keys = [obs, k.action, ("next", obs), ("next", k.reward), ("next", k.terminated), ("next", k.cost),
                        *self._extra_in_keys(first)]
        """The batch entries :meth:`forward` reads."""
        _check(set(self._q_in_keys) == {obs, k.action} and len(self._q_in_keys) == 2,
               f"the reward critic reads {self._q_in_keys}; the vectorized path needs the actor's input {obs!r} "
               f"and the action {k.action!r}.")
        c_in = list(critic._input_keys if self.critic_kind == "iqn" else critic._fn.in_keys)
        _check(c_in == [obs, k.action], f"the cost critic reads {c_in}; the vectorized path needs [{obs!r}, "
                                        f"{k.action!r}] in that order.")
        self.optimizer = self._build_optimizer()

    # -- plumbing ----------------------------------------------------------------------------
    def _apply(self, fn, recurse=True):
        out = super()._apply(fn, recurse)
        self.target_q_params = [fn(t) for t in self.target_q_params]
        self.target_c_params = [fn(t) for t in self.target_c_params]
        if hasattr(self, "optimizer"):
            self.optimizer = self._build_optimizer(self.optimizer.state_dict())
        return out

    def _build_optimizer(self, state=None) -> torch.optim.Optimizer:
        params = list(self.params)
        a = self._group_sizes[0]
        groups = [{"params": params[:a], "lr": self.lr}]
        if len(self._group_sizes) > 1:
            groups.append({"params": params[a:], "lr": self.lr * self.safety_lr_multiplier})
        fused = all(p.is_floating_point() and p.device.type in ("cpu", "cuda") for p in params)
        opt = torch.optim.Adam(groups, lr=self.lr, fused=fused or None)
        if state is not None:
            opt.load_state_dict(state)
        return opt

    def _weight(self, name):
        slot = getattr(self, f"_{name}_slot")
        return self.params[slot] if slot is not None else getattr(self, f"_{name}")

    @property
    def entropy_weight(self) -> torch.Tensor:
        r""":math:`\beta_s = \mathrm{softplus}(\theta_{\beta,s})`, ``[S]``."""
        return nn.functional.softplus(self._weight("raw_entropy_weight"))

    @property
    def safety_weight(self) -> torch.Tensor:
        r""":math:`\omega_s`, ``[S, M]``."""
        return nn.functional.softplus(self._weight("raw_safety_weight"))

    # -- networks over stacked parameters ------------------------------------------------------
    def _noise(self, kind: str, shape: tuple, like: torch.Tensor) -> torch.Tensor:
        """The group's draws (:data:`Noise`): run ``s``'s slice ``shape[1:]`` from ``generators[s]`` when set."""
        if self.generators is None:
            return _default_noise(kind, shape, like)
        _check(len(self.generators) == self.num_runs,
               f"{len(self.generators)} generators for {self.num_runs} runs.")
        fn = torch.randn if kind in ("next_action", "action", "collect") else torch.rand
        return torch.stack([fn(shape[1:], generator=g, device=g.device, dtype=like.dtype)
                            for g in self.generators]).to(like.device)

    def random_actions(self, low: torch.Tensor, high: torch.Tensor) -> torch.Tensor:
        """Uniform actions ``[S, B, A]`` in ``[low, high]`` (each ``[S, B, A]``), as torchrl's ``Bounded.rand`` draws
        them for a run's random frames (run ``s`` from ``generators[s]``; the process's generator without them)."""
        gens = self.generators or [None] * self.num_runs
        u = torch.stack([torch.zeros(low.shape[1:], dtype=low.dtype, device=low.device).uniform_(generator=g)
                         for g in gens])
        out = u * (high - low) + low
        return torch.where(out < low, low, torch.where(out > high, high, out))

    def _plist(self, slots, detach=False):
        out = [self.params[k] for k in slots]
        return [p.detach() for p in out] if detach else out

    def _actor_sample(self, obs, eps):
        r"""``tanh_normal_rsample`` of :mod:`torchrl_safe.modules.functional` (the same expression) with the noise ``eps``."""
        loc, scale = self._actor_fn(self._plist(self._actor_slots), obs)
        fa = self.losses[0]._fast_actor
        low, high = fa.low.to(loc), fa.high.to(loc)
        half = ((high - low) / 2).expand(loc.shape[-1:])
        mid = ((high + low) / 2).expand(loc.shape[-1:])
        log_const = half.log().sum() + _HALF_LOG_2PI * loc.shape[-1]
        u = loc + scale * eps
        action = torch.tanh(u) * half + mid
        log_prob = -(0.5 * eps.pow(2) + scale.log() + 2.0 * (_LOG_2 - u - nn.functional.softplus(-2.0 * u))).sum(
            -1, keepdim=True) - log_const
        return action, log_prob

    def _q(self, plist, inputs):
        """Twin critics: ``[S, E, ...]`` weights as ``S*E`` members; inputs ``[S, n, d]`` -> ``[S, E, n, 1]``."""
        S, E = self.num_runs, self.E
        flat = [p.reshape(S * E, *p.shape[2:]) for p in plist]
        xs = [x.unsqueeze(1).expand(S, E, *x.shape[1:]).reshape(S * E, *x.shape[1:]) for x in inputs]
        out = self._q_fn(flat, *xs)
        return out.reshape(S, E, *out.shape[1:])

    def _q_inputs(self, obs, action):
        key = self._keys.action
        return [action if k == key else obs for k in self._q_in_keys]

    @torch.no_grad()
    def sample_actions(self, observation: torch.Tensor) -> torch.Tensor:
        r"""Collection actions :math:`a = m + h\tanh(\mu_s + \sigma_s\epsilon)` for ``[S * B, obs]`` rows (run ``s``'s
        actor on rows ``s*B .. (s+1)*B - 1``), as :class:`~torchrl_safe.modules.TanhNormalSampler` draws them."""
        S = self.num_runs
        param = self.params[0]
        obs = observation.reshape(S, -1, observation.shape[-1]).to(param.device, param.dtype)
        loc, scale = self._actor_fn(self._plist(self._actor_slots, detach=True), obs)
        fa = self.losses[0]._fast_actor
        low, high = fa.low.to(loc), fa.high.to(loc)
        action = torch.tanh(loc + scale * self._noise("collect", tuple(loc.shape), loc)) * ((high - low) / 2) \
            + (high + low) / 2
        return action.reshape(*observation.shape[:-1], action.shape[-1]).to(observation)  # back where the env is

    # -- the quantile critic (linear head, see QuantileNetworkParts.quantiles) -------------------
    def _iqn_groups(self, plist):
        a, b = self._iqn_split
        return plist[:a], plist[a:b], plist[b:]

    def _embed(self, emb_params, tau):
        r""":math:`\psi(\tau)`: ``tau`` ``[S, r, N]`` to ``[S, r, N, H]``."""
        weight, bias = emb_params
        S = tau.shape[0]
        cos = cosine_table(tau, self.embedding_dim).T.reshape(S, -1, self.embedding_dim)
        return self.embedding_act(stacked_linear(cos, weight, bias)).view(*tau.shape, -1)

    def _quantiles(self, head_params, features, embedding):
        """``[S, n, N, M]`` from features ``[S, n, H]`` and an embedding ``[S, r, N, H]`` (r = 1 or n)."""
        weight, bias = head_params  # [S, M, H], [S, M]
        S, n, H = features.shape
        M = weight.shape[1]
        if embedding.shape[1] == 1 and n > 1:
            folded = (features.unsqueeze(-2) * weight.unsqueeze(1)).reshape(S, n * M, H)  # [S, n*M, H]
            z = torch.bmm(folded, embedding[:, 0].transpose(-1, -2))  # [S, n*M, N]
            z = z.view(S, n, M, -1).transpose(-1, -2)
        else:
            folded = features.unsqueeze(-1) * weight.transpose(-1, -2).unsqueeze(1)  # [S, n, H, M]
            z = embedding @ folded
        return z + bias.view(S, 1, 1, M)

    def _floor(self, z):
        return z if self.quantile_floor is None else z.clamp_min(self.quantile_floor)

    def _draw(self, noise, kind, rows, num, like):
        S = self.num_runs
        shape = (S, 1 if self.share_fractions else rows, num)
        u = noise(kind, shape, like)
        if self.fractions == "uniform":
            return u, None
        w = u + 0.1
        w = w / w.sum(-1, keepdim=True)
        right = w.cumsum(-1)
        return (right if kind == "tail" else right - 0.5 * w), w

    # -- the losses ------------------------------------------------------------------------------
    def _batch(self, td):
        S = self.num_runs
        param = self.params[0]
        if isinstance(td, tuple):  # the entries of in_keys, each [S, B, ...]
            _check(len(td) == len(self.in_keys) and td[0].shape[0] == S,
                   f"expected the {len(self.in_keys)} entries {self.in_keys}, each [S={S}, B, ...].")
            return tuple((x.to(param.device, param.dtype) if x.is_floating_point() else x.to(param.device))
                         .reshape(S, x.shape[1], -1) for x in td)
        _check(td.batch_size[0] == S and td.batch_dims == 2,
               f"expected a batch [S={S}, B], got {tuple(td.batch_size)}.")

        def col(x):  # [S, B, d] where the parameters are (a CPU replay feeding a CUDA update is moved here)
            x = x.reshape(S, td.batch_size[1], -1)
            return x.to(param.device, param.dtype) if x.is_floating_point() else x.to(param.device)

        return tuple(col(td.get(key)) for key in self.in_keys)

    # -- hooks of a subclass's loss (SaGui's student: VectorizedDistillation) ------------------------
    def _extra_in_keys(self, first) -> list:
        """Batch entries read after the six of every run (given to the hooks below as ``extra``)."""
        return []

    def _reward(self, reward: torch.Tensor, extra: tuple) -> torch.Tensor:
        """The reward ``[S, n, 1]`` of the reward critics' target (``WCSACLoss._reward``)."""
        return reward

    def _target_entropy_weight(self, beta: torch.Tensor) -> torch.Tensor:
        """The entropy weight ``[S, 1, 1]`` of the critic target and the actor loss (``WCSACLoss``'s hook)."""
        return beta

    def _row_weights(self, extra: tuple) -> tuple[torch.Tensor | None, torch.Tensor | None]:
        """Per-row weights ``[S, n]`` of the actor rows and of the critic rows (``sample_weight``), or None."""
        return None, None

    def _extra_stats(self, out: dict, extra: tuple) -> None:
        """Add the subclass's statistics ``[S]`` to ``out``."""

    def forward(self, td, noise: Noise | None = None) -> dict:
        """Per-run losses ``[S]`` (``loss_*`` of ``WCSACLoss``) and statistics, on a ``[S, B]`` batch (a TensorDict,
        or the tuple of the :attr:`in_keys` entries)."""
        noise = noise or self._noise
        obs, act, next_obs, reward, term, cost, *extra = self._batch(td)
        S, n = obs.shape[:2]
        beta_raw = self.entropy_weight  # [S]
        beta = self._target_entropy_weight(beta_raw.detach().view(S, 1, 1))
        omega = self.safety_weight.detach()  # [S, M]
        not_done = (~term.bool()).to(obs.dtype)
        a_dim = act.shape[-1]
        actor_weight, critic_weight = self._row_weights(extra)
        with torch.no_grad():
            next_action, next_log_prob = self._actor_sample(next_obs, noise("next_action", (S, n, a_dim), obs))
            next_q = self._q(self.target_q_params, self._q_inputs(next_obs, next_action)).min(1).values
            target = self._reward(reward, extra) + self.gamma * not_done * (next_q - beta * next_log_prob)
        q = self._q(self._plist(self._q_slots), self._q_inputs(obs, act))  # [S, E, n, 1]
        error = q - target.unsqueeze(1)
        qvalue_rows = self.distance(error).sum(1).reshape(S, n)
        action, log_prob = self._actor_sample(obs, noise("action", (S, n, a_dim), obs))
        cost_rows, risk_buffer, risk_pi, stats = self._cost_terms(
            obs, act, next_obs, next_action, cost, not_done, action, noise, critic_weight)
        if critic_weight is not None:
            qvalue_rows, cost_rows = qvalue_rows * critic_weight, cost_rows * critic_weight
        q_pi = self._q(self._plist(self._q_slots, detach=True), self._q_inputs(obs, action)).min(1).values
        with torch.no_grad():  # eq 3.14 at the buffer's or the policy's actions (WCSACLoss.safety_actions)
            slack_rows = self.cost_limit.unsqueeze(1) - (risk_buffer if self.safety_actions == "buffer" else risk_pi)
            slack = slack_rows.mean(1)
            damping = self.damping_scale.view(S, 1) * slack
        penalty = ((omega - damping).unsqueeze(1) * risk_pi).sum(-1, keepdim=True)
        actor_rows = beta * log_prob - q_pi + penalty
        entropy_rows = -(beta_raw.view(S, 1, 1) * (log_prob.detach() + self.target_entropy.view(S, 1, 1)))
        safety_rows = (self.safety_weight.unsqueeze(1) * slack_rows).sum(-1)
        actor_rows = actor_rows.reshape(S, n)
        if actor_weight is not None:
            actor_rows = actor_rows * actor_weight
        out = {
            "loss_actor": actor_rows.mean(1),
            "loss_qvalue": qvalue_rows.mean(1),
            "loss_cost": cost_rows.mean(1),
            "loss_entropy": entropy_rows.reshape(S, n).mean(1),
            "loss_safety": safety_rows.mean(1),
            "entropy_weight": beta_raw.detach(),
            "safety_weight": omega.mean(-1),
            "risk": risk_buffer.mean((1, 2)).detach(),
            "cost_limit": self.cost_limit.mean(-1),
            "entropy": -log_prob.detach().mean((1, 2)),
            "reward_value": q.detach().mean((1, 2, 3)),
        }
        out.update(stats)
        out.update(self._extra_losses(obs, extra))
        self._extra_stats(out, extra)
        return out

    def _extra_losses(self, obs: torch.Tensor, extra: tuple) -> dict:
        """Extra per-run losses ``{"loss_<name>": [S]}`` (``WCSACLoss._extra_losses``, batch means)."""
        return {}

    def _cost_mean(self, obs: torch.Tensor, action: torch.Tensor) -> torch.Tensor:
        r"""The cost critics' risk-neutral value :math:`\Gamma(s, a, 1)` ``[S, n, M]`` at ``action`` (expected and
        Gaussian critics: their mean), with gradients to the critics' parameters."""
        _check(self.critic_kind in ("expected", "gaussian"), "the cost mean at given actions needs an expected or "
                                                              "Gaussian cost critic.")
        value = self._c_fn(self._plist(self._c_slots), obs, action)
        return value if self.critic_kind == "expected" else value[0]

    def _cost_terms(self, obs, act, next_obs, next_action, cost, not_done, action, noise, weight=None):
        """The cost critic's rows ``[S, n]`` (unweighted), the risks at the buffer and policy actions and its
        statistics (the Gaussian critic's two error terms weighted by ``weight`` as ``WCSACLoss`` weights them)."""
        S, n = obs.shape[:2]
        p = self._plist(self._c_slots)
        pt = self.target_c_params
        g = self.c_gamma
        if self.critic_kind == "expected":
            qc = self._c_fn(p, obs, act)
            with torch.no_grad():
                target = cost + g * not_done * self._c_fn(pt, next_obs, next_action)
            rows = 0.5 * (qc - target).pow(2)
            rows = rows.squeeze(-1) if rows.shape[-1] == 1 else rows.mean(-1)
            risk_pi = self._c_fn(self._plist(self._c_slots, True), obs, action)
            return rows, qc.detach(), risk_pi, {"cost_value": qc.detach().mean((1, 2)), "cost_target": target.mean((1, 2))}
        if self.critic_kind == "gaussian":
            mean, var = self._c_fn(p, obs, act)
            with torch.no_grad():
                next_mean, next_var = self._c_fn(pt, next_obs, next_action)
                target_mean = cost + g * not_done * next_mean
                bootstrap = 2.0 * g * cost * next_mean + g * g * (next_var + next_mean.pow(2))
                if self.mask_variance_target:
                    bootstrap = not_done * bootstrap
                target_var = (cost.pow(2) + bootstrap - mean.detach().pow(2)).clamp(self.var_min, self.var_max)

            def rmean(x):
                return x.squeeze(-1) if x.shape[-1] == 1 else x.mean(-1)

            loss_mean = rmean(0.5 * (mean - target_mean).pow(2))
            loss_var = rmean(0.5 * (var + target_var - 2.0 * (var * target_var).sqrt()))
            coef = self.cvar_coefficient.view(S, 1, 1)

            def cvar(m, v):
                return m + coef * v.clamp_min(1e-12).sqrt()

            pi_mean, pi_var = self._c_fn(self._plist(self._c_slots, True), obs, action)
            w = 1.0 if weight is None else weight
            stats = {"cost_mean_error": (loss_mean.detach() * w).mean(1),
                     "cost_variance_error": (loss_var.detach() * w).mean(1),
                     "cost_value": mean.detach().mean((1, 2)), "cost_variance": var.detach().mean((1, 2)),
                     "cost_target": target_mean.mean((1, 2))}
            return loss_mean + loss_var, cvar(mean.detach(), var.detach()), cvar(pi_mean, pi_var), stats
        # IQN (eq 4.1-4.4)
        trunk, emb, head = self._iqn_groups(p)
        t_trunk, t_emb, t_head = self._iqn_groups(pt)
        features = self._trunk_fn(trunk, torch.cat([obs, act], -1))  # [S, n, H]
        tau, _ = self._draw(noise, "online", n, self.num_quantiles, features)
        tau_next, target_weight = self._draw(noise, "target", n, self.num_target_quantiles, features)
        z = self._quantiles(head, features, self._embed(emb, tau))  # [S, n, N, M]
        with torch.no_grad():
            next_features = self._trunk_fn(t_trunk, torch.cat([next_obs, next_action], -1))
            next_z = self._floor(self._quantiles(t_head, next_features, self._embed(t_emb, tau_next)))
            target = cost.unsqueeze(-2) + g * not_done.unsqueeze(-2) * next_z  # [S, n, N', M]
        rows = self._quantile_loss(z, target, tau, target_weight).sum(-1)  # [S, n]
        stats = {"cost_value": z.detach().mean((1, 2, 3)), "cost_target": target.mean((1, 2, 3))}
        d_trunk, d_emb, d_head = ([t.detach() for t in grp] for grp in (trunk, emb, head))
        tau_tail, w = self._draw(noise, "tail", n, self.num_cvar_quantiles, features)
        tau_tail = (1.0 - self.alpha.view(S, 1, 1)) + self.alpha.view(S, 1, 1) * tau_tail
        w = torch.full_like(tau_tail, 1.0 / self.num_cvar_quantiles) if w is None else w
        w = w.unsqueeze(-1)
        with torch.no_grad():
            embedding = self._embed(d_emb, tau_tail)
            risk_buffer = (w * self._floor(self._quantiles(d_head, features.detach(), embedding))).sum(-2)
        pi_features = self._trunk_fn(d_trunk, torch.cat([obs, action], -1))
        risk_pi = (w * self._floor(self._quantiles(d_head, pi_features, embedding))).sum(-2)
        return rows, risk_buffer, risk_pi, stats

    # eq 4.3 over [S, n, N, N', M]: the single-run code (it reads only kappa, fractions and the quantile counts,
    # set above from the runs' critic, and broadcasts over any leading dimensions)
    _quantile_loss = QuantileCostLoss._quantile_loss

    # -- one step --------------------------------------------------------------------------------
    def update(self, td, noise: Noise | None = None) -> dict:
        """One gradient step of every run (losses, backward, Adam, Polyak); returns the detached outputs ``[S]``."""
        out = self(td, noise)
        total = sum(v.sum() for k, v in out.items() if k.startswith("loss_"))  # LOSS_KEYS and a subclass's
        self.optimizer.zero_grad(set_to_none=True)
        total.backward()
        self.optimizer.step()
        self.soft_update()
        return {k: v.detach() for k, v in out.items()}

    @torch.no_grad()
    def soft_update(self) -> None:
        """Polyak averaging of the target networks (``FusedSoftUpdate``: ``lerp(target, online, tau)``)."""
        targets = self.target_q_params + self.target_c_params
        sources = [self.params[k] for k in self._q_slots] + [self.params[k] for k in self._c_slots]
        torch._foreach_lerp_(targets, [s.detach() for s in sources], self.tau)

    # -- the per-run modules -------------------------------------------------------------------
    @torch.no_grad()
    def write_back(self, optimizers: Sequence[torch.optim.Optimizer] | None = None) -> None:
        """Copy run ``s``'s slice of every stacked tensor into ``losses[s]`` (and its Adam state into ``optimizers[s]``)."""
        for s, loss in enumerate(self.losses):
            for k, p in enumerate(self._run_params[s]):
                p.copy_(self.params[k][s])
            for path, t in zip(self._q_paths, self.target_q_params):
                loss.target_qvalue_network_params.get(path).copy_(t[s])
            for path, t in zip(self._c_paths, self.target_c_params):
                loss.cost_critic.target_cost_network_params.get(path).copy_(t[s])
            for name in ("raw_entropy_weight", "raw_safety_weight"):
                if getattr(self, f"_{name}_slot") is None:
                    getattr(loss, name).copy_(getattr(self, f"_{name}")[s])
            if optimizers is not None:
                optimizers[s].load_state_dict(self.run_optimizer_state(s, optimizers[s]))

    @torch.no_grad()
    def write_actors(self) -> None:
        """Copy only the actors' parameters into the per-run modules (what collection needs)."""
        for s in range(self.num_runs):
            for k in self._actor_slots:
                self._run_params[s][k].copy_(self.params[k][s])

    def run_optimizer_state(self, s: int, optimizer: torch.optim.Optimizer) -> dict:
        """Run ``s``'s Adam state as the ``state_dict`` of its own optimizer (``build_optimizer(losses[s])``)."""
        full = self.optimizer.state_dict()
        mine = optimizer.state_dict()
        state = {}
        for k, entry in full["state"].items():
            state[k] = {name: (v[s].clone() if name in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq") else v.clone())
                        for name, v in entry.items()}
        return {"state": state, "param_groups": mine["param_groups"]}

    @torch.no_grad()
    def load_runs(self, optimizers: Sequence[torch.optim.Optimizer] | None = None) -> None:
        """The inverse of :meth:`write_back`: stack the per-run modules' (and optimizers') current state."""
        S = self.num_runs
        for k, p in enumerate(self.params):
            p.copy_(torch.stack([self._run_params[s][k].detach() for s in range(S)]))
        for path, t in zip(self._q_paths, self.target_q_params):
            t.copy_(torch.stack([loss.target_qvalue_network_params.get(path) for loss in self.losses]))
        for path, t in zip(self._c_paths, self.target_c_params):
            t.copy_(torch.stack([loss.cost_critic.target_cost_network_params.get(path) for loss in self.losses]))
        for name in ("raw_entropy_weight", "raw_safety_weight"):
            if getattr(self, f"_{name}_slot") is None:
                getattr(self, f"_{name}").copy_(torch.stack([getattr(loss, name) for loss in self.losses]))
        if optimizers is None:
            return
        states = [o.state_dict() for o in optimizers]
        full = self.optimizer.state_dict()
        if not states[0]["state"]:
            full["state"] = {}
        else:
            steps = {float(st["state"][k]["step"]) for st in states for k in st["state"]}
            _check(len(steps) == 1, f"the runs' optimizers have taken different numbers of steps {sorted(steps)}.")
            full["state"] = {}
            for k, entry in states[0]["state"].items():
                full["state"][k] = {name: (v.clone() if name == "step" else torch.stack([st["state"][k][name]
                                                                                        for st in states]))
                                    for name, v in entry.items()}
        self.optimizer.load_state_dict(full)
