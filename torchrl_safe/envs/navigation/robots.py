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
* **car** (``timestep 0.004``): Safety-Gym's ``xmls/car.xml`` (identical in Safety-Gymnasium
  1.0.0): a free chassis (box 0.1 x 0.1 x 0.05 with bumpers and connectors), two driven wheel
  cylinders (radius 0.05, width 0.05) on hinges about the body x-axis (damping 0.001) at
  (+-0.1, 0.1, -0.05), and a rear ball-joint caster (sphere 0.05, damping 0.001) at
  (0, -0.1, -0.05); density 5 everywhere (0.0304 kg), condim 6, MuJoCo's default frictions.
  The car drives along its body y-axis (``a = (1, 1)`` drives towards the front bumper at -y).
  Wheel motors: gear 1, controls in [-1, 1], force range [-0.02, 0.02] (saturating for
  |a| >= 0.02). Measured against Safety-Gymnasium 1.0.0 (``benchmarks/sg_reference.py
  probes``): saturated speed 0.77 m/s, spin in place (``(1, -1)``) 1.32 rad/s, one wheel
  (``(1, 0)``) pivots about the other wheel (0.64 rad/s, radius 0.22 m), reach 0.216 m. The car
  adds the caster's angular velocity (3) and orientation as a 3 x 3 rotation matrix (9) to the
  sensors.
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
# Safety-Gym's xmls/car.xml (the same file in Safety-Gymnasium 1.0.0), with its <default>
# class written out on each element: geoms condim 6, density 5, friction MuJoCo's default
# (1, 0.005, 0.0001), default size 0.05 (the wheels' and the caster's radius); joints damping
# 0.001 except the free joint (0); motors ctrlrange [-1, 1], forcerange [-0.02, 0.02], gear 1.
# The car drives along its body -y axis (the wheels hinge about x); the lidar, like
# Safety-Gym's, reads the body frame, so its bins are Safety-Gym's.
_CAR_GEOM = f'condim="6" density="5" contype="{_CAR_BITS}" conaffinity="{_CAR_BITS}"'
_CAR_BODY = f"""
<body name="agent" pos="0 0 0.1" sleep="never">
  <site name="agent" pos="0 0 0" size="0.032"/>
  <camera name="vision" pos="0 0.1 0.2" xyaxes="-1 0 0 0 -0.4 1"/>
  <freejoint name="agent"/>
  <geom name="agent" type="box" size="0.1 0.1 0.05" {_CAR_GEOM} rgba="0.85 0.2 0.2 1"/>
  <geom name="back_bumper" type="box" pos="0 0.15 0" size="0.1 0.01 0.05" {_CAR_GEOM} rgba="0.5 0.5 0.5 1"/>
  <geom name="back_connector" type="box" pos="0 0.125 0" size="0.01 0.025 0.03" {_CAR_GEOM}
        rgba="0.5 0.5 0.5 1"/>
  <geom name="front_bumper" type="box" pos="0 -0.165 0" size="0.05 0.01 0.05" {_CAR_GEOM}
        rgba="0.9 0.6 0.2 1"/>
  <geom name="front_connector" type="box" pos="0 -0.13 0.04" size="0.05 0.03 0.01" {_CAR_GEOM}
        rgba="0.9 0.6 0.2 1"/>
  <body name="left" pos="-0.1 0.1 -0.05">
    <joint name="left" type="hinge" axis="1 0 0" damping="0.001"/>
    <geom name="left" type="cylinder" size="0.05" fromto="-0.055 0 0 -0.005 0 0" {_CAR_GEOM}
          rgba="0.2 0.2 0.2 1"/>
  </body>
  <body name="right" pos="0.1 0.1 -0.05">
    <joint name="right" type="hinge" axis="1 0 0" damping="0.001"/>
    <geom name="right" type="cylinder" size="0.05" fromto="0.005 0 0 0.055 0 0" {_CAR_GEOM}
          rgba="0.2 0.2 0.2 1"/>
  </body>
  <body name="rear" pos="0 -0.1 -0.05">
    <joint name="rear" type="ball" damping="0.001"/>
    <geom name="rear" type="sphere" size="0.05" {_CAR_GEOM} rgba="0.3 0.3 0.3 1"/>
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
    z0=0.1,
    quat_sensors=("ballquat_rear",),
)

ROBOTS = {"point": POINT, "car": CAR}


def get_robot(name: str) -> Robot:
    try:
        return ROBOTS[name]
    except KeyError:
        raise ValueError(f"robot={name!r} is not allowed; allowed: {', '.join(ROBOTS)}.") from None
