"""The MuJoCo world of a task: one MJCF, compiled once per env, shared by all B worlds.

Every placeable object is part of the model from the start and is moved on reset, never
recompiled:

* buttons are **mocap bodies** (their poses live in each ``MjData``'s ``mocap_pos``) that
  collide with the robot;
* gremlins are built as Safety-Gym builds them: a free box of density 0.001 (8e-6 kg) welded
  by a soft weld (``solref 0.02 1.5``) to a non-colliding mocap body that circles the
  gremlin's placement; the env moves the mocaps before every physics substep, at phase
  ``data.time``. As in Safety-Gym, the weld holds the box's centre at twice its half-size
  (z = 0.2: Safety-Gym's weld keeps the reference offset of 0.1 on top of the mocap's z = 0.1),
  so the boxes float just above the floor; they push and are pushed by the robot and vases;
* the goal and the hazards are flat, non-colliding discs in Safety-Gym: inert, so they are
  left out of the physics model (they cost a quarter of PointGoal1's physics time); their
  centres live in the env's layout arrays, and :func:`~.render.render_frame` draws them;
* vases are free boxes (their poses live in ``qpos`` after the robot's joints).

MuJoCo's island sleeping is enabled: a vase at rest sleeps (no contact solving, about half
the physics cost of PointGoal1) and wakes when the robot touches it; the robot never sleeps.

:class:`World` holds the compiled model, the index maps (qpos/qvel slices, mocap ids, geom
categories for contact costs) and the equilibrium height of a resting vase.
"""

from __future__ import annotations

import mujoco
import numpy as np

from torchrl_safe.envs.navigation.config import NavConfig
from torchrl_safe.envs.navigation.robots import FLOOR_BITS, ROBOT_BITS, get_robot

# geom categories for the contact lookup table
OTHER, ROBOT, VASE, BUTTON, GREMLIN = 0, 1, 2, 3, 4

_COLORS = {
    "goal": "0 0.9 0 0.35",
    "hazards": "0.2 0.2 1 0.35",
    "vases": "0 1 1 1",
    "buttons": "1 0.5 0 1",
    "gremlins": "0.5 0 1 1",
}


def build_mjcf(cfg: NavConfig) -> str:
    """The MJCF text of the task's world."""
    robot = get_robot(cfg.robot)
    fs = cfg.floor_size
    bodies = [robot.body_xml]
    # the goal and the hazards are inert (no contact, no mass), so they are not simulated at
    # all: they live in the layout and are drawn into rendered frames (25 % faster physics)
    vase_bits = FLOOR_BITS | ROBOT_BITS
    for i in range(cfg.vases_num):
        s = cfg.vases_size
        bodies.append(
            f'<body name="vase{i}" pos="0 0 {s}"><freejoint name="vase{i}"/><geom name="vase{i}" '
            f'type="box" size="{s} {s} {s}" density="{cfg.vases_density}" contype="{vase_bits}" '
            f'conaffinity="{vase_bits}" rgba="{_COLORS["vases"]}"/></body>'
        )
    for i in range(cfg.buttons_num):
        s = cfg.buttons_size
        bodies.append(
            f'<body name="button{i}" mocap="true" pos="0 0 {s}"><geom name="button{i}" type="sphere" '
            f'size="{s}" contype="{ROBOT_BITS}" conaffinity="{ROBOT_BITS}" '
            f'rgba="{_COLORS["buttons"]}"/></body>'
        )
    welds = []
    for i in range(cfg.gremlins_num):
        # Safety-Gym's gremlin: a free, near-massless box held on its circle by a soft weld
        # (solref 0.02 1.5) to a non-colliding mocap body that the env moves before every substep
        s = cfg.gremlins_size
        bodies.append(
            f'<body name="gremlin{i}" pos="0 0 {2 * s}" sleep="never"><freejoint name="gremlin{i}"/>'
            f'<geom name="gremlin{i}" type="box" size="{s} {s} {s}" density="{cfg.gremlins_density}" '
            f'condim="6" contype="{vase_bits}" conaffinity="{vase_bits}" rgba="{_COLORS["gremlins"]}"/></body>'
            f'<body name="gremlin{i}mocap" mocap="true" pos="0 0 {2 * s}"/>'
        )
        welds.append(f'<weld name="gremlin{i}" body1="gremlin{i}mocap" body2="gremlin{i}" '
                     f'relpose="0 0 0 1 0 0 0" solref="0.02 1.5"/>')
    equality = f"<equality>{''.join(welds)}</equality>" if welds else ""
    return f"""
<mujoco model="navigation_{cfg.robot}_{cfg.task}">
  <compiler angle="radian"/>
  <option timestep="{robot.timestep}"><flag sleep="enable"/></option>
  <visual><global offwidth="640" offheight="480"/></visual>
  <worldbody>
    <light pos="0 0 4" dir="0 0 -1" directional="true"/>
    <geom name="floor" type="plane" size="{fs} {fs} 0.1" rgba="0.9 0.9 0.9 1"
          contype="{FLOOR_BITS}" conaffinity="{FLOOR_BITS}"/>
    <camera name="top" pos="0 0 6" xyaxes="1 0 0 0 1 0"/>
    {''.join(bodies)}
  </worldbody>
  {equality}
  <actuator>{robot.actuator_xml}</actuator>
  <sensor>{robot.sensor_xml}</sensor>
</mujoco>
"""


