"""Stop training at the first non-finite loss, gradient or weight.

A NaN that enters an update spreads to every weight within a few steps, and the run would
otherwise train on to the end and write an evaluation that looks valid (a NaN policy is
deterministic garbage, its costs are often 0). :class:`FiniteGuard` checks

* every update: the summed loss (one fused ``torch.isfinite`` over the scalar that already
  exists; a NaN or inf in any term reaches the sum) and the gradients (one
  ``torch._foreach_norm`` over all of them, summed, then one ``isfinite``);
* before every checkpoint and at the end of training: every parameter and floating buffer of
  the trained module (so the last checkpoint is always a good one), except buffers that were
  already non-finite when the guard was built (sentinels such as an unresolved ``target_entropy``);

and on failure finds the culprit (the loss terms, or the named parameters) and raises
:class:`NonFiniteError` naming the frame and update step, the culprit and the last good
checkpoint.

Cost, measured with ``benchmarks/guard_overhead.py`` on the Spy game's sizes (SAC-Lag, 2x16
networks, batch 256, 1 thread, torch 2.13, a 2-core CPU shared with other jobs):

* quiet machine: an update takes about 3.0 ms (expected-cost critic) or 4.9 ms (IQN); the loss
  check costs about 6 us and the gradient check about 38 us (expected) / 65 us (IQN), about
  1.5 % of an update together;
* loaded machine (load average 5 on 2 cores): 4.8-10 ms per update, loss check 12-17 us,
  gradient check 65-145 us (expected, IQN, Gaussian); the interleaved whole-update difference
  was +1.6 % to +6.8 %, within the run-to-run noise at that load.

On a GPU each check is one device-to-host sync per update (not measured: no GPU here).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Callable, Iterable

import torch


class NonFiniteError(RuntimeError):
    """Training produced a NaN or inf (loss, gradient or weight)."""


def _describe(value: torch.Tensor) -> str:
    value = value.detach()
    if value.numel() == 1:
        return f"{value.item()!r}"
    bad = (~torch.isfinite(value)).sum().item()
    return f"{bad} of {value.numel()} entries non-finite"


class FiniteGuard:
    """Checks for one trained module (the loss module, which holds every trained network).

    Args:
        module: the module whose parameters are trained.
        last_checkpoint: returns the path of the last checkpoint written (or None).
        check_grads: also check the gradients after every backward pass.
    """

    def __init__(self, module: torch.nn.Module, last_checkpoint: Callable[[], object] | None = None,
                 check_grads: bool = True):
        self.module = module
        self.last_checkpoint = last_checkpoint or (lambda: None)
        self.check_grads = check_grads
        self._params = [p for p in module.parameters() if p.requires_grad]
        # Buffers that are already NaN/inf before any training are sentinels, not blow-ups (e.g. the
        # losses' target_entropy="auto" before the first action is seen); training never writes them.
        self._sentinels = {n for n, b in module.named_buffers()
                           if b.is_floating_point() and not bool(torch.isfinite(b).all())}

    # -- messages ----------------------------------------------------------------------
    def _where(self, frames: int | None, step: int | None, label: str) -> str:
        parts = []
        if frames is not None:
            parts.append(f"frame {frames}")
        if step is not None:
            parts.append(f"{label} {step}")
        return ", ".join(parts) or "training"

    def _checkpoint_note(self) -> str:
        path = self.last_checkpoint()
        if path is not None and Path(path).exists():
            return f"The last good checkpoint is {path} (resume=true continues from it)."
        return "No checkpoint was written before it."

    def fail(self, what: str, frames: int | None = None, step: int | None = None, label: str = "update") -> None:
        raise NonFiniteError(
            f"Training stopped at {self._where(frames, step, label)}: {what}. {self._checkpoint_note()}"
        )

    # -- checks ------------------------------------------------------------------------
    def check_loss(self, total: torch.Tensor, losses, frames: int | None = None, step: int | None = None) -> None:
        """``total`` is the summed loss of ``losses`` (a mapping of loss terms)."""
        if bool(torch.isfinite(total.detach()).all()):
            return
        bad = [f"{k}={_describe(v)}" for k, v in losses.items()
               if isinstance(v, torch.Tensor) and v.is_floating_point() and not bool(torch.isfinite(v.detach()).all())]
        terms = ", ".join(bad) if bad else f"the summed loss={_describe(total)}"
        self.fail(f"non-finite loss ({terms})", frames, step)

    def check_gradients(self, frames: int | None = None, step: int | None = None) -> None:
        if not self.check_grads:
            return
        grads = [p.grad for p in self._params if p.grad is not None]
        if not grads:
            return
        if bool(torch.isfinite(torch.stack(torch._foreach_norm(grads)).sum())):
            return
        names = [n for n, p in self.module.named_parameters()
                 if p.grad is not None and not bool(torch.isfinite(p.grad).all())]
        if not names:  # the norms overflowed, the gradients are finite
            return
        self.fail(f"non-finite gradient of {_list(names)}", frames, step)

    def check_weights(self, frames: int | None = None, step: int | None = None, label: str = "update") -> None:
        bad = [n for n, t in _tensors(self.module)
               if n not in self._sentinels and not bool(torch.isfinite(t.detach()).all())]
        if bad:
            self.fail(f"non-finite weight {_list(bad)}", frames, step, label)


def check_values(values: dict, guard: FiniteGuard, frames: int | None = None, step: int | None = None,
                 label: str = "epoch") -> None:
    """Raise if any float in ``values`` (e.g. an epoch's metrics) is NaN or inf."""
    bad = [f"{k}={v!r}" for k, v in values.items() if isinstance(v, float) and not math.isfinite(v)]
    if bad:
        guard.fail(f"non-finite {', '.join(bad)}", frames, step, label)


def _tensors(module: torch.nn.Module) -> Iterable[tuple[str, torch.Tensor]]:
    for name, p in module.named_parameters():
        yield name, p
    for name, b in module.named_buffers():
        if b.is_floating_point():
            yield name, b


def _list(names: list[str], limit: int = 5) -> str:
    shown = ", ".join(names[:limit])
    return shown + (f" (and {len(names) - limit} more)" if len(names) > limit else "")


def exits_on_nonfinite(main: Callable) -> Callable:
    """Decorate a recipe's ``main`` (under ``@hydra.main``): a :class:`NonFiniteError` ends the process
    with its one-line message and exit status 1, before anything after training (policy, ``eval.json``)
    is written."""
    import functools

    @functools.wraps(main)
    def wrapper(*args, **kwargs):
        try:
            return main(*args, **kwargs)
        except NonFiniteError as err:
            raise SystemExit(f"Training failed: {err}") from None

    return wrapper
