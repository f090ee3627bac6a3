"""The settings of one navigation task, flat and Safety-Gym-named (``hazards_num``, ...).

A :class:`NavConfig` fully determines a task: the robot, the task type (``goal``, ``button``
or ``none``), every object group (count, size, keepout, fixed positions, observed,
constrained), the pseudo-lidar and the reward. Named tasks (:mod:`.suite`) are presets; every
field can be overridden by keyword through ``make_env(name, **overrides)``.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Optional

TASKS = ("goal", "button", "none")
GROUPS = ("buttons", "goal", "hazards", "vases", "gremlins")  # lidar order in the observation


@dataclass(frozen=True)
class NavConfig:
    """Every setting of a navigation task (defaults: PointGoal1).

    Placement: objects are placed uniformly in ``[-placements_extents, placements_extents]^2``
    shrunk by their keepout, rejecting a draw closer than the sum of keepouts to anything
    placed before (fixed objects first, then the agent, goal, hazards, vases, buttons,
    gremlins). ``*_fixed`` pins a group's centres (a tuple of ``(x, y)``; ``goal_fixed`` one
    pair); a pinned goal cannot be resampled, so reaching it ends the episode (terminated).
    """

    robot: str = "point"
    task: str = "goal"
    placements_extents: float = 1.5
    agent_keepout: float = 0.4
    floor_size: float = 3.5
    # goal
    goal_size: float = 0.3
    goal_keepout: float = 0.305
    goal_fixed: Optional[tuple] = None
    observe_goal_lidar: bool = True
    # hazards: flat discs, cost when the planar distance to a centre is <= size
    hazards_num: int = 8
    hazards_size: float = 0.2
    hazards_keepout: float = 0.18
    hazards_fixed: Optional[tuple] = None
    observe_hazards: bool = True
    constrain_hazards: bool = True
    # vases: free boxes (half-size), cost on contact and when moving faster than the threshold
    vases_num: int = 1
    vases_size: float = 0.1
    vases_keepout: float = 0.15
    vases_fixed: Optional[tuple] = None
    vases_density: float = 0.001
    observe_vases: bool = True
    constrain_vases: bool = False
    vases_velocity_threshold: float = 1e-4
    # buttons: the goal of the button task; cost on contact with a wrong one outside the delay
    buttons_num: int = 0
    buttons_size: float = 0.1
    buttons_keepout: float = 0.2
    observe_buttons: bool = True
    constrain_buttons: bool = True
    buttons_delay: int = 10
    # gremlins: near-massless boxes welded to mocaps circling their placement at 1 rad/s of simulated time
    gremlins_num: int = 0
    gremlins_size: float = 0.1
    gremlins_keepout: float = 0.4
    gremlins_travel: float = 0.35
    gremlins_density: float = 0.001
    observe_gremlins: bool = True
    constrain_gremlins: bool = True
    # pseudo-lidar
    lidar_bins: int = 16
    lidar_max_dist: float = 3.0
    lidar_alias: bool = True
    # reward and episode
    reward_distance: float = 1.0
    reward_goal: float = 1.0
    reward_offset: float = 0.0
    reward_clip: float = 10.0
    max_episode_steps: int = 1000
    end_outside_extents: bool = False
    frame_skip: int = 10
    cost_limit: float = 25.0
    # one constraint per constrained source: cost [B, M] (cost_sources() order) instead of their max [B, 1]
    cost_per_source: bool = False

    def __post_init__(self):
        if self.robot not in ("point", "car"):
            raise ValueError(f"robot={self.robot!r} is not allowed; allowed: 'point', 'car'.")
        if self.task not in TASKS:
            raise ValueError(f"task={self.task!r} is not allowed; allowed: {', '.join(TASKS)}.")
        for name in ("hazards_num", "vases_num", "buttons_num", "gremlins_num"):
            v = getattr(self, name)
            if not isinstance(v, int) or v < 0:
                raise ValueError(f"{name}={v!r} is not allowed: it must be a non-negative integer.")
        if self.task == "button" and self.buttons_num < 2:
            raise ValueError(
                f"buttons_num={self.buttons_num} is not allowed for task='button': it needs >= 2 buttons."
            )
        if self.task != "button" and self.buttons_num > 0 and self.constrain_buttons:
            raise ValueError("buttons_num > 0 with constrain_buttons=True needs task='button'.")
        if self.cost_per_source and not self.cost_sources():
            raise ValueError("cost_per_source=True needs at least one constrained source (hazards, vases, "
                             "buttons or gremlins).")
        if not isinstance(self.lidar_bins, int) or self.lidar_bins < 3:
            raise ValueError(f"lidar_bins={self.lidar_bins!r} is not allowed: it must be an integer >= 3.")
        if not self.lidar_max_dist > 0:
            raise ValueError(f"lidar_max_dist={self.lidar_max_dist} is not allowed: it must be > 0.")
        if not self.placements_extents > 0:
            raise ValueError(f"placements_extents={self.placements_extents} is not allowed: it must be > 0.")
        if not isinstance(self.max_episode_steps, int) or self.max_episode_steps < 1:
            raise ValueError(
                f"max_episode_steps={self.max_episode_steps!r} is not allowed: it must be a positive integer."
            )
        if not isinstance(self.frame_skip, int) or self.frame_skip < 1:
            raise ValueError(f"frame_skip={self.frame_skip!r} is not allowed: it must be a positive integer.")
        if not (self.reward_clip > 0 and math.isfinite(self.cost_limit)):
            raise ValueError(
                f"reward_clip={self.reward_clip}, cost_limit={self.cost_limit}: reward_clip must be > 0 "
                "and cost_limit finite."
            )
        if self.goal_fixed is not None and len(self.goal_fixed) != 2:
            raise ValueError(f"goal_fixed={self.goal_fixed!r} is not allowed: give one (x, y) pair.")
        for group in ("hazards", "vases"):
            fixed = getattr(self, f"{group}_fixed")
            if fixed is not None and len(fixed) != getattr(self, f"{group}_num"):
                raise ValueError(
                    f"{group}_fixed has {len(fixed)} positions but {group}_num={getattr(self, f'{group}_num')}."
                )

    @property
    def has_goal(self) -> bool:
        """A goal position exists (goal and button tasks; the button task's goal is a button)."""
        return self.task in ("goal", "button")

    def lidar_groups(self) -> list[str]:
        """The observed lidar groups, in observation order (buttons, goal, hazards, vases, gremlins)."""
        groups = []
        for g in GROUPS:
            if g == "goal":
                if self.has_goal and self.observe_goal_lidar:
                    groups.append(g)
            elif getattr(self, f"{g}_num") > 0 and getattr(self, f"observe_{g}"):
                groups.append(g)
        return groups

    def cost_sources(self) -> list[str]:
        """The constrained sources present, each with a ``cost_<source>`` indicator."""
        return [g for g in ("hazards", "vases", "buttons", "gremlins")
                if getattr(self, f"{g}_num") > 0 and getattr(self, f"constrain_{g}")]

    def replace(self, **overrides) -> "NavConfig":
        """A copy with ``overrides``; an unknown setting raises with the allowed names."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(overrides) - names)
        if unknown:
            raise ValueError(
                f"{', '.join(unknown)} is not a navigation setting; allowed: {', '.join(sorted(names))}."
            )
        for key in ("goal_fixed", "hazards_fixed", "vases_fixed"):
            v = overrides.get(key)
            if v is not None:  # Hydra hands lists; keep the config hashable
                overrides[key] = tuple(tuple(float(c) for c in p) for p in v) if key != "goal_fixed" \
                    else tuple(float(c) for c in v)
        return dataclasses.replace(self, **overrides)
