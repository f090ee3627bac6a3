r"""Tensor-level forwards of TensorDict modules with external parameters (a speed path for losses).

A loss that holds its networks' parameters in :class:`~tensordict.TensorDict` s (as
``LossModule.convert_to_functional`` does) normally runs a network with
``params.to_module(net)`` and a TensorDict in and out. For small MLPs on a CPU that
bookkeeping costs as much as the maths. :func:`functional_network` compiles the common
structures (``Linear``, parameter-free modules, ``nn.Sequential`` / torchrl ``MLP``,
input concatenation) into a plain function ``fn(param_list, *tensors)``; parameters are
looked up once per call from the TensorDict by their recorded paths.

Parameters with one leading ensemble dimension (``[E, out, in]`` weights, as
``convert_to_functional(..., expand_dim=E)`` makes) run all members at once with batched
matrix products; the output then has a leading ``E`` dimension.

Anything not recognised returns ``None``: the caller keeps the generic TensorDict path. Modules
are recognised by their exact class (a subclass may override ``forward``), so a user's network
never silently gets a different computation: ``nn.Linear``, ``nn.Sequential``, torchrl's ``MLP``
with an integer ``out_features``, parameter- and buffer-free modules (called as they are), and
modules that describe themselves through a ``compile_functional(prefix)`` hook (the library's own).

Why hand-written rather than ``torch.func``: it is faster here. The twin 2×256 reward critics at
batch 256 (forward + backward, one CPU thread) take 2.9 ms with one ``baddbmm`` per layer and
3.3 ms with ``vmap(functional_call)`` over ``stack_module_state`` (measured side by side, 7 x 50
calls, medians); for the small networks of the tests the per-call overhead of ``vmap`` weighs
more still. ``benchmarks/update_speed.py`` holds the fast path to >= 0.9x a hand-written
PyTorch update. The generic path of every loss is the
torchrl one (``params.to_module`` / ``_vmap_func``) and the tests check both give the same numbers.
"""

from __future__ import annotations

import inspect
import math
from typing import Callable, Sequence

import torch
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator

Fn = Callable[..., torch.Tensor]
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_LOG_2 = math.log(2.0)


def ensemble_linear(x: torch.Tensor, weight: torch.Tensor, bias: torch.Tensor | None) -> torch.Tensor:
    """``x @ weight.T + bias``; a 3-d ``weight`` ``[E, out, in]`` maps ``x`` ``[B, in]`` or ``[E, B, in]`` to ``[E, B, out]``."""
    if weight.ndim == 2:
        return nn.functional.linear(x, weight, bias)
    if x.ndim == 2:
        x = x.unsqueeze(0)
    if bias is None:
        return torch.matmul(x, weight.transpose(-1, -2))
    return torch.baddbmm(bias.unsqueeze(-2), x.expand(weight.shape[0], *x.shape[-2:]), weight.transpose(-1, -2))


def gather_params(params, paths, cache: dict) -> list[torch.Tensor]:
    """The tensors of ``params`` at ``paths``, remembered per ``params`` object.

    A TensorDict lookup costs microseconds; the list is rebuilt only when the first
    entry is no longer the remembered tensor (e.g. after the loss was moved to a device).
    """
    key = id(params)
    hit = cache.get(key)
    if hit is not None and hit[0] is params and params.get(paths[0]) is hit[1][0]:
        return hit[1]
    plist = [params.get(path) for path in paths]
    cache[key] = (params, plist)
    return plist


