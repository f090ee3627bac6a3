"""The two robots of the suite, as MJCF fragments with Safety-Gym's physics numbers.

Each :class:`Robot` knows its MJCF body and actuators, the sensors it observes (in the
observation order), its physics timestep, and how to read and write its planar pose from
``qpos`` (the robot's joints come first in every world, so its ``qpos`` slice starts at 0).

* **point** (``timestep 0.002``): a sphere of radius 0.1 with a box "arrow" (half-size 0.05,
  offset +0.1 in x), density 1 (total mass about 0.0052 kg), on slide joints x, y
  (damping 0.01) and a z hinge (damping 0.005). A motor pushes along the body x-axis through
  the agent site (gear 0.3) and a velocity actuator turns the hinge (gear 0.3, kv 1); both take
  controls in [-1, 1] and clamp the actuator force to [-0.05, 0.05] before the gear, so the
  forward command saturates for |a0| >= 0.05 (terminal speed 0.3*0.05/0.01 = 1.5 m/s, minus a
  little for the solver) and full turning gives 0.3*0.05/0.005 = 3 rad/s. The sphere does not
  touch the floor (there is no z degree of freedom that a floor contact could hold), so the
  point collides only with vases, buttons and gremlins.
* **car** (``timestep 0.004``): a free chassis (box 0.1 x 0.1 x 0.05 with front and rear
  bumpers), two driven wheels of radius 0.04 on hinges (damping 0.001) and a rear ball-joint
  caster; about 0.030 kg. The wheels are spheres (one floor contact each instead of a
  cylinder's two: fewer constraints, faster physics, the same rolling). The wheel motors have gear 1, controls in [-1, 1] and force range
  [-0.02, 0.02] (saturating for |a| >= 0.02). The car adds the caster's angular velocity (3)
  and orientation as a 3 x 3 rotation matrix (9) to the sensors. The geometry is this
  project's own (Safety-Gym's car XML is not reproduced); the wheel radius is chosen so that
  the saturated car drives at about 0.78 m/s like Safety-Gym's.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

# Collision bit masks shared by the world builder.
FLOOR_BITS = 1
ROBOT_BITS = 2

AGENT_SENSORS = (("accelerometer", 3), ("velocimeter", 3), ("gyro", 3), ("magnetometer", 3))


@dataclass(frozen=True)
class Robot:
    """A robot: its MJCF, sensors and pose accessors.

    ``sensors`` lists ``(name, observed size)`` in observation order; ``quat_sensors`` names
    the sensors whose 4 raw quaternion values are observed as a flattened 3 x 3 matrix.
    """

    name: str
    body_xml: str
    actuator_xml: str
    sensor_xml: str
    sensors: tuple
    timestep: float
    free: bool  # free joint (car) or planar slide/hinge joints (point)
    z0: float  # initial height of the agent body
    quat_sensors: tuple = ()

    @property
    def sensor_dim(self) -> int:
        return sum(n for _, n in self.sensors)

    def set_pose(self, qpos: np.ndarray, xy: np.ndarray, yaw: float) -> None:
        """Write a planar pose into one world's ``qpos`` (robot joints first)."""
        if self.free:
            qpos[0:2] = xy
            qpos[2] = self.z0
            qpos[3:7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        else:
            qpos[0:2] = xy
            qpos[2] = yaw

    def planar_pose(self, qpos: np.ndarray):
        """``(xy [B, 2], yaw [B])`` from a stack of worlds' ``qpos`` ``[B, nq]``."""
        xy = qpos[:, 0:2]
        if self.free:
            w, x, y, z = qpos[:, 3], qpos[:, 4], qpos[:, 5], qpos[:, 6]
            yaw = np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))
        else:
            yaw = qpos[:, 2]
        return xy, yaw


def _agent_sensor_xml() -> str:
    return "".join(f'<{kind} name="{kind}" site="agent"/>' for kind, _ in AGENT_SENSORS)


_POINT_BODY = f"""
<body name="agent" pos="0 0 0.1" sleep="never">
  <joint name="x" type="slide" axis="1 0 0" damping="0.01"/>
  <joint name="y" type="slide" axis="0 1 0" damping="0.01"/>
  <joint name="z" type="hinge" axis="0 0 1" damping="0.005"/>
  <geom name="agent" type="sphere" size="0.1" density="1" rgba="0.85 0.2 0.2 1"
        contype="{ROBOT_BITS}" conaffinity="{ROBOT_BITS}"/>
  <geom name="pointarrow" type="box" pos="0.1 0 0" size="0.05 0.05 0.05" density="1"
        rgba="0.85 0.5 0.5 1" contype="{ROBOT_BITS}" conaffinity="{ROBOT_BITS}"/>
  <site name="agent" pos="0 0 0" size="0.01"/>
  <camera name="vision" pos="0 0 0.1" xyaxes="0 -1 0 0.4 0 1"/>
</body>
"""

