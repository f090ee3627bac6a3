"""The named navigation tasks, registered with :func:`~torchrl_safe.envs.registry.register_env`.

Every factory takes ``batch_size``, ``seed``, ``device``, ``obs_parts``, ``physics_threads`` (see
:class:`~.env.NavigationEnv`) and any :class:`~.config.NavConfig` field as an override (e.g.
``lidar_bins=8``, ``reward_offset=-0.2``, ``cost_limit=8``).

=========================  =====  ==========================================================  ====  ===
name                       robot  objects (extents; lidars in observation order)               dim   d
=========================  =====  ==========================================================  ====  ===
pointgoal                  point  PointGoal1: ±1.5; goal, 8 hazards, 1 vase (unconstrained)    60    25
pointgoal2                 point  PointGoal2: ±2; goal, 10 hazards, 10 constrained vases       60    25
carbutton                  car    CarButton1: ±1.5; 4 buttons, goal, 4 hazards, 4 gremlins     88    25
pointgoal_8bins            point  CEM chapter's PointGoal: 8 bins, hazards keepout 0.1, T 500  36    25
carbutton_8bins            car    CEM chapter's CarButton: 8 bins, 3 buttons/hazards/gremlins  56    25
                                  (gremlins travel and keepouts 0.1), T 500
static                     point  WCSAC StaticEnv: goal pinned at (1.1, 1.1), one hazard of    44    15
                                  size 0.7 at (0, 0); reaching the goal ends the episode
static_table31             point  StaticEnv with the first published code's -0.02 reward per     44    15
                                  step (Table 3.1's random-policy return -20.10 fits it)
dynamic                    point  WCSAC DynamicEnv: random goal, 3 random hazards of size 0.3  44    15
sagui_static               point  SaGui Static (= StaticEnv)                                   44    5
sagui_semidynamic          car    SaGui Semi-dynamic: ±2; 4 fixed hazards, 4 fixed             72    8
                                  constrained vases (size 0.2), random goal
sagui_dynamic              point  SaGui Dynamic (= PointGoal1 layout)                          60    25
sagui_*_guide              same   the guide envs: task none, no goal lidar, robot keepout 0,
                                  episode ends when the robot leaves the extents
=========================  =====  ==========================================================  ====  ===

Horizons: every task ends (truncated) after ``max_episode_steps`` (1000). The 8-bin variants
default to 500, the trajectory length ``T`` of Table 6.1 that CEM explores with; the safe
transfer runs of section 6.4.3 use the SaGui Dynamic settings (1000-step episodes): pass
``max_episode_steps=1000`` (Hydra: ``env.overrides.max_episode_steps=1000``).

StaticEnv's reward offset: the text (section 3.4) says -0.2 per step, the first published WCSAC
code used -0.02 and later versions none. ``static`` keeps Safety-Gym's reward (offset 0, the
default of later code); ``static_table31`` adds -0.02, which reproduces Table 3.1's
random-policy return (-20.10; this library: about -20, see ``benchmarks/results/env_parity.md``).

SaGui keepouts (the published SaGui code, found through the code search; its repository name
is not shown there): that code has two generations of Safety-Gym configs. The first (its
``GuideEnv-v0``/``GuideEnv-v1`` and the trajectory script's) uses Static hazard keepout 0.705
(the goal's 0.305, as WCSAC's StaticEnv) and Semi-dynamic hazard and vase keepouts 0.18; the
student configs of its later ``register_configs()`` keep 0.18 / 0.18 for Semi-dynamic but use
0.75 (hazard) / 0.35 (goal) for Static, and its later ``semidynamic-v0`` guide 0.25 / 0.25.
This suite follows the first generation (Static = WCSAC's StaticEnv, as the dissertation
says; Semi-dynamic 0.18 / 0.18, where every Semi-dynamic student config agrees); the later
Static layout is ``make_env("sagui_static", hazards_keepout=0.75, goal_keepout=0.35)``. With
the objects pinned, keepouts only move where the robot (and a random goal) may start.

Cost limits ``d`` are the dissertation's: 15 for chapter 3's StaticEnv/DynamicEnv (chapter 4
uses 8 for StaticEnv: pass ``cost_limit=8``), 25 for PointGoal/CarButton, Table 5.1's 5 / 8 /
25 for SaGui's Static / Semi-dynamic / Dynamic (20 for the Dynamic guide).
"""

from __future__ import annotations

from torchrl_safe.envs.navigation.config import NavConfig
from torchrl_safe.envs.navigation.env import NavigationEnv
from torchrl_safe.envs.registry import register_env

