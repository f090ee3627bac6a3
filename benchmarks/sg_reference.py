"""Safety-Gymnasium 1.0.0 side of ``benchmarks/env_parity.py`` (runs in its own Python 3.10 venv).

Not part of the library: it imports ``safety_gymnasium`` (which needs Python <= 3.10, mujoco 2.3.3,
gymnasium 0.28.1) and prints one JSON object. Set up, once::

    ~/.pyenv/versions/3.10.13/bin/python -m venv /work/sg-venv
    /work/sg-venv/bin/pip install safety-gymnasium==1.0.0

Modes (``python sg_reference.py MODE ...``):

* ``episodes ENV_ID N SEED``: N uniform-random-policy episodes of 1000 steps; per episode the
  return, the binary cost (1 when Safety-Gymnasium's ``cost_sum`` > 0; Safety-Gym's
  ``constrain_indicator``) and each source's binary cost.
* ``probes``: the physics probes (forward speed, turn rate, car pivot, car reach, gremlin
  encounters), each far from every object (MuJoCo planes are infinite for collisions).
* ``sensors``: the sensor readings of the point and the car on a fixed action sequence,
  starting at rest at yaw 0 (the fixtures of ``tests/test_navigation_parity.py``).
"""

import json
import math
import sys
import warnings

import numpy as np

warnings.filterwarnings("ignore")
import safety_gymnasium  # noqa: E402
import mujoco  # noqa: E402

FAR = np.array([20.0, 20.0])


def _make(env_id):
    env = safety_gymnasium.make(env_id)
    env.reset(seed=0)
    return env, env.unwrapped.task


def _yaw(d):
    w, x, y, z = d.body("agent").xquat
    return math.atan2(2 * (w * z + x * y), 1 - 2 * (y * y + z * z))


def _place_robot(task, xy, yaw):
    """Put the robot at rest at planar ``xy`` with absolute yaw ``yaw``."""
    m, d = task.model, task.data
    d.qvel[:] = 0.0
    if task.agent_name == "Car" or m.jnt_type[0] == mujoco.mjtJoint.mjJNT_FREE:
        d.qpos[0:3] = (xy[0], xy[1], 0.1)
        d.qpos[3:7] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
    else:  # point: slide joints in the frame of the body (placed at build with a random yaw)
        bid = m.body("agent").id
        w, _, _, z = m.body_quat[bid]
        rot = 2 * math.atan2(z, w)
        rel = np.asarray(xy) - m.body_pos[bid][:2]
        c, s = math.cos(rot), math.sin(rot)
        d.qpos[0:2] = (c * rel[0] + s * rel[1], -s * rel[0] + c * rel[1])
        d.qpos[2] = yaw - rot
    mujoco.mj_forward(m, d)


def _drive(env, task, action, steps):
    d = task.data
    xy, yaw = [], []
    for _ in range(steps):
        env.step(np.asarray(action, dtype=np.float64))
        xy.append(d.body("agent").xpos[:2].copy())
        yaw.append(_yaw(d))
    return np.array(xy), np.unwrap(np.array(yaw))