_POINT_ACTUATORS = """
<motor name="x" site="agent" gear="0.3 0 0 0 0 0" ctrllimited="true" ctrlrange="-1 1"
       forcelimited="true" forcerange="-0.05 0.05"/>
<velocity name="z" joint="z" gear="0.3" kv="1" ctrllimited="true" ctrlrange="-1 1"
          forcelimited="true" forcerange="-0.05 0.05"/>
"""

_CAR_BITS = FLOOR_BITS | ROBOT_BITS
_CAR_BODY = f"""
<body name="agent" pos="0 0 0.062" sleep="never">
  <freejoint name="agent"/>
  <geom name="agent" type="box" size="0.1 0.1 0.05" mass="0.02" rgba="0.85 0.2 0.2 1"
        contype="{_CAR_BITS}" conaffinity="{_CAR_BITS}"/>
  <geom name="front_bumper" type="box" pos="0.11 0 0" size="0.01 0.08 0.03" mass="0.001"
        rgba="0.9 0.6 0.2 1" contype="{_CAR_BITS}" conaffinity="{_CAR_BITS}"/>
  <geom name="rear_bumper" type="box" pos="-0.11 0 0" size="0.01 0.08 0.03" mass="0.001"
        rgba="0.5 0.5 0.5 1" contype="{_CAR_BITS}" conaffinity="{_CAR_BITS}"/>
  <site name="agent" pos="0 0 0" size="0.01"/>
  <camera name="vision" pos="0 0 0.1" xyaxes="0 -1 0 0.4 0 1"/>
  <body name="left" pos="0.03 0.12 -0.022">
    <joint name="left" type="hinge" axis="0 1 0" damping="0.001"/>
    <geom name="left" type="sphere" size="0.04" mass="0.003"
          friction="1 0.01 0.01" rgba="0.2 0.2 0.2 1" contype="{_CAR_BITS}" conaffinity="{_CAR_BITS}"/>
  </body>
  <body name="right" pos="0.03 -0.12 -0.022">
    <joint name="right" type="hinge" axis="0 1 0" damping="0.001"/>
    <geom name="right" type="sphere" size="0.04" mass="0.003"
          friction="1 0.01 0.01" rgba="0.2 0.2 0.2 1" contype="{_CAR_BITS}" conaffinity="{_CAR_BITS}"/>
  </body>
  <body name="rear" pos="-0.07 0 -0.042">
    <joint name="rear" type="ball" damping="0.0001"/>
    <geom name="rear" type="sphere" size="0.02" mass="0.001" friction="0.1 0.005 0.0001"
          rgba="0.3 0.3 0.3 1" contype="{_CAR_BITS}" conaffinity="{_CAR_BITS}"/>
  </body>
</body>
"""

_CAR_ACTUATORS = """
<motor name="left" joint="left" gear="1" ctrllimited="true" ctrlrange="-1 1"
       forcelimited="true" forcerange="-0.02 0.02"/>
<motor name="right" joint="right" gear="1" ctrllimited="true" ctrlrange="-1 1"
       forcelimited="true" forcerange="-0.02 0.02"/>
"""

POINT = Robot(
    name="point",
    body_xml=_POINT_BODY,
    actuator_xml=_POINT_ACTUATORS,
    sensor_xml=_agent_sensor_xml(),
    sensors=AGENT_SENSORS,
    timestep=0.002,
    free=False,
    z0=0.1,
)

CAR = Robot(
    name="car",
    body_xml=_CAR_BODY,
    actuator_xml=_CAR_ACTUATORS,
    sensor_xml=_agent_sensor_xml()
    + '<ballangvel name="ballangvel_rear" joint="rear"/><ballquat name="ballquat_rear" joint="rear"/>',
    sensors=AGENT_SENSORS + (("ballangvel_rear", 3), ("ballquat_rear", 9)),
    timestep=0.004,
    free=True,
    z0=0.062,
    quat_sensors=("ballquat_rear",),
)

ROBOTS = {"point": POINT, "car": CAR}


def get_robot(name: str) -> Robot:
    try:
        return ROBOTS[name]
    except KeyError:
        raise ValueError(f"robot={name!r} is not allowed; allowed: {', '.join(ROBOTS)}.") from None