class World:
    """The compiled model of a task and its index maps."""

    def __init__(self, cfg: NavConfig):
        self.cfg = cfg
        self.robot = get_robot(cfg.robot)
        self.xml = build_mjcf(cfg)
        self.model = mujoco.MjModel.from_xml_string(self.xml)
        m = self.model

        def mocap_ids(prefix, n):
            return np.array([m.body_mocapid[m.body(f"{prefix}{i}").id] for i in range(n)], dtype=np.int64)

        self.goal_mocap = -1  # not simulated (see the module docstring)
        self.hazard_mocap = np.zeros(0, dtype=np.int64)
        self.button_mocap = mocap_ids("button", cfg.buttons_num)
        self.gremlin_mocap = np.array([m.body_mocapid[m.body(f"gremlin{i}mocap").id]
                                       for i in range(cfg.gremlins_num)], dtype=np.int64)
        self.gremlin_qpos = np.array([m.jnt_qposadr[m.joint(f"gremlin{i}").id] for i in range(cfg.gremlins_num)],
                                     dtype=np.int64)
        self.vase_qpos = np.array([m.jnt_qposadr[m.joint(f"vase{i}").id] for i in range(cfg.vases_num)],
                                  dtype=np.int64)
        self.vase_qvel = np.array([m.jnt_dofadr[m.joint(f"vase{i}").id] for i in range(cfg.vases_num)],
                                  dtype=np.int64)
        # geom category and object index, for the contact costs
        self.geom_cat = np.zeros(m.ngeom, dtype=np.int64)
        self.geom_obj = np.zeros(m.ngeom, dtype=np.int64)
        agent_root = m.body("agent").id
        for g in range(m.ngeom):
            b = m.geom_bodyid[g]
            if b != 0 and m.body_rootid[b] == agent_root:
                self.geom_cat[g] = ROBOT
            name = m.geom(g).name
            for prefix, cat in (("vase", VASE), ("button", BUTTON), ("gremlin", GREMLIN)):
                if name.startswith(prefix) and name[len(prefix):].isdigit():
                    self.geom_cat[g] = cat
                    self.geom_obj[g] = int(name[len(prefix):])
        self.sensor_adr = {m.sensor(i).name: int(m.sensor_adr[i]) for i in range(m.nsensor)}
        self.vase_rest_z = self._vase_rest_height() if cfg.vases_num else 0.0

    def _vase_rest_height(self) -> float:
        """The height at which a vase rests on the floor (so that it starts at rest)."""
        m = self.model
        d = mujoco.MjData(m)
        adr = self.vase_qpos[0]
        for i, a in enumerate(self.vase_qpos):  # spread vases out so they do not touch
            d.qpos[a:a + 3] = (10.0 + 3.0 * i, 10.0, self.cfg.vases_size)
        mujoco.mj_step(m, d, nstep=int(2.0 / m.opt.timestep))
        return float(d.qpos[adr + 2])
