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
_NEIGHBOURS = np.array([[0], [1], [-1]], dtype=np.int64)  # bins k, k + 1, k - 1
_ALIAS_MUL = np.array([[0.0], [1.0], [-1.0]])
_ALIAS_ADD = np.array([[1.0], [0.0], [1.0]])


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
    if objects_xy.shape[1] == 0:
        return np.zeros((objects_xy.shape[0], int(num_groups) * bins))
    return lidar_from_offsets(objects_xy - agent_xy[:, None, :], agent_yaw, bins, max_dist, alias,
                              groups, num_groups)


def lidar_from_offsets(
    rel: np.ndarray,
    agent_yaw: np.ndarray,
    bins: int = 16,
    max_dist: float = 3.0,
    alias: bool = True,
    groups: np.ndarray | None = None,
    num_groups: int = 1,
    base: np.ndarray | None = None,
) -> np.ndarray:
    """:func:`pseudo_lidar` from the world-frame offsets ``rel = objects_xy - agent_xy``
    (``[B, N, 2]``, ``N >= 1``), for callers that need the offsets for something else too.
    ``base``: :func:`lidar_index_base` of the same sizes and groups (computed when not given)."""
    B, N = rel.shape[0], rel.shape[1]
    G = int(num_groups)
    if bins < 3:
        raise ValueError(f"bins={bins} is not allowed: the aliased lidar needs at least 3 bins.")
    rx, ry = rel[..., 0], rel[..., 1]
    # angle in the agent frame, in units of bins, on [0, bins)
    pos = np.arctan2(ry, rx) - np.asarray(agent_yaw)[:, None]
    pos *= bins / (2.0 * np.pi)
    pos %= bins
    # the bin as a float (floor is the truncation of pos >= 0; NaN stays NaN, as astype's garbage
    # index is the same either way), so that pos - k below is a float-float subtraction
    kf = np.floor(pos)
    np.minimum(kf, bins - 1, out=kf)
    k = kf.astype(np.int64)
    reading = np.hypot(rx, ry)  # -> max(0, max_dist - dist) / max_dist, in place
    reading *= -1.0 / max_dist
    reading += 1.0
    np.maximum(reading, 0.0, out=reading)
    if base is None:
        base = lidar_index_base(B, N, bins, groups, G)
    out = np.zeros(B * G * bins)
    if alias:  # one unbuffered maximum over the bin and both neighbours of every object
        # bins k, k + 1, k - 1 (cyclic) with weights 1, f, 1 - f: f * (0, 1, -1) + (1, 0, 1) is
        # exactly (1, f, 1 - f), and reading * weight exactly the products of the plain form
        pos -= kf  # f
        f = pos.reshape(1, -1)
        k3 = k.reshape(1, -1) + _NEIGHBOURS  # [3, B * N]
        k3 %= bins
        k3 += base
        w3 = f * _ALIAS_MUL
        w3 += _ALIAS_ADD
        w3 *= reading.reshape(1, -1)
        np.maximum.at(out, k3.ravel(), w3.ravel())
    else:
        np.maximum.at(out, (base + k.reshape(1, -1)).ravel(), reading.ravel())
    return out.reshape(B, G * bins)


def lidar_index_base(B: int, N: int, bins: int, groups: np.ndarray | None = None, num_groups: int = 1) -> np.ndarray:
    """Flat output index of (world, group, bin 0) for every object, ``[1, B * N]`` (cached)."""
    G = int(num_groups)
    key = (B, N, G, bins, None if groups is None else np.asarray(groups).tobytes())
    base = _INDEX_CACHE.get(key)
    if base is None:
        offset = 0 if groups is None else np.asarray(groups, dtype=np.int64) * bins
        base = np.arange(B)[:, None] * (G * bins) + offset + np.zeros(N, dtype=np.int64)
        base = _INDEX_CACHE[key] = base.reshape(1, -1)
    return base


def lidar_single(
    rel: np.ndarray,
    agent_yaw: float,
    bins: int,
    max_dist: float,
    alias: bool,
    group_base: list,
    num_groups: int,
) -> list | None:
    """:func:`lidar_from_offsets` of one world, hand-written in scalar Python for speed (B = 1,
    where numpy's per-call cost dominates): ``rel`` ``[N, 2]`` (``N >= 1``), ``group_base`` the
    output offset (group * bins) of every object; returns the ``num_groups * bins`` readings as
    a list, or ``None`` when some offset is not finite (the caller then uses the numpy version).

    Bit-identical to :func:`lidar_from_offsets`: the angle and distance come from the same numpy
    ``arctan2`` and ``hypot`` calls, and every later operation is the same IEEE double operation
    in the same order (tested in ``tests/test_nav_speed_identity.py``)."""
    rx, ry = rel[:, 0], rel[:, 1]
    out = [0.0] * (int(num_groups) * bins)
    scale = bins / (2.0 * np.pi)
    inv = -1.0 / max_dist
    top = bins - 1
    yaw = float(agent_yaw)
    for a, d, b in zip(np.arctan2(ry, rx).tolist(), np.hypot(rx, ry).tolist(), group_base):
        pos = (a - yaw) * scale % bins
        if pos != pos:  # NaN: numpy's maximum propagates it, the comparisons here would not
            return None
        k = int(pos)
        if k > top:
            k = top
        r = d * inv + 1.0
        if r < 0.0:
            r = 0.0
        j = b + k
        if r > out[j]:
            out[j] = r
        if alias:
            f = pos - k
            v = f * r  # bin k + 1 (cyclic)
            j = b + (k + 1 if k < top else 0)
            if v > out[j]:
                out[j] = v
            v = (1.0 - f) * r  # bin k - 1 (cyclic)
            j = b + (k - 1 if k else top)
            if v > out[j]:
                out[j] = v
    return out
