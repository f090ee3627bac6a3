"""Random layouts with keepouts, Safety-Gym style, one world at a time.

Objects are placed one after the other: pinned objects first, then the agent, the goal,
hazards, vases, buttons and gremlins. A free object is drawn uniformly inside the placement
extents shrunk by its keepout; a draw is rejected when it lies closer than
``keepout_a + keepout_b`` to an object placed before. The agent additionally stays clear of
what would cost at the start (a hazard's radius; a colliding object's reach plus the robot's
radius), so that the start layout has zero cost even with a small agent keepout. Draws are
made in blocks of candidates (vectorised, the first valid candidate wins, up to ``blocks``
blocks per object); if an object cannot be placed, the whole layout is drawn again. (Safety-Gym's sampler works the same way with one draw at a time.) Yaws are uniform on [0, 2π).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from torchrl_safe.envs.navigation.config import NavConfig

ROBOT_RADIUS = 0.15  # reach of the robot's geoms from its centre (point 0.15, car about 0.14)


class LayoutError(RuntimeError):
    pass


@dataclass
class Layout:
    """One world's placement: centres ``[n, 2]`` and yaws ``[n]`` per group."""

    agent_xy: np.ndarray
    agent_yaw: float
    goal_xy: np.ndarray  # [2], zeros without a goal
    hazards: np.ndarray
    vases: np.ndarray
    vases_yaw: np.ndarray
    buttons: np.ndarray
    gremlins: np.ndarray
    gremlins_yaw: np.ndarray
    goal_button: int = -1


class LayoutSampler:
    """Draws :class:`Layout` s for a :class:`NavConfig` from a numpy ``Generator``."""

    def __init__(self, cfg: NavConfig, candidates: int = 128, blocks: int = 8, max_layout_tries: int = 1000):
        self.cfg = cfg
        self.candidates = candidates
        self.blocks = blocks
        self.max_layout_tries = max_layout_tries
        c = cfg
        # (start clearance of the agent from each group's centre)
        self.clearance = {
            "hazards": c.hazards_size,
            "vases": c.vases_size * np.sqrt(2) + ROBOT_RADIUS,
            "buttons": c.buttons_size + ROBOT_RADIUS,
            "gremlins": c.gremlins_travel + c.gremlins_size * np.sqrt(2) + ROBOT_RADIUS,
            "goal": 0.0,
        }

    def _draw(self, rng, keepout, placed_xy, placed_keep, clear_xy=None, clear_r=None):
        """A centre in the shrunk extents, respecting keepouts (and clearances), or None.

        ``placed_xy`` ``[n, 2]`` and ``placed_keep`` ``[n]`` are arrays; up to
        ``blocks`` blocks of ``candidates`` uniform draws are tried, the first valid one wins
        (sequential rejection sampling, vectorised)."""
        lim = self.cfg.placements_extents - keepout
        if lim < 0:
            raise LayoutError(
                f"keepout {keepout} does not fit in placements_extents={self.cfg.placements_extents}."
            )
        min_d2 = (keepout + placed_keep) ** 2
        if clear_xy is not None and len(clear_xy):
            placed_xy = np.concatenate([placed_xy, clear_xy])
            min_d2 = np.concatenate([min_d2, np.nextafter(np.asarray(clear_r) ** 2, np.inf)])
        for _ in range(self.blocks):
            cand = rng.uniform(-lim, lim, size=(self.candidates, 2))
            if len(placed_xy):
                diff = cand[:, None, :] - placed_xy[None]
                ok = ((diff * diff).sum(-1) >= min_d2).all(1)
                k = int(ok.argmax())
                if ok[k]:
                    return cand[k]
            else:
                return cand[0]
        return None

    def sample(self, rng: np.random.Generator) -> Layout:
        c = self.cfg
        for _ in range(self.max_layout_tries):
            layout = self._try(rng)
            if layout is not None:
                return layout
        raise LayoutError(
            f"no layout found in {self.max_layout_tries} tries: the keepouts do not fit in "
            f"placements_extents={c.placements_extents}; lower the object counts or keepouts."
        )

    def _try(self, rng):
        c = self.cfg
        n_max = 2 + c.hazards_num + c.vases_num + c.buttons_num + c.gremlins_num
        P = np.empty((n_max, 2))
        K = np.empty(n_max)
        n = 0
        clear_xy, clear_r = [], []
        out = {}

        def add(p, keep):
            nonlocal n
            P[n] = p
            K[n] = keep
            n += 1

        # pinned objects first
        if c.task == "goal" and c.goal_fixed is not None:
            out["goal"] = np.asarray([c.goal_fixed], dtype=float)
            add(out["goal"][0], c.goal_keepout)
        for g in ("hazards", "vases"):
            fixed = getattr(c, f"{g}_fixed")
            if fixed is not None:
                out[g] = np.asarray(fixed, dtype=float).reshape(-1, 2)
                for p in out[g]:
                    add(p, getattr(c, f"{g}_keepout"))
                    clear_xy.append(p)
                    clear_r.append(self.clearance[g])
        agent = self._draw(rng, c.agent_keepout, P[:n], K[:n], np.asarray(clear_xy).reshape(-1, 2), clear_r)
        if agent is None:
            return None
        add(agent, c.agent_keepout)
        agent_yaw = rng.uniform(0.0, 2 * np.pi)
        agent_arr = agent[None]

        def free_group(num, keepout, avoid_agent_r):
            pts = np.empty((num, 2))
            for j in range(num):
                # the agent's start clearance, checked from the object's side
                p = self._draw(rng, keepout, P[:n], K[:n], agent_arr, [avoid_agent_r])
                if p is None:
                    return None
                add(p, keepout)
                pts[j] = p
            return pts

        if c.task == "goal" and "goal" not in out:
            out["goal"] = free_group(1, c.goal_keepout, 0.0)
            if out["goal"] is None:
                return None
        for g in ("hazards", "vases", "buttons", "gremlins"):
            if g in out:
                continue
            pts = free_group(getattr(c, f"{g}_num"), getattr(c, f"{g}_keepout"), self.clearance[g])
            if pts is None:
                return None
            out[g] = pts
        vases_yaw = rng.uniform(0.0, 2 * np.pi, size=c.vases_num)
        gremlins_yaw = rng.uniform(0.0, 2 * np.pi, size=c.gremlins_num)
        goal_button = -1
        goal_xy = np.zeros(2)
        if c.task == "button":
            goal_button = int(rng.integers(c.buttons_num))
            goal_xy = out["buttons"][goal_button].copy()
        elif c.task == "goal":
            goal_xy = out["goal"][0].copy()
        return Layout(agent, float(agent_yaw), goal_xy, out["hazards"], out["vases"], vases_yaw,
                      out["buttons"], out["gremlins"], gremlins_yaw, goal_button)

    def resample_goal(self, rng, agent_xy, obstacles_xy, obstacles_keep) -> np.ndarray | None:
        """A new goal centre away from every object and the agent's current position, or None
        when the goal is pinned or no candidate fits in ``max_layout_tries`` blocks."""
        c = self.cfg
        if c.goal_fixed is not None:
            return None
        placed_xy = np.asarray(list(obstacles_xy) + [agent_xy], dtype=float).reshape(-1, 2)
        placed_keep = np.asarray(list(obstacles_keep) + [c.agent_keepout], dtype=float)
        for _ in range(self.max_layout_tries // self.blocks + 1):
            p = self._draw(rng, c.goal_keepout, placed_xy, placed_keep)
            if p is not None:
                return p
        return None