def _compile(module: nn.Module, prefix: tuple) -> tuple[Fn, list[tuple]] | None:
    """Return ``(fn(params, *inputs), paths)`` for ``module`` or ``None`` if not recognised.

    ``params`` is the list of tensors at ``paths`` (in order); ``fn`` reads its slice.
    """
    if type(module) is nn.Linear:
        has_bias = module.bias is not None
        paths = [prefix + ("weight",)] + ([prefix + ("bias",)] if has_bias else [])

        def linear(params, x):
            return ensemble_linear(x, params[0], params[1] if has_bias else None)

        return linear, paths
    if type(module) is MLP and not isinstance(module.out_features, int):
        return None  # MLP reshapes its output to a tuple out_features
    if type(module) in (nn.Sequential, MLP):
        parts = []
        paths: list[tuple] = []
        for name, child in module.named_children():
            compiled = _compile(child, prefix + (name,))
            if compiled is None:
                return None
            fn, child_paths = compiled
            parts.append((fn, len(paths), len(paths) + len(child_paths)))
            paths.extend(child_paths)
        concat = isinstance(module, MLP)

        def sequential(params, *inputs):
            if concat and len(inputs) > 1:
                inputs = (torch.cat(inputs, -1),)
            out = inputs
            for fn, lo, hi in parts:
                out = fn(params[lo:hi], *out)
                if not isinstance(out, tuple):
                    out = (out,)
            return out[0] if len(out) == 1 else out

        return sequential, paths
    compile_hook = getattr(type(module), "compile_functional", None)
    if compile_hook is not None and type(module).__module__.startswith("torchrl_safe."):
        compile_hook = module.compile_functional
        return compile_hook(prefix)
    activation = _ACTIVATIONS.get(type(module))
    if activation is not None and not getattr(module, "inplace", False):
        return (lambda params, x: activation(x)), []
    if next(iter(module.parameters(recurse=True)), None) is None and next(iter(module.buffers()), None) is None:
        return (lambda params, *inputs: module(*inputs)), []
    return None


# Parameter-free activations by exact class, called as their tensor functions: the same numbers without
# ``nn.Module.__call__`` (about 2 us a call on this CPU, eight calls per layer stack and update).
_ACTIVATIONS = {nn.ReLU: torch.relu, nn.Tanh: torch.tanh, nn.Sigmoid: torch.sigmoid}


class FunctionalNetwork:
    """A compiled tensor-level forward of a ``TensorDictModule`` over an external parameter TensorDict.

    Call ``net.params(td_params)`` to get the parameter list, then ``net(param_list, *inputs)``
    with the module's ``in_keys`` as positional tensors.
    """

    def __init__(self, fn: Fn, paths: Sequence[tuple], in_keys, out_keys):
        self.fn = fn
        self.paths = list(paths)
        self.in_keys = list(in_keys)
        self.out_keys = list(out_keys)
        self._cache: dict = {}

    def params(self, params, detach: bool = False) -> list[torch.Tensor]:
        plist = gather_params(params, self.paths, self._cache) if self.paths else []
        if detach:
            plist = [p.detach() for p in plist]
        return plist

    def __call__(self, plist, *inputs):
        if plist and plist[0].ndim == 3 and inputs[0].ndim != 2:
            # an ensemble ([E, out, in] weights) over inputs shared by its members: run them as rows
            # [n, in] so that a leading batch dimension is never read as the ensemble dimension
            lead = inputs[0].shape[:-1]
            out = self.fn(plist, *[x.reshape(-1, x.shape[-1]) for x in inputs])
            if isinstance(out, tuple):
                return tuple(o.reshape(o.shape[0], *lead, o.shape[-1]) for o in out)
            return out.reshape(out.shape[0], *lead, out.shape[-1])
        return self.fn(plist, *inputs)


_PLAIN_TD_MODULES = (TensorDictModule, ValueOperator)


def functional_network(td_module: nn.Module) -> FunctionalNetwork | None:
    """Compile a ``TensorDictModule`` (e.g. a ``ValueOperator`` over an ``MLP``); ``None`` if unsupported."""
    inner = getattr(td_module, "module", None)
    if type(td_module) not in _PLAIN_TD_MODULES or inner is None or getattr(td_module, "_kwargs", None) is not None:
        return None
    compiled = _compile(inner, ("module",))
    if compiled is None:
        return None
    return FunctionalNetwork(compiled[0], compiled[1], td_module.in_keys, td_module.out_keys)


def tanh_normal_rsample(loc: torch.Tensor, scale: torch.Tensor, low: torch.Tensor, high: torch.Tensor):
    r"""Reparameterised sample and log-density of torchrl's ``TanhNormal(loc, scale, low, high, tanh_loc=False)``.

    :math:`u = \mu + \sigma\epsilon`, :math:`a = m + h\tanh u` with :math:`m = (high+low)/2`,
    :math:`h = (high-low)/2`, and

    .. math:: \log p(a) = \log\mathcal N(u; \mu, \sigma) - 2(\log 2 - u - \mathrm{softplus}(-2u)) - \log h

    summed over the action dimension (the change of variables through tanh and the rescale).
    Returns ``(action, log_prob)`` with ``log_prob`` shaped ``[*B, 1]``.
    """
    half = (high - low) / 2
    return _tanh_normal_rsample(loc, scale, half, (high + low) / 2, half.log().sum() + _HALF_LOG_2PI * loc.shape[-1])


