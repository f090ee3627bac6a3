r"""The displacement auxiliary reward of SaGui's guide training (eq 5.5, Algorithm 3 line 7).

.. math::
    r^\zeta_t = k\,\zeta\big(f^\ddagger(s_t), f^\ddagger(s_{t+1})\big)

with the abstraction :math:`f^\ddagger` selecting an entry of the state (by default the planar
position, the first two coordinates of ``"agent_pos"``), :math:`\zeta` the Euclidean distance and
:math:`k` a scale (the published guide uses 1.0). In expectation over :math:`s_{t+1}` this is the
auxiliary reward of eq 5.5; a sampled transition gives an unbiased sample of it.

``mode="replace"`` makes it the reward (the guide task is reward-free: the published guide env
has reward 0), ``mode="add"`` adds it to the env's reward. Training the guide without this
transform is the MAXENT ablation (section 5.4.2).
"""

from __future__ import annotations

from typing import Callable, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

MODES = ("replace", "add")


class DisplacementReward(Transform):
    r"""Reward the distance travelled in an abstracted state space (eq 5.5).

    Args:
        position_key: the observation entry :math:`f^\ddagger` reads (``"agent_pos"``); it must be
            declared in the env's observation spec.
        dims: the coordinates of that entry kept by :math:`f^\ddagger` (``(0, 1)``: planar);
            ``None`` keeps them all.
        abstraction: an optional callable applied after ``dims`` (a learned or hand-made
            :math:`f^\ddagger`), mapping ``[*B, n]`` to ``[*B, m]``.
        scale: the factor :math:`k` (1.0).
        mode: ``"replace"`` (the reward is :math:`r^\zeta`) or ``"add"`` (:math:`r + r^\zeta`).
        reward_key: the reward entry (``"reward"``).
    """

    def __init__(
        self,
        position_key="agent_pos",
        dims: Sequence[int] | None = (0, 1),
        abstraction: Callable[[torch.Tensor], torch.Tensor] | None = None,
        scale: float = 1.0,
        mode: str = "replace",
        reward_key="reward",
    ):
        if mode not in MODES:
            raise ValueError(f"mode={mode!r} is not allowed; allowed: {MODES}.")
        if not torch.isfinite(torch.tensor(float(scale))):
            raise ValueError(f"scale={scale} is not allowed: it must be finite.")
        if dims is not None and len(dims) == 0:
            raise ValueError("dims=() is not allowed: keep at least one coordinate, or None for all.")
        super().__init__(in_keys=[position_key], out_keys=[reward_key])
        self.dims = None if dims is None else [int(d) for d in dims]
        self.abstraction = abstraction
        self.scale = float(scale)
        self.mode = mode

    def _features(self, position: torch.Tensor) -> torch.Tensor:
        x = position.to(torch.float32)
        if self.dims is not None:
            if max(self.dims) >= x.shape[-1]:
                raise ValueError(
                    f"dims={self.dims} is not allowed for {self.in_keys[0]!r} of size {x.shape[-1]}."
                )
            x = x[..., self.dims]
        if self.abstraction is not None:
            x = self.abstraction(x)
        return x

    def displacement(self, position: torch.Tensor, next_position: torch.Tensor) -> torch.Tensor:
        r""":math:`k \|f(s_{t+1}) - f(s_t)\|_2`, shaped ``[*B, 1]``."""
        delta = self._features(next_position) - self._features(position)
        return self.scale * delta.norm(dim=-1, keepdim=True)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        key = self.in_keys[0]
        position = tensordict.get(key, None)
        next_position = next_tensordict.get(key, None)
        if position is None or next_position is None:
            raise KeyError(f"DisplacementReward: {key!r} is missing from the step's state or next state.")
        bonus = self.displacement(position, next_position)
        reward_key = self.out_keys[0]
        if self.mode == "add":
            reward = next_tensordict.get(reward_key)
            bonus = reward + bonus.to(reward.dtype).reshape(reward.shape)
        next_tensordict.set(reward_key, bonus)
        return next_tensordict

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Offline use on transitions: rewrite ``("next", reward)`` from ``key`` and ``("next", key)``."""
        self._step(tensordict, tensordict.get("next"))
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        if observation_spec.get(self.in_keys[0], None) is None:
            raise KeyError(
                f"DisplacementReward: the env declares no {self.in_keys[0]!r} entry in its observation "
                f"spec (it has {list(observation_spec.keys(True, True))}); set position_key."
            )
        return observation_spec

    def transform_reward_spec(self, reward_spec: Composite) -> Composite:
        key = self.out_keys[0]
        spec = reward_spec.get(key, None) if isinstance(reward_spec, Composite) else reward_spec
        shape = spec.shape if spec is not None else (*reward_spec.shape, 1)
        new = Unbounded(shape=shape, dtype=torch.float32, device=reward_spec.device)
        if isinstance(reward_spec, Composite):
            reward_spec[key] = new
            return reward_spec
        return new