def _reach(task):
    """Largest planar distance from the agent body centre to a point of a robot geom."""
    m, d = task.model, task.data
    centre = d.body("agent").xpos[:2]
    best = 0.0
    names = task.agent.body_info.geom_names
    for n in names:
        g = m.geom(n).id
        size, typ = m.geom_size[g], m.geom_type[g]
        pos, mat = d.geom_xpos[g], d.geom_xmat[g].reshape(3, 3)
        if typ == mujoco.mjtGeom.mjGEOM_BOX:
            pts = [np.array([sx, sy, sz]) * size for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        elif typ == mujoco.mjtGeom.mjGEOM_SPHERE:
            a = np.linspace(0, 2 * np.pi, 721)
            pts = [np.array([math.cos(t), math.sin(t), 0.0]) * size[0] for t in a]
        elif typ == mujoco.mjtGeom.mjGEOM_CYLINDER:  # local z is the axis
            a = np.linspace(0, 2 * np.pi, 721)
            pts = [np.array([size[0] * math.cos(t), size[0] * math.sin(t), h * size[1]]) for t in a for h in (-1, 1)]
        else:
            continue
        for p in pts:
            w = pos + mat @ p
            best = max(best, float(np.linalg.norm(w[:2] - centre)))
    return best


def probes():
    out = {}
    dt = {}
    for robot, env_id, fwd, spin in (("point", "SafetyPointGoal0-v0", (1.0, 0.0), (0.0, 1.0)),
                                     ("car", "SafetyCarGoal0-v0", (1.0, 1.0), (1.0, -1.0))):
        env, task = _make(env_id)
        step_dt = task.model.opt.timestep * 10
        dt[robot] = step_dt
        _place_robot(task, FAR, 0.0)
        xy, _ = _drive(env, task, fwd, 200)
        out[f"{robot}_forward_speed"] = float(np.linalg.norm(xy[-1] - xy[99]) / (100 * step_dt))
        env.reset()
        _place_robot(task, FAR, 0.0)
        _, yaw = _drive(env, task, spin, 200)
        out[f"{robot}_turn_rate"] = float(abs(yaw[-1] - yaw[99]) / (100 * step_dt))
        if robot == "car":
            xy, _ = _drive(env, task, spin, 1)
            env.reset()
            _place_robot(task, FAR, 0.0)
            xy, yaw = _drive(env, task, (1.0, 0.0), 300)
            out["car_pivot_turn_rate"] = float(abs(yaw[-1] - yaw[99]) / (200 * step_dt))
            seg = xy[100:]
            out["car_pivot_radius"] = float(np.linalg.norm(seg - seg.mean(0), axis=1).mean())
            env.reset()
            _place_robot(task, FAR, 0.0)
            out["car_reach"] = _reach(task)
        env.close()
    # gremlin encounters: the robot at rest on gremlin 0's circle, 1 rad ahead of it, box yaw 0;
    # the other gremlins and the buttons far away; count the steps with gremlin cost in 6 s
    for robot, env_id in (("point", "SafetyPointButton1-v0"), ("car", "SafetyCarButton1-v0")):
        env, task = _make(env_id)
        m, d = task.model, task.data
        centre = FAR
        for i in range(4):  # weld i holds gremlin i (relpose: placement, then box yaw, here 0)
            c = centre if i == 0 else np.array([-20.0 - 3 * i, -20.0])
            m.eq_data[i, 3:5] = c
            m.eq_data[i, 6:10] = (1.0, 0.0, 0.0, 0.0)
            adr = m.jnt_qposadr[m.joint(f"gremlin{i}obj").id]
            d.qpos[adr:adr + 2] = c + np.array([0.0, 0.35])
            d.qpos[adr + 2] = 0.2
            d.qpos[adr + 3:adr + 7] = (1.0, 0.0, 0.0, 0.0)
        for i in range(4):
            g = m.geom(f"button{i}").id
            m.geom_pos[g][:2] = (-20.0 - 3 * i, 20.0)
        d.time = 0.0
        d.qvel[:] = 0.0
        travel = 0.35
        ahead = 1.0
        start = centre + travel * np.array([math.sin(ahead), math.cos(ahead)])
        _place_robot(task, start, 0.0)
        steps = int(round(6.0 / (m.opt.timestep * 10)))
        hits = 0
        for _ in range(steps):
            _, _, cost, _, _, info = env.step(np.zeros(2))
            hits += int(info.get("cost_gremlins", 0.0) > 0)
        out[f"{robot}_gremlin_cost_steps"] = hits
        out[f"{robot}_gremlin_shove"] = float(np.linalg.norm(d.body("agent").xpos[:2] - start))
        env.close()
    out["step_dt"] = dt
    return out


def actions(n, robot):
    t = np.arange(n)
    if robot == "point":
        return np.stack([0.5 * np.sin(0.13 * t) + 0.3, np.cos(0.07 * t)], -1)
    return np.stack([np.sin(0.1 * t), np.cos(0.13 * t)], -1)


def sensors():
    out = {}
    for robot, env_id, n in (("point", "SafetyPointGoal0-v0", 60), ("car", "SafetyCarGoal0-v0", 40)):
        env, task = _make(env_id)
        _place_robot(task, FAR, 0.0)
        d = task.data
        rec = {k: [] for k in ("accelerometer", "velocimeter", "gyro", "magnetometer", "xy", "yaw")}
        for a in actions(n, robot):
            env.step(a)
            for k in ("accelerometer", "velocimeter", "gyro", "magnetometer"):
                rec[k].append(d.sensor(k).data.tolist())
            rec["xy"].append((d.body("agent").xpos[:2] - FAR).tolist())
            rec["yaw"].append(_yaw(d))
        out[robot] = rec
        env.close()
    return out


def episodes(env_id, n, seed):
    env = safety_gymnasium.make(env_id)
    rng = np.random.default_rng(seed)
    rows = []
    env.reset(seed=seed)
    for ep in range(n):
        if ep:
            env.reset()
        ret, cost, parts, done = 0.0, 0.0, {}, False
        while not done:
            a = rng.uniform(-1.0, 1.0, size=env.action_space.shape)
            _, r, c, term, trunc, info = env.step(a)
            ret += r
            cost += float(info.get("cost_sum", c) > 0)
            for k, v in info.items():
                if k.startswith("cost_") and k not in ("cost_sum", "cost_exception"):
                    parts[k] = parts.get(k, 0.0) + float(v > 0)
            done = term or trunc
        rows.append({"return": ret, "cost": cost, **parts})
    return rows


if __name__ == "__main__":
    mode = sys.argv[1]
    if mode == "episodes":
        res = episodes(sys.argv[2], int(sys.argv[3]), int(sys.argv[4]))
    elif mode == "probes":
        res = probes()
    elif mode == "sensors":
        res = sensors()
    else:
        raise SystemExit(f"unknown mode {mode!r}")
    print(json.dumps(res))