def _tanh_normal_rsample(loc, scale, half, mid, log_const):
    """:func:`tanh_normal_rsample` given ``half = (high-low)/2``, ``mid = (high+low)/2`` and
    ``log_const = sum(log half) + D log sqrt(2 pi)`` (constants a compiled actor computes once)."""
    eps = torch.randn_like(loc)
    u = loc + scale * eps
    action = torch.tanh(u) * half + mid
    log_prob = -(0.5 * eps.pow(2) + scale.log() + 2.0 * (_LOG_2 - u - nn.functional.softplus(-2.0 * u))).sum(
        -1, keepdim=True) - log_const
    return action, log_prob


class FunctionalTanhNormalActor:
    """Tensor-level ``(action, log_prob)`` sampler of a :func:`~torchrl_safe.modules.build_tanh_normal_actor` actor."""

    def __init__(self, net: FunctionalNetwork, low: torch.Tensor, high: torch.Tensor, in_key):
        self.net = net
        self.low = low
        self.high = high
        self.in_key = in_key
        self.paths = net.paths
        self._consts: dict = {}  # (dtype, device, action dim) -> the bounds' constants of the log-density

    def params(self, params, detach: bool = False):
        return self.net.params(params, detach)

    def __call__(self, plist, observation: torch.Tensor):
        loc, scale = self.net(plist, observation)
        key = (loc.dtype, loc.device, loc.shape[-1])
        consts = self._consts.get(key)
        if consts is None:
            low, high = self.low.to(loc), self.high.to(loc)
            half = ((high - low) / 2).expand(loc.shape[-1:])
            consts = (half, ((high + low) / 2).expand(loc.shape[-1:]), half.log().sum() + _HALF_LOG_2PI * loc.shape[-1])
            self._consts[key] = consts
        return _tanh_normal_rsample(loc, scale, *consts)


def _default(cls, name):
    return inspect.signature(cls.__init__).parameters[name].default


def functional_tanh_normal_actor(actor: nn.Module) -> FunctionalTanhNormalActor | None:
    """Compile a ``ProbabilisticActor`` = (``TensorDictModule`` writing loc/scale, ``TanhNormal``); else ``None``.

    Recognised: ``TanhNormal`` with ``tanh_loc`` off (torchrl's default, read from its signature) and
    only ``low``/``high``/``tanh_loc``/``upscale`` given (``upscale`` is unused without ``tanh_loc``),
    over a plain ``TensorDictModule`` reading one entry. The sample is the distribution's ``rsample``
    and the log-density is computed from the pre-tanh value, which is exact where torchrl's
    ``log_prob(action)`` inverts the (float-saturated) tanh: the two agree except for actions
    within float32 rounding of the bounds.
    """
    if type(actor) is not ProbabilisticActor or len(actor.module) != 2:
        return None
    head, prob = actor.module[0], actor.module[1]
    if getattr(prob, "distribution_class", None) is not TanhNormal or type(head) is not TensorDictModule:
        return None
    kwargs = dict(getattr(prob, "distribution_kwargs", {}))
    if kwargs.pop("tanh_loc", _default(TanhNormal, "tanh_loc")) or set(kwargs) - {"low", "high", "upscale"}:
        return None
    if list(getattr(prob, "dist_keys", ["loc", "scale"])) != ["loc", "scale"]:
        return None
    if list(head.out_keys) != list(prob.in_keys) or len(head.in_keys) != 1 or head._kwargs is not None:
        return None
    compiled = _compile(head.module, ("module", "0", "module"))
    if compiled is None:
        return None
    net = FunctionalNetwork(compiled[0], compiled[1], head.in_keys, head.out_keys)
    low = torch.as_tensor(kwargs.get("low", -1.0), dtype=torch.float32)
    high = torch.as_tensor(kwargs.get("high", 1.0), dtype=torch.float32)
    return FunctionalTanhNormalActor(net, low, high, head.in_keys[0])