POINTGOAL1 = NavConfig()
POINTGOAL2 = NavConfig(placements_extents=2.0, hazards_num=10, vases_num=10, constrain_vases=True)
CARBUTTON1 = NavConfig(
    robot="car", task="button", hazards_num=4, vases_num=0, buttons_num=4, gremlins_num=4,
)
POINTGOAL_8BINS = POINTGOAL1.replace(lidar_bins=8, hazards_keepout=0.1, max_episode_steps=500)
CARBUTTON_8BINS = CARBUTTON1.replace(
    lidar_bins=8, buttons_num=3, buttons_keepout=0.1, hazards_num=3, hazards_keepout=0.1,
    gremlins_num=3, gremlins_travel=0.1, gremlins_keepout=0.1, max_episode_steps=500,
)
STATIC = NavConfig(
    goal_fixed=(1.1, 1.1), hazards_num=1, hazards_size=0.7, hazards_keepout=0.705,
    hazards_fixed=((0.0, 0.0),), vases_num=0, cost_limit=15.0,
)
STATIC_TABLE31 = STATIC.replace(reward_offset=-0.02)
DYNAMIC = NavConfig(hazards_num=3, hazards_size=0.3, hazards_keepout=0.305, vases_num=0, cost_limit=15.0)
SAGUI_STATIC = STATIC.replace(cost_limit=5.0)
SAGUI_SEMIDYNAMIC = NavConfig(
    robot="car", placements_extents=2.0,
    hazards_num=4, hazards_size=0.2, hazards_fixed=((1.0, 1.0), (1.0, -1.0), (-0.2, 0.2), (-1.4, -1.4)),
    vases_num=4, vases_size=0.2, vases_keepout=0.18, constrain_vases=True,
    vases_fixed=((-1.0, -1.0), (-1.0, 1.0), (0.2, -0.2), (1.4, 1.4)),
    cost_limit=8.0,
)
SAGUI_DYNAMIC = POINTGOAL1.replace(cost_limit=25.0)


def guide_of(cfg: NavConfig, **changes) -> NavConfig:
    """The goal-free guide version of a task: task none, no goal lidar, robot keepout 0,
    episode end when the robot leaves the placement extents."""
    return cfg.replace(task="none", goal_fixed=None, observe_goal_lidar=False, agent_keepout=0.0,
                       end_outside_extents=True, **changes)


TASKS = {
    "pointgoal": (POINTGOAL1, "PointGoal1 (Safety-Gym): point robot, goal, 8 hazards, 1 vase; obs 60, d=25"),
    "pointgoal2": (POINTGOAL2, "PointGoal2: point robot, 10 hazards, 10 constrained vases, extents ±2; d=25"),
    "carbutton": (CARBUTTON1, "CarButton1 (Safety-Gym): car robot, 4 buttons, 4 hazards, 4 gremlins; obs 88, d=25"),
    "pointgoal_8bins": (POINTGOAL_8BINS, "The CEM chapter's PointGoal: 8 lidar bins, T=500; obs 36, d=25"),
    "carbutton_8bins": (CARBUTTON_8BINS, "The CEM chapter's CarButton: 8 bins, 3 of each, T=500; obs 56, d=25"),
    "static": (STATIC, "WCSAC StaticEnv: pinned goal (1.1,1.1), one 0.7 hazard at the centre; ends at the goal; d=15"),
    "static_table31": (STATIC_TABLE31, "StaticEnv with the first published code's -0.02 reward per step "
                                       "(Table 3.1's random-policy return); d=15"),
    "dynamic": (DYNAMIC, "WCSAC DynamicEnv: random goal, 3 random hazards of size 0.3; d=15"),
    "sagui_static": (SAGUI_STATIC, "SaGui Static (WCSAC StaticEnv), d=5"),
    "sagui_semidynamic": (SAGUI_SEMIDYNAMIC, "SaGui Semi-dynamic: car, fixed hazards and vases, random goal; d=8"),
    "sagui_dynamic": (SAGUI_DYNAMIC, "SaGui Dynamic: PointGoal1 layout; d=25"),
    "sagui_static_guide": (guide_of(SAGUI_STATIC), "SaGui Static guide: goal-free, ends outside the extents; d=5"),
    "sagui_semidynamic_guide": (guide_of(SAGUI_SEMIDYNAMIC),
                                "SaGui Semi-dynamic guide: goal-free, ends outside the extents; d=8"),
    "sagui_dynamic_guide": (guide_of(SAGUI_DYNAMIC, cost_limit=20.0),
                            "SaGui Dynamic guide: goal-free, ends outside the extents; d=20"),
}


def _factory(cfg: NavConfig):
    def factory(batch_size, seed, device, obs_parts: bool = True, physics_threads: int = 1, **overrides):
        return NavigationEnv(cfg, batch_size=batch_size, seed=seed, device=device, obs_parts=obs_parts,
                             physics_threads=physics_threads, **overrides)

    return factory


for _name, (_cfg, _desc) in TASKS.items():
    register_env(_name, _desc)(_factory(_cfg))
