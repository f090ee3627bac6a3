r"""Cost critics: the interface every safety critic implements, and the expected-cost critic.

A cost critic is a :class:`~torchrl.objectives.LossModule` that owns its network(s) and
target parameters and offers two things to an actor loss:

* ``terms(tensordict)`` -- its own temporal-difference loss per row (``"loss_cost"``, unreduced),
  given a flat batch of transitions in which the next action :math:`a' \sim \pi(\cdot|s')` has
  been written at ``("next", action_key)``; ``forward`` is the same loss reduced, on any batch;
* ``risk(tensordict, alpha)`` -- the risk measure :math:`\Gamma_\pi(s, a, \alpha)` of the
  cost-return at the batch's ``(s, a)``: the CVaR at level ``alpha`` (def 3.2), which is the
  expected cost :math:`Q^c_\pi(s, a)` at ``alpha = 1``.

Any critic with these two methods plugs into :class:`~torchrl_safe.objectives.WCSACLoss`
(eq 3.13-3.14): the expected critic gives SAC-Lag (eq 2.6-2.9), the Gaussian critic
WCSAC-GS (section 3.3) and the quantile critic WCSAC-IQN (section 4.2).

Costs are shaped ``[*B, M]`` for ``M`` constraints; so are the critic outputs and ``risk``.

An actor loss that needs the critic's per-row loss, :math:`\Gamma` at the buffer actions and
:math:`\Gamma` at the policy's actions calls :meth:`CostCriticLoss.terms_and_risks`, which
critics override to share work between the three (the default calls ``terms`` and ``risk``
twice); the actor loss then applies one reduction, one mask and one set of weights to every
loss. :meth:`CostCriticLoss.loss_and_risks` is the same with the critic's own reduction.

The torchrl conventions (shared with ``WCSACLoss``, and those of torchrl's ``SACLoss``):

* any leading batch shape: the batch is flattened to rows at entry, so ``[B, T]`` gives the
  result of the flattened ``[B*T]`` batch;
* ``("collector", "mask")`` (and ``"shifted_valid"``, see ``LossModule.loss_mask_key``): rows marked
  ``False`` are dropped *before* any network runs, so padding can hold any value;
* ``priority_weight`` (torchrl's key) weights each row as in ``SACLoss``:
  ``mean = sum(w l) / sum(w)``; ``sample_weight`` (importance ratios) multiplies the rows and
  keeps ``mean = sum(w l) / n`` (eq 5.8 as published);
* ``reduction="mean" | "sum" | "none"`` (``"none"`` keeps the input's batch shape, masked rows 0);
* the cost must be ``[*B, M]`` for a critic with ``M`` constraints (float32 ``[*B, 1]`` for one):
  any other shape is refused with a message naming the key and both shapes. A ``[*B]`` cost
  (torchrl's ``SafetyGymnasiumWrapper``) is refused on purpose, pointing to
  :class:`~torchrl_safe.transforms.SafetyGymnasiumCostAdapter`, which also fixes the dtype for
  the episode-cost transforms; any other dtype is cast to the critic's dtype.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModule, dispatch
from torchrl.objectives import LossModule

from torchrl_safe.conventions import COST_KEY
from torchrl_safe.modules.functional import functional_network
from torchrl_safe.objectives.lazy_keys import LazyInKeys

REDUCTIONS = ("mean", "sum", "none")
_ADAPTER = "torchrl_safe.transforms.SafetyGymnasiumCostAdapter"


def check_reduction(reduction: str | None) -> str:
    reduction = "mean" if reduction is None else reduction
    if reduction not in REDUCTIONS:
        raise ValueError(f"reduction={reduction!r} is not allowed; allowed: {', '.join(REDUCTIONS)}.")
    return reduction


def row_mean(x: torch.Tensor) -> torch.Tensor:
    """Mean over the last (constraint) dimension; a view when there is one constraint."""
    return x.squeeze(-1) if x.shape[-1] == 1 else x.mean(-1)


def _key_name(key) -> str:
    return repr(key if isinstance(key, str) else tuple(key))


def require(tensordict: TensorDictBase, key, owner: str, hint: str = "") -> torch.Tensor:
    """``tensordict.get(key)`` or a ``KeyError`` naming the key, the loss and what is there."""
    value = tensordict.get(key, None)
    if value is None:
        present = sorted(str(k) for k in tensordict.keys(True, True))
        raise KeyError(
            f"{owner}: the batch has no entry {_key_name(key)}{hint}. It holds {present}; rename the loss's keys "
            f"with loss.set_keys(...) or build the networks with matching in_keys."
        )
    return value


def per_row(value: torch.Tensor, rows: int, key, owner: str) -> torch.Tensor:
    """A ``[n]`` or ``[n, 1]`` per-row entry (flag, weight, reward) as ``[n, 1]``."""
    if value.shape == (rows,):
        return value.unsqueeze(-1)
    if value.shape != (rows, 1):
        raise ValueError(
            f"{owner}: {_key_name(key)} has shape {tuple(value.shape)} for a batch flattened to {rows} rows; "
            f"expected [*B, 1] (or [*B])."
        )
    return value


class RowBatch:
    """A batch flattened to ``[n]`` valid rows, and how to put per-row results back.

    ``td`` holds only the rows the validity masks keep; ``scatter`` maps a per-row tensor to the input's
    batch shape (dropped rows 0), ``reduce`` applies the loss's reduction with the row weights.
    """

    __slots__ = ("td", "batch_size", "mask", "rows", "sample_weight", "priority_weight")

    def __init__(self, td, batch_size, mask, sample_weight=None, priority_weight=None):
        self.td, self.batch_size, self.mask = td, batch_size, mask
        self.rows = td.batch_size[0]
        self.sample_weight, self.priority_weight = sample_weight, priority_weight

    def scatter(self, per: torch.Tensor) -> torch.Tensor:
        if self.mask is None:
            return per.reshape(self.batch_size)
        full = per.new_zeros(self.mask.shape)
        full[self.mask] = per
        return full.reshape(self.batch_size)

    def reduce(self, per: torch.Tensor, reduction: str, w: torch.Tensor | None = None) -> torch.Tensor:
        """Reduce per-row losses ``[n]``: ``w`` (a sample weight) multiplies, ``priority_weight`` as in torchrl."""
        if w is not None:
            per = per * w
        pw = self.priority_weight
        if reduction == "none":
            return self.scatter(per if pw is None else per * pw)
        if pw is not None:
            total = (per * pw).sum()
            return total if reduction == "sum" else total / pw.sum()
        if reduction == "sum":
            return per.sum()
        return per.mean() if self.rows else per.sum()


def flatten_rows(loss: LossModule, tensordict: TensorDictBase, owner: str) -> RowBatch:
    """Flatten ``tensordict`` to rows, drop the rows its validity masks exclude, read the row weights."""
    batch_size = tensordict.batch_size
    td = tensordict if tensordict.batch_dims == 1 else tensordict.reshape(-1)
    rows = td.batch_size[0]
    mask = None
    for key in loss._loss_mask_keys():
        m = td.get(key, None)
        if m is None:
            continue
        if m.numel() != rows:
            raise ValueError(
                f"{owner}: the mask {_key_name(key)} has shape {tuple(m.shape)}; expected [*B] or [*B, 1] "
                f"for the batch {tuple(batch_size)}."
            )
        m = m.reshape(rows).bool()
        mask = m if mask is None else mask & m
    if mask is not None and bool(mask.all()):
        mask = None
    if mask is not None:
        td = td[mask]
    keys = loss.tensor_keys
    n = td.batch_size[0]
    weights = []
    for name, enabled in (("sample_weight", True), ("priority_weight", loss.use_prioritized_weights in (True, "auto"))):
        key = getattr(keys, name, None)
        w = td.get(key, None) if (key is not None and enabled) else None
        if w is not None:
            if w.numel() != n:
                raise ValueError(
                    f"{owner}: {name} {_key_name(key)} has shape {tuple(w.shape)}; expected [*B] or [*B, 1] "
                    f"for the batch {tuple(batch_size)}."
                )
            w = w.reshape(n)
        weights.append(w)
    return RowBatch(td, batch_size, mask, *weights)


class CostCriticLoss(LazyInKeys, LossModule):
    """Base class of safety critics (see the module docstring for the contract).

    Subclasses implement :meth:`terms` (per-row losses and statistics) and :meth:`risk`, and
    should use :meth:`_not_done` and :meth:`_cost` for the shared conventions and input checks.

    Args:
        gamma: the discount factor of the cost-return.
        reduction: ``"mean"``, ``"sum"`` or ``"none"`` for a standalone ``forward`` (inside
            ``WCSACLoss`` the actor loss's reduction applies).
    """

    @dataclass
    class _AcceptedKeys:
        """Tensordict keys a cost critic reads.

        Attributes:
            action: the action entry (``"action"``); the next action is read at
                ``("next", action)``. The network must read this key.
            cost: the per-step cost (``"cost"``), read at ``("next", cost)``, ``[*B, M]``.
            terminated: the termination flag, read at ``("next", terminated)``; truncated
                transitions bootstrap.
            done: accepted for ``SACLoss`` compatibility and listed in ``in_keys``; not read
                (``terminated`` decides bootstrapping).
            sample_weight: an optional per-sample weight ``[*B, 1]`` (e.g. importance
                ratios); absent means 1.
            priority_weight: torchrl's prioritized-replay weight ``[*B]`` (absent means 1).
        """

        action: str = "action"
        cost: str = COST_KEY
        terminated: str = "terminated"
        done: str = "done"
        sample_weight: str = "sample_weight"
        priority_weight: str = "priority_weight"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    cost_network: TensorDictModule

    def __init__(self, gamma: float = 0.99, reduction: str | None = None):
        super().__init__()
        if not 0.0 < gamma <= 1.0:
            raise ValueError(f"gamma={gamma} is not allowed: it must lie in (0, 1].")
        self.gamma = float(gamma)
        self.reduction = check_reduction(reduction)
        self._in_keys = None

    # -- contract --------------------------------------------------------------------
    num_constraints: int | None = None
    """``M`` when it can be read from the network (the library's builders), else ``None``."""
    stat_keys: tuple = ("cost_value", "cost_target")
    """The statistics (beside ``loss_cost``) the critic adds to an actor loss's output."""

    def risk(self, tensordict: TensorDictBase, alpha: float, detach_params: bool = False) -> torch.Tensor:
        r"""Return :math:`\Gamma(s, a, \alpha)`, shaped like the cost, at the batch's ``(s, a)``.

        With ``detach_params=True`` no gradient reaches the critic's parameters (the
        actor loss uses this), while gradients still flow through the action.
        """
        raise NotImplementedError

    def terms(self, tensordict: TensorDictBase):
        """``(losses, stats)`` on a flat batch ``[n]`` whose ``("next", action)`` holds :math:`a'`.

        ``losses`` maps ``"loss_cost"`` (and any diagnostic of the same kind) to unweighted
        per-row tensors ``[n]``; ``stats`` maps names to scalar statistics.
        """
        raise NotImplementedError

    def terms_and_risks(self, tensordict: TensorDictBase, policy_action: torch.Tensor, alpha: float):
        """``(losses, stats, risk_buffer, risk_pi)`` on a flat batch ``[n]`` (see :meth:`terms`).

        ``risk_buffer`` ``[n, M]`` carries no graph; ``risk_pi`` carries gradients to ``policy_action``
        only. Critics override this to share work between the three.
        """
        losses, stats = self.terms(tensordict)
        with torch.no_grad():
            risk_buffer = self.risk(tensordict, alpha)
        return losses, stats, risk_buffer, self.risk(self._policy_td(tensordict, policy_action), alpha, True)

    @dispatch
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        rows = flatten_rows(self, tensordict, type(self).__name__)
        self._check_action_key()
        try:
            losses, stats = self.terms(rows.td)
        except Exception:
            self._check_network_keys(rows.td)  # a missing entry gets a KeyError naming it
            raise
        return self._output(rows, losses, stats, self.reduction)

    def _output(self, rows: RowBatch, losses: dict, stats: dict, reduction: str):
        out = {k: rows.reduce(v, reduction, rows.sample_weight) for k, v in losses.items()}
        if reduction == "none":
            return TensorDict(out, rows.batch_size)
        out.update(stats)
        return TensorDict(out, [])

    def loss_and_risks(self, tensordict: TensorDictBase, policy_action: torch.Tensor, alpha: float):
        """``(forward(td), risk(td, alpha), risk(td with policy_action, alpha, detach_params=True))`` on a 1-d batch."""
        rows = flatten_rows(self, tensordict, type(self).__name__)
        self._check_action_key()
        try:
            losses, stats, risk_buffer, risk_pi = self.terms_and_risks(rows.td, policy_action, alpha)
        except Exception:
            self._check_network_keys(rows.td)
            raise
        return self._output(rows, losses, stats, self.reduction), risk_buffer, risk_pi

    def _policy_td(self, tensordict: TensorDictBase, policy_action: torch.Tensor) -> TensorDictBase:
        pi_td = tensordict.copy()
        pi_td.set(self.tensor_keys.action, policy_action)
        return pi_td

    # -- keys --------------------------------------------------------------------------
    @property
    def network_in_keys(self) -> list:
        """The entries the critic's network reads (at the root and under ``"next"``)."""
        return list(self.cost_network.in_keys)

    def _set_in_keys(self):
        keys = self.tensor_keys
        net = [k for k in self.network_in_keys if k != keys.action]
        self._in_keys = list(
            dict.fromkeys(
                [keys.action, *net, *[("next", k) for k in net], ("next", keys.cost), ("next", keys.terminated),
                 ("next", keys.done), ("next", keys.action)]
            )
        )

    @property
    def out_keys(self):
        return ["loss_cost"] if self.reduction == "none" else ["loss_cost", *self.stat_keys]

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        self._in_keys = None
        self._action_key_checked = None

    _action_key_checked = None

    def _check_action_key(self) -> None:
        """The network must read the loss's action key (checked once per key setting)."""
        keys = self.tensor_keys
        if self._action_key_checked == keys.action:
            return
        if keys.action not in self.network_in_keys:
            raise ValueError(
                f"{type(self).__name__}: the loss's action key {keys.action!r} is not read by the cost network "
                f"(in_keys {self.network_in_keys}), so the policy's actions would never reach it; build the "
                f"network with that key or call set_keys(action=...)."
            )
        self._action_key_checked = keys.action

    def _check_network_keys(self, tensordict: TensorDictBase) -> None:
        """Every entry the network reads must be there (run when a forward fails, to name the missing one)."""
        owner = type(self).__name__
        self._check_action_key()
        for key in self.network_in_keys:
            if key in self._generated_keys():
                continue
            require(tensordict, key, owner)
            require(tensordict, ("next", key), owner, " (the next-state input of the cost network)")

    def _generated_keys(self) -> tuple:
        """Network inputs the critic writes itself (e.g. quantile fractions)."""
        return ()

    # -- shared helpers ----------------------------------------------------------------
    def _not_done(self, tensordict: TensorDictBase, like: torch.Tensor | None = None) -> torch.Tensor:
        key = ("next", self.tensor_keys.terminated)
        terminated = require(tensordict, key, type(self).__name__)
        terminated = per_row(terminated, tensordict.batch_size[0], key, type(self).__name__)
        return (~terminated.bool()).to(torch.float32 if like is None else like.dtype)

    def _cost(self, tensordict: TensorDictBase, like: torch.Tensor | None = None) -> torch.Tensor:
        """The cost ``[n, M]``, checked against the prediction ``like`` ``[n, M]`` (or ``[n, N, M]``)."""
        key = ("next", self.tensor_keys.cost)
        owner = type(self).__name__
        cost = require(tensordict, key, owner, " (the per-step cost)")
        if like is None:
            return cost
        rows, m = like.shape[0], like.shape[-1]
        if cost.shape != (rows, m):
            if cost.shape == (rows,):
                raise ValueError(
                    f"{owner}: the cost {_key_name(key)} has shape [*B] ({tuple(cost.shape)}, dtype {cost.dtype}), "
                    f"as torchrl's SafetyGymnasiumWrapper writes it; the losses read a reward-shaped cost "
                    f"[*B, {m}]. Append {_ADAPTER}() to the env (it reshapes and casts the cost to float32)."
                )
            raise ValueError(
                f"{owner}: the cost {_key_name(key)} has shape {tuple(cost.shape)} for a batch flattened to {rows} "
                f"rows, but the cost network predicts {m} constraint(s): expected [*B, {m}]."
            )
        return cost.to(like.dtype)


def _out_features(module) -> int | None:
    """The output width of the last ``Linear`` of a compiled (library-structured) network."""
    last = None
    for m in module.modules():
        if isinstance(m, torch.nn.Linear):
            last = m
    return None if last is None else int(last.out_features)


class ExpectedCostLoss(CostCriticLoss):
    r"""The expected-cost critic :math:`Q^c_\pi(s, a)` of SAC-Lag (eq 2.7).

    .. math::
        J_C = \mathbb{E}_{\mathcal D}\Big[\tfrac12 \big(Q^c(s_t, a_t)
              - (c_t + \gamma (1 - \text{term}_{t+1}) \bar Q^c(s_{t+1}, a_{t+1}))\big)^2\Big],
        \quad a_{t+1} \sim \pi(\cdot | s_{t+1})

    with :math:`\bar Q^c` the target network (averaged over the ``M`` constraints). Its risk
    measure ignores ``alpha``: :math:`\Gamma = Q^c` (the risk-neutral case, def 2.1).

    Args:
        cost_network: any module reading ``(observation, action)`` entries and writing
            ``value_key`` with one output per constraint (a plain MLP ``ValueOperator`` runs
            on the tensor-level fast path of :mod:`torchrl_safe.modules.functional`).
        gamma: the discount factor.
        value_key: the entry the network writes (``"cost_value"``).
        reduction: see :class:`CostCriticLoss`.
    """

    cost_network: TensorDictModule
    cost_network_params: TensorDict
    target_cost_network_params: TensorDict

    def __init__(self, cost_network: TensorDictModule, gamma: float = 0.99, value_key: str = "cost_value",
                 reduction: str | None = None):
        super().__init__(gamma=gamma, reduction=reduction)
        self.value_key = value_key
        self.convert_to_functional(cost_network, "cost_network", create_target_params=True)
        fn = functional_network(cost_network)
        self._fn = fn if fn is not None and list(fn.out_keys) == [value_key] else None
        if self._fn is not None:
            self.num_constraints = _out_features(cost_network)

    def _value(self, tensordict: TensorDictBase, params, detach: bool = False) -> torch.Tensor:
        fn = self._fn
        if fn is not None:
            return fn(fn.params(params, detach), *[tensordict.get(k) for k in fn.in_keys])
        if detach:
            params = params.detach()
        td = tensordict.select(*self.cost_network.in_keys, strict=False)
        with params.to_module(self.cost_network):
            return self.cost_network(td).get(self.value_key)

    def risk(self, tensordict, alpha: float = 1.0, detach_params: bool = False) -> torch.Tensor:
        return self._value(tensordict, self.cost_network_params, detach=detach_params)

    def _terms(self, tensordict: TensorDictBase):
        q = self._value(tensordict, self.cost_network_params)
        with torch.no_grad():
            next_q = self._value(tensordict.get("next"), self.target_cost_network_params)
            target = self._cost(tensordict, q) + self.gamma * self._not_done(tensordict, q) * next_q
        per = row_mean(0.5 * (q - target).pow(2))
        return {"loss_cost": per}, {"cost_value": q.detach().mean(), "cost_target": target.mean()}, q

    def terms(self, tensordict: TensorDictBase):
        return self._terms(tensordict)[:2]

    def terms_and_risks(self, tensordict: TensorDictBase, policy_action: torch.Tensor, alpha: float):
        losses, stats, q = self._terms(tensordict)
        risk_pi = self.risk(self._policy_td(tensordict, policy_action), alpha, detach_params=True)
        return losses, stats, q.detach(), risk_pi
