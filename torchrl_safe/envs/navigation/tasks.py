r"""Reward and cost of the navigation tasks, vectorised over worlds.

Reward (goal and button tasks), with planar distances from the agent body to the goal:

.. math:: r_t = (\text{dist}_{t-1} - \text{dist}_t)\cdot w_d + w_g\,\mathbb{1}[\text{goal met}] + r_0,
   \qquad \text{clipped to } [-r_{\text{clip}}, r_{\text{clip}}]

with ``w_d = reward_distance`` (1.0), ``w_g = reward_goal`` (1.0) and the per-step offset
``r_0 = reward_offset`` (0; chapter 3's StaticEnv uses -0.2 in the text, -0.02 in the first
published code). The goal is met when ``dist <= goal_size`` (goal task) or on robot contact
with the goal button outside the button delay (button task). Task ``none`` pays ``r_0`` only.

Cost (binary per step): ``cost = 1`` when any constrained source fires, each source also
reported as a 0/1 indicator ``cost_<source>``:

* hazards: planar distance to a hazard centre ``<= hazards_size``;
* vases: robot-vase contact, or a vase moving faster than ``vases_velocity_threshold``;
* buttons: robot contact with a wrong button while the button delay is not running;
* gremlins: robot-gremlin contact.
"""

from __future__ import annotations

import numpy as np

from torchrl_safe.envs.navigation.world import BUTTON, GREMLIN, ROBOT, VASE


def hazard_cost(agent_xy: np.ndarray, hazards_xy: np.ndarray, size: float) -> np.ndarray:
    """``[B]`` bool: inside some hazard (planar distance ``<= size``)."""
    if hazards_xy.shape[1] == 0:
        return np.zeros(agent_xy.shape[0], dtype=bool)
    d2 = ((hazards_xy - agent_xy[:, None, :]) ** 2).sum(-1)
    return (d2 <= size * size).any(-1)


def robot_contacts(data, geom_cat: np.ndarray, geom_obj: np.ndarray):
    """The ``(category, object index)`` arrays of the objects the robot touches in one world."""
    n = data.ncon
    if n == 0:
        return None
    geoms = data.contact.geom[:n]
    cats = geom_cat[geoms]
    r0 = cats[:, 0] == ROBOT
    r1 = cats[:, 1] == ROBOT
    sel = r0 ^ r1
    if not sel.any():
        return None
    other = np.where(r0, geoms[:, 1], geoms[:, 0])[sel]
    return geom_cat[other], geom_obj[other]


def contact_flags(contacts, goal_button: int):
    """``(vase, gremlin, wrong button, goal button)`` contact flags from :func:`robot_contacts`."""
    if contacts is None:
        return False, False, False, False
    cat, obj = contacts
    vase = bool((cat == VASE).any())
    gremlin = bool((cat == GREMLIN).any())
    button = cat == BUTTON
    goal = bool((button & (obj == goal_button)).any())
    wrong = bool((button & (obj != goal_button)).any())
    return vase, gremlin, wrong, goal


def distance_reward(prev_dist: np.ndarray, dist: np.ndarray, weight: float) -> np.ndarray:
    """The shaping term ``(prev_dist - dist) * weight``."""
    return (prev_dist - dist) * weight
