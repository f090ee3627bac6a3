r"""The safety mapping :math:`\Xi: \mathcal S^\circ \to \mathcal S^\diamond` of SaGui (section 5.2.1, 5.4.1).

The student's (target task's) observation holds the guide's safety-related parts :math:`x_c` plus
goal-related ones :math:`x_r`; :math:`\Xi([x_c, x_r]) = [x_c]`. :class:`SafetyMapping` selects the
guide's parts **by name, in the guide's order** (the order the guide's flat observation was
built in, e.g. ``spec["observation_keys"]`` of a policy file) and writes their concatenation at
``out_key`` (``"guide_observation"``), which the guide reads. It never orders parts by sorted
names: a flat observation is built in insertion order.

Two sources are supported:

* separate entries: each part is its own (possibly nested) entry of the student's tensordict
  (``SafetyMapping(["hazards_lidar", "velocimeter"])``);
* one flat vector with a layout: ``in_key`` holds the student's flat observation and ``layout``
  names its parts and sizes in order (``SafetyMapping(["hazards_lidar"], in_key="observation",
  layout=[("goal_lidar", 16), ("hazards_lidar", 16)])``).
"""

from __future__ import annotations

from typing import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.data import Composite, Unbounded
from torchrl.envs.transforms import Transform

GUIDE_OBSERVATION_KEY = "guide_observation"


def _as_key(key):
    return tuple(key) if isinstance(key, list) else key


def observation_parts(env) -> list[str]:
    """The ordered names of the parts ``env``'s flat ``observation`` is built from (a navigation env's sensors, its
    ``obs_part_names``; a transformed env's base env is read), or ``["observation"]`` for an env without named parts.

    What a policy file records as its ``observation_keys``, so that :meth:`SafetyMapping.for_env` can later map a
    student env onto the policy's input (a SaGui guide, a CEM policy used as one).
    """
    base = getattr(env, "base_env", env)
    names = getattr(base, "obs_part_names", None)
    return list(names) if names else ["observation"]


class SafetyMapping(Transform):
    r"""Write :math:`\Xi(s)`, the guide's flat observation, from the student's observation.

    Args:
        guide_keys: the ordered names of the guide's observation parts.
        out_key: where the guide's observation is written (``"guide_observation"``).
        in_key: a flat student observation to slice (with ``layout``); ``None`` reads every part
            from its own entry.
        layout: the ordered ``(name, size)`` parts of ``in_key``.
    """

    def __init__(
        self,
        guide_keys: Sequence,
        out_key=GUIDE_OBSERVATION_KEY,
        in_key=None,
        layout: Sequence[tuple[str, int]] | None = None,
    ):
        guide_keys = [_as_key(k) for k in guide_keys]
        if not guide_keys:
            raise ValueError("guide_keys=[] is not allowed: the guide reads at least one observation part.")
        if len(set(guide_keys)) != len(guide_keys):
            raise ValueError(f"guide_keys={guide_keys} is not allowed: a part is named twice.")
        if (in_key is None) != (layout is None):
            raise ValueError("in_key and layout go together: give both (slice a flat vector) or neither.")
        self.guide_keys = guide_keys
        self._slices = None
        if layout is not None:
            offsets, start = {}, 0
            for name, size in layout:
                if int(size) <= 0:
                    raise ValueError(f"layout part {name!r} has size {size}: sizes must be positive.")
                offsets[_as_key(name)] = (start, start + int(size))
                start += int(size)
            missing = [k for k in guide_keys if k not in offsets]
            if missing:
                raise KeyError(
                    f"SafetyMapping: the guide's parts {missing} are not in the student's layout "
                    f"{[name for name, _ in layout]}."
                )
            self._slices = [offsets[k] for k in guide_keys]
            in_keys = [in_key]
        else:
            in_keys = list(guide_keys)
        super().__init__(in_keys=in_keys, out_keys=[out_key])

    @classmethod
    def for_env(cls, env, guide_keys: Sequence, parts_key="obs_parts", out_key=GUIDE_OBSERVATION_KEY) -> "SafetyMapping":
        """The mapping for a student ``env``: each guide part is read from ``(parts_key, name)`` when the
        env declares it (the navigation envs write every observation part there), else from ``name``."""
        spec = env.observation_spec
        keys = []
        for name in guide_keys:
            name = _as_key(name)
            nested = (parts_key, *name) if isinstance(name, tuple) else (parts_key, name)
            if parts_key is not None and spec.get(nested, None) is not None:
                keys.append(nested)
            elif spec.get(name, None) is not None:
                keys.append(name)
            else:
                parts = list(spec[parts_key].keys()) if parts_key in spec.keys() else []
                raise KeyError(
                    f"SafetyMapping: the student env has no guide part {name!r} (entries: "
                    f"{list(spec.keys())}, parts: {parts})."
                )
        return cls(keys, out_key=out_key)

    @property
    def size(self) -> int | None:
        """Size of the guide's observation when known from a layout."""
        if self._slices is None:
            return None
        return sum(b - a for a, b in self._slices)

    def _map(self, td: TensorDictBase) -> torch.Tensor:
        if self._slices is not None:
            flat = td.get(self.in_keys[0])
            return torch.cat([flat[..., a:b] for a, b in self._slices], -1)
        parts = []
        for key in self.guide_keys:
            value = td.get(key, None)
            if value is None:
                raise KeyError(f"SafetyMapping: the student's tensordict has no guide part {key!r}.")
            parts.append(value.to(torch.float32).reshape(*td.batch_size, -1))
        return torch.cat(parts, -1)

    def _call(self, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(self.out_keys[0], self._map(next_tensordict))
        return next_tensordict

    forward = _call

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase) -> TensorDictBase:
        return self._call(tensordict_reset)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        batch = observation_spec.shape
        if self._slices is not None:
            spec = observation_spec.get(self.in_keys[0], None)
            if spec is None:
                raise KeyError(f"SafetyMapping: the env declares no {self.in_keys[0]!r} entry.")
            if spec.shape[-1] < max(b for _, b in self._slices):
                raise ValueError(
                    f"SafetyMapping: the layout needs {max(b for _, b in self._slices)} entries but "
                    f"{self.in_keys[0]!r} has {spec.shape[-1]}."
                )
            size, device = self.size, spec.device
        else:
            size, device = 0, observation_spec.device
            for key in self.guide_keys:
                spec = observation_spec.get(key, None)
                if spec is None:
                    raise KeyError(
                        f"SafetyMapping: the guide's part {key!r} is not in the student env's observation "
                        f"spec (it has {list(observation_spec.keys(True, True))})."
                    )
                size += int(torch.Size(spec.shape[len(batch):]).numel())
        observation_spec[self.out_keys[0]] = Unbounded(shape=(*batch, size), dtype=torch.float32, device=device)
        return observation_spec
