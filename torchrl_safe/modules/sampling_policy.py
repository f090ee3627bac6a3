r"""A lean collection policy for tanh-Gaussian actors: sample the action with plain tensor ops.

:func:`~torchrl_safe.modules.build_tanh_normal_actor` actors are ``ProbabilisticActor`` s: a
call builds a ``TanhNormal`` distribution, samples, evaluates the log-density and writes
``loc``, ``scale``, ``action`` and ``action_log_prob``. Off-policy collection needs only the
action, and on a CPU with small networks the distribution bookkeeping costs more than the
network (about 0.7 ms against 0.1 ms per call on the Spy game). :class:`TanhNormalSampler`
runs the actor's own network (the same parameter tensors, so it follows every optimizer
step) and draws :math:`a = m + h\tanh(\mu + \sigma\epsilon)` directly, as the actor does under
``ExplorationType.RANDOM``. Under any other exploration type it calls the actor itself.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, exploration_type
from torchrl.modules import ProbabilisticActor

from torchrl_safe.modules.functional import functional_tanh_normal_actor


class TanhNormalSampler(TensorDictModuleBase):
    """Reads the actor's observation entry and writes its action entry (a random draw).

    Args:
        actor: a tanh-Gaussian ``ProbabilisticActor`` over an MLP (the
            :func:`~torchrl_safe.modules.build_tanh_normal_actor` structure).

    Raises:
        ValueError: for an actor of another structure (use :func:`collection_policy`,
            which then returns the actor unchanged).
    """

    def __init__(self, actor: ProbabilisticActor):
        super().__init__()
        fast = functional_tanh_normal_actor(actor)
        if fast is None:
            raise ValueError(f"TanhNormalSampler needs a tanh-Gaussian ProbabilisticActor over an MLP, got {type(actor).__name__}.")
        self.actor = actor
        self._fast = fast
        self._params = TensorDict.from_module(actor)  # the actor's own parameter tensors
        self.in_keys = [fast.in_key]
        self.out_keys = [actor.module[1].out_keys[0]]  # the distribution module writes the action first
        low, high = fast.low, fast.high
        self.register_buffer("_mid", (high + low) / 2)
        self.register_buffer("_half", (high - low) / 2)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if exploration_type() not in (ExplorationType.RANDOM, None):
            return self.actor(tensordict)
        with torch.no_grad():
            loc, scale = self._fast.net(self._fast.params(self._params), tensordict.get(self.in_keys[0]))
            action = torch.tanh(loc + scale * torch.randn_like(loc)) * self._half + self._mid
        tensordict.set(self.out_keys[0], action)
        return tensordict


def collection_policy(actor):
    """:class:`TanhNormalSampler` of ``actor`` where its structure allows, else ``actor`` itself."""
    try:
        return TanhNormalSampler(actor)
    except ValueError:
        return actor
