r"""Safety-Gym's pseudo-lidar, vectorised over worlds and objects.

For each object centre :math:`p` and an agent at :math:`x` with yaw :math:`\psi`, the offset
in the agent frame is :math:`z = R(\psi)^\top (p - x)` (planar), at distance :math:`|z|` and
angle :math:`\theta = \operatorname{atan2}(z_y, z_x) \bmod 2\pi`. With ``bins`` bins of width
:math:`w = 2\pi / \text{bins}` the object falls in bin :math:`k = \lfloor \theta / w \rfloor`
(bin 0 is straight ahead, bins grow counter-clockwise: to the left, then behind) and reads

.. math:: r = \max(0, d_{\max} - |z|) / d_{\max}

(linear, ``max_dist`` = 3). Each bin keeps the maximum over objects. With aliasing, the
fraction :math:`f = (\theta - k w) / w` spills :math:`f r` into bin :math:`k+1` and
:math:`(1 - f) r` into bin :math:`k-1` (cyclic), again by maximum. Object sizes are ignored.
Readings lie in [0, 1].
"""

from __future__ import annotations

import numpy as np


_INDEX_CACHE: dict = {}


def pseudo_lidar(
    agent_xy: np.ndarray,
    agent_yaw: np.ndarray,
    objects_xy: np.ndarray,
    bins: int = 16,
    max_dist: float = 3.0,
    alias: bool = True,
    groups: np.ndarray | None = None,
    num_groups: int = 1,
) -> np.ndarray:
    """Lidar readings of objects ``[B, N, 2]`` seen from ``agent_xy [B, 2]``.

    ``agent_yaw`` is ``[B]`` (radians). ``groups`` (``[N]`` ints in ``[0, num_groups)``) gives
    one lidar per object group in one pass; the result is ``[B, num_groups * bins]``, group by
    group (``[B, bins]`` without groups). ``N = 0`` gives zeros.
    """
    B, N = objects_xy.shape[0], objects_xy.shape[1]
    G = int(num_groups)
    if N == 0:
        return np.zeros((B, G * bins))
    if bins < 3:
        raise ValueError(f"bins={bins} is not allowed: the aliased lidar needs at least 3 bins.")
    rel = objects_xy - agent_xy[:, None, :]
    rx, ry = rel[..., 0], rel[..., 1]
    # angle in the agent frame, in units of bins, on [0, bins)
    pos = np.arctan2(ry, rx) - np.asarray(agent_yaw)[:, None]
    pos *= bins / (2.0 * np.pi)
    pos %= bins
    k = pos.astype(np.int64)
    np.minimum(k, bins - 1, out=k)
    reading = np.hypot(rx, ry)  # -> max(0, max_dist - dist) / max_dist, in place
    reading *= -1.0 / max_dist
    reading += 1.0
    np.maximum(reading, 0.0, out=reading)
    key = (B, N, G, bins, None if groups is None else np.asarray(groups).tobytes())
    base = _INDEX_CACHE.get(key)
    if base is None:  # flat index of (world, group, bin 0) for every object
        offset = 0 if groups is None else np.asarray(groups, dtype=np.int64) * bins
        base = _INDEX_CACHE[key] = np.arange(B)[:, None] * (G * bins) + offset
    out = np.zeros(B * G * bins)
    if alias:  # one unbuffered maximum over the bin and both neighbours of every object
        f = pos - k
        kp = k + 1
        kp[kp == bins] = 0
        km = k - 1
        km[km < 0] = bins - 1
        idx = np.concatenate([(base + k).ravel(), (base + kp).ravel(), (base + km).ravel()])
        vals = np.concatenate([reading.ravel(), (f * reading).ravel(), ((1.0 - f) * reading).ravel()])
    else:
        idx, vals = (base + k).ravel(), reading.ravel()
    np.maximum.at(out, idx, vals)
    return out.reshape(B, G * bins)
