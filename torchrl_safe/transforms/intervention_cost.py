r"""The look-ahead switch's interventions as a cost for the student's learner (a departure from chapter 5).

With ``sampling=lookahead_switch`` the guide takes over *before* a proposal it judges unsafe is executed, so the
hazard is never entered and the student's cost critic sees (almost) no cost: :math:`Q^c \approx 0`, the safety
weight :math:`\omega` falls to 0 and with it the KL weight :math:`w = \omega` of eq 5.6, and :math:`\pi^\circ`
learns neither safety nor the guide (measured on ``sagui_static``, ``benchmarks/results/sagui_static.md``). The
text's control switch does not have this problem: it lets the student pay the first cost.

:class:`InterventionCost` adds ``weight`` to every cost of a stored transition whose proposal was judged unsafe
(``"intervened"``, written by :class:`~torchrl_safe.collectors.GuideStudentPolicy`):

.. math::
    c'_t = c_t + \kappa\, \mathbb 1[Q^c_\diamond(\Xi(s_t), a^\circ_t) > \text{threshold}],

so a proposal the guide had to block counts like ``weight`` steps of cost, and the student's constraint
:math:`Q^c \le \bar d` (eq 3.9) bounds the interventions together with the real costs. This is the guardian's
intervention cost of EGPO (Peng et al., 2022; the text's "expert-in-the-loop" baseline of section 5.4), applied to
SaGui's look-ahead switch. Only the learner's copy changes: the episode sums (``EpisodeCost``) and every reported
cost stay the env's.

Use it on collected batches before they enter a replay buffer: ``rb.extend(InterventionCost(1.0)(data))`` (the
input is not modified, the result shares all other tensors). It is not a replay-buffer transform: torchrl applies
those on ``sample`` as well, which would count an intervention again at every draw.
"""

from __future__ import annotations

import math

from tensordict import TensorDictBase
from torchrl.envs.transforms import Transform

from torchrl_safe.conventions import COST_KEY


class InterventionCost(Transform):
    r"""Adds ``weight`` to ``("next", cost_key)`` wherever ``intervened_key`` is true (see the module docstring).

    Args:
        weight: :math:`\kappa \ge 0`, the cost of one intervention, in the env's cost units (1.0: a blocked
            proposal counts as one step inside a hazard).
        intervened_key: the bool ``[*B, 1]`` entry of the transition (``"intervened"``).
        cost_key: the per-step cost entry under ``"next"`` (``"cost"``, ``[*B, M]``: every constraint gets it).
    """

    def __init__(self, weight: float = 1.0, intervened_key="intervened", cost_key=COST_KEY):
        if isinstance(weight, bool) or not isinstance(weight, (int, float)) or not math.isfinite(weight) \
                or weight < 0:
            raise ValueError(f"weight={weight!r} is not allowed: the cost of an intervention is a finite number >= 0.")
        super().__init__(in_keys=[intervened_key], out_keys=[("next", cost_key)])
        self.weight = float(weight)
        self.intervened_key = intervened_key
        self.cost_key = cost_key

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """The transitions with the intervention cost added (a shallow copy; ``tensordict`` is unchanged)."""
        intervened = tensordict.get(self.intervened_key, None)
        if intervened is None:
            raise KeyError(f"InterventionCost reads {self.intervened_key!r}, which the data lacks: collect it with "
                           "GuideStudentPolicy(mode='lookahead_switch').")
        if tensordict.get("next", None) is None:
            self._call(tensordict)
        out = tensordict.clone(False)
        nxt = out.get("next").clone(False)
        cost = nxt.get(self.cost_key)
        nxt.set(self.cost_key, cost + self.weight * intervened.to(cost.dtype).expand_as(cost))
        out.set("next", nxt)
        return out

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        raise RuntimeError("InterventionCost relabels stored transitions (call it on a batch before rb.extend); it "
                           "is not an env transform.")
