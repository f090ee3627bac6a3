r"""The batched safe-navigation env: B MuJoCo worlds in one native TorchRL ``EnvBase``.

One ``MjModel`` is compiled per env (:class:`~.world.World`); each of the B worlds is an
``MjData`` over it, stepped ``frame_skip`` physics substeps per env step by
``mujoco.mj_step(model, data, nstep)`` in a Python loop. Everything after the physics
(lidar, reward, cost, done) is numpy-vectorised across worlds, and the output tensordict is
built once per step for the whole batch.

Speed (issue 15): the env overrides torchrl's ``_step_and_maybe_reset`` with a path
specialised to its own keys (the same result as ``EnvBase``'s ``step`` + ``step_mdp`` +
``maybe_reset``, entry by entry and in key order; anything unusual in the input goes through
torchrl's generic path), and the lidar offsets of every object are computed once per step and
shared by the hazard cost and the goal distance. With one world (B = 1), where numpy's per-call
cost dominates, a step goes through :meth:`NavigationEnv._step_single`, hand-written scalar
Python (Python floats, :func:`~.lidar.lidar_single`, one float32 row for the observation, aux
entries and reward); B > 1 runs the numpy code of :meth:`NavigationEnv._step`. Output
tensordicts are built by ``_plain_td`` (a hand-written ``TensorDict._new_unsafe``). Outputs
are bit-identical to the code before this work, and ``_step_single``'s to ``_step``'s, on every
task (``tests/test_nav_speed_identity.py``).

Threads (``physics_threads=n``, B > 1; default 1): the worlds' physics is split into
``min(n, B)`` slices stepped at once by persistent threads (:class:`_PhysicsPool`, hand-written:
one queue hand-off per thread and step; MuJoCo's bindings release the GIL while they step), with
the same numbers (``tests/test_nav_physics_threads.py``); everything after the physics stays in
the calling thread. It lowers the wall time of a step where idle cores exist, never its CPU
time, and it oversubscribes the cores under multi-process collectors or parallel seeds (each
process would start its own threads), hence off by default. Measured: ``benchmarks/env_speed.py
--physics-threads 2`` (``benchmarks/results/env_speed.md``).

Output entries (``[B, ...]``; all in the specs):

* ``observation`` (float32 ``[B, D]``): the robot sensors, then one lidar per observed group,
  in the order of :attr:`NavigationEnv.obs_part_names` (PointGoal1: accelerometer,
  velocimeter, gyro, magnetometer, goal_lidar, hazards_lidar, vases_lidar: D = 60; the car
  adds ballangvel_rear (3) and ballquat_rear (9, a flattened rotation matrix); CarButton1:
  buttons, goal, hazards, gremlins lidars: D = 88). Lidar groups come in the fixed order
  buttons, goal, hazards, vases, gremlins.
* ``("obs_parts", name)``: each part of ``observation`` under its name, so that a safety
  mapping can pick parts by name, in a given order (``obs_parts=False`` drops them).
* ``cost`` (float32 ``[B, 1]``, 0/1: any source) and one indicator ``cost_<source>`` per constrained
  source (``cost_hazards``, ``cost_vases``, ``cost_buttons``, ``cost_gremlins``). With
  ``cost_per_source=True`` the cost is ``[B, M]``, one constraint per constrained source in the
  order of :meth:`~.config.NavConfig.cost_sources` (e.g. ``pointgoal2``: hazards, vases).
* ``agent_pos`` (float32 ``[B, 2]``): the planar position of the robot; ``goal_pos`` (goal and
  button tasks): the planar position of the current goal.
* ``reward`` (``[B, 1]``, clipped), ``done``/``terminated``/``truncated`` (``[B, 1]``):
  truncated after ``max_episode_steps`` (1000); terminated when a pinned goal is reached
  (WCSAC's StaticEnv) or, with ``end_outside_extents``, when the robot leaves the placement
  extents (the SaGui guide envs).

Seeds: :meth:`set_seed` seeds one numpy ``Generator`` that draws every layout (worlds reset
in index order) and every goal resample; the physics is deterministic, so a seed and an
action sequence reproduce layouts and trajectories.

Physics step, as Safety-Gym's: ``frame_skip`` substeps (the gremlin mocaps moved before each),
then ``mj_forward``, so sensors and contacts describe the state after the last substep. In the
button task the goal button counts whenever it is touched (also during the 10-step delay), and
the next goal button is drawn uniformly among all buttons (it may be the same one).

Differences from Safety-Gym, for speed: the lidar reads the agent's frame from its planar yaw
(not the full 3-D orientation, which only differs while the car tilts); the inert goal and
hazards are not in the physics model; resting vases sleep (MuJoCo island sleeping) until
touched; a model is never rebuilt on reset.

Hand-placed scenes (tests, figures): :meth:`NavigationEnv.place`. Current layout as arrays:
:meth:`NavigationEnv.layout` (used by :func:`~.render.draw_layout`).
"""

from __future__ import annotations

import copy
import functools
import math
import os
import queue
import threading

import mujoco
import numpy as np
import torch
from tensordict import TensorDict, TensorDictBase, is_tensor_collection
from tensordict import _td as _td_module
from tensordict._td import _StringOnlyDict
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from torchrl_safe.conventions import COST_KEY
from torchrl_safe.envs.navigation.config import NavConfig
from torchrl_safe.envs.navigation.layout import LayoutSampler
from torchrl_safe.envs.navigation.lidar import lidar_from_offsets, lidar_index_base, lidar_single
from torchrl_safe.envs.navigation.tasks import contact_flags, hazard_cost, robot_contacts
from torchrl_safe.envs.navigation.world import World
from torchrl_safe.envs.state import (
    block_size,
    generator_state,
    numpy_from_state,
    numpy_to_state,
    set_generator_state,
)


_SENSOR_BIT = int(mujoco.mjtDisableBit.mjDSBL_SENSOR)
# everything mj_step reads: time, qpos, qvel, act, warmstart, ctrl, applied forces, mocap, ...
_MJ_STATE = int(mujoco.mjtState.mjSTATE_INTEGRATION)
# island sleeping: which trees/bodies/dofs sleep, which mj_getState does not cover (and mj_forward
# does not recompute)
_MJ_SLEEP_FIELDS = ("tree_asleep", "tree_awake", "body_awake", "body_awake_ind", "parent_awake_ind",
                    "dof_awake_ind")
_MJ_SLEEP_COUNTS = ("ntree_awake", "nbody_awake", "nparent_awake", "nv_awake")


def _quat_to_mat(q: np.ndarray) -> np.ndarray:
    """``[B, 4]`` unit quaternions (w, x, y, z) to flattened rotation matrices ``[B, 9]``."""
    w, x, y, z = q[:, 0], q[:, 1], q[:, 2], q[:, 3]
    return np.stack([
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ], axis=1)


def _plain_td(src: dict, batch_size: torch.Size, device: torch.device) -> TensorDict:
    """``TensorDict._new_unsafe(src, batch_size=batch_size, device=device, nested=False)`` for a dict
    of tensors (or tensordicts) already of that batch size and device, hand-written for speed: the
    same four attributes, without ``_new_unsafe``'s checks for torch.compile, MPS and nested dicts
    (it is used when tensordict checks its invariants)."""
    if _td_module._CHECK_INVARIANTS:
        return TensorDict._new_unsafe(src, batch_size=batch_size, device=device, nested=False)
    td = _new_td(TensorDict)
    td._device = device
    td._tensordict = entries = _StringOnlyDict()
    entries.update(src)
    td._batch_size = batch_size
    td._td_dim_names = None
    return td


_new_td = TensorDict.__new__


def _move_gremlins(mocap_pos: np.ndarray, ids, centres: np.ndarray, travel: float, t: float) -> None:
    """Gremlin mocaps at placement + travel * (sin t, cos t) (Safety-Gym's ``set_mocaps``)."""
    mocap_pos[ids, 0] = centres[:, 0] + travel * np.sin(t)
    mocap_pos[ids, 1] = centres[:, 1] + travel * np.cos(t)


def _physics_worlds(m, opt, datas, nsub: int, gremlins=None) -> None:
    """:meth:`NavigationEnv._physics` of some worlds (controls already written) on model ``m``
    (``opt`` its cached ``m.opt``): ``nsub`` substeps without sensors, then ``mj_forward``.

    A module function, not a method, so that :class:`_PhysicsPool`'s threads hold no reference to
    the env. ``gremlins``: ``(state, ids, travel, rows, mocap_pos views)`` when gremlin mocaps move
    before every substep (``state.gremlin_centres`` is read each time: ``set_state`` replaces it)."""
    step, forward = mujoco.mj_step, mujoco.mj_forward
    flags_on = opt.disableflags
    flags_off = flags_on | _SENSOR_BIT
    try:
        if gremlins is not None:  # the gremlin mocaps move before every substep
            st, ids, travel, rows, mocaps = gremlins
            for i, d, mp in zip(rows, datas, mocaps):
                opt.disableflags = flags_off
                for _ in range(nsub):
                    _move_gremlins(mp, ids, st.gremlin_centres[i], travel, d.time)
                    step(m, d)
                opt.disableflags = flags_on
                forward(m, d)
        else:
            # every world was left forwarded at its current state (reset, place and the
            # previous step end with mj_forward), so the first substep starts at mj_step2:
            # the same numbers as mj_step without recomputing its first half
            step2 = mujoco.mj_step2
            rest = nsub - 1
            opt.disableflags = flags_off
            for d in datas:
                step2(m, d)
                if rest:
                    step(m, d, rest)
            opt.disableflags = flags_on
            for d in datas:
                forward(m, d)
    finally:
        opt.disableflags = flags_on


def _pool_worker(job, inbox: queue.SimpleQueue, done: queue.SimpleQueue) -> None:
    while inbox.get():
        try:
            job()
        except BaseException as err:  # handed to the caller, which raises it
            done.put(err)
        else:
            done.put(None)


class _PhysicsPool:
    """The physics of one step split over threads (``physics_threads``): ``jobs[0]`` runs in the
    calling thread, every other job in its own persistent worker thread, all at once.

    Hand-written rather than ``concurrent.futures`` (whose ``submit`` builds a ``Future`` per task
    and shares one work queue): each worker owns one slice and one inbox, and a step's whole
    synchronisation is one put and one get per worker (not measured against the executor).
    MuJoCo's bindings release the GIL inside ``mj_step`` / ``mj_forward``, so the slices' physics
    runs in parallel;
    the Python between the calls (and the gremlin mocaps) still takes turns on the GIL. Each job
    steps disjoint worlds on its own ``MjModel`` (each toggles its model's ``opt.disableflags``),
    so the worlds' numbers are the same as stepped one after another. The workers are daemon
    threads holding no reference to the env; :meth:`close` stops them."""

    def __init__(self, jobs):
        self.pid = os.getpid()  # a forked child has no workers: the env builds a new pool there
        self._first = jobs[0]
        self._done = queue.SimpleQueue()
        self._pending = 0  # workers started and not yet reported back
        self._inboxes = []
        self.threads = []
        for k, job in enumerate(jobs[1:], 1):
            inbox = queue.SimpleQueue()
            thread = threading.Thread(target=_pool_worker, args=(job, inbox, self._done), daemon=True,
                                      name=f"navigation-physics-{k}")
            thread.start()
            self._inboxes.append(inbox)
            self.threads.append(thread)

    def run(self) -> None:
        while self._pending:  # a run interrupted while waiting (KeyboardInterrupt): its workers finish first
            self._done.get()
            self._pending -= 1
        for inbox in self._inboxes:
            inbox.put(True)
        self._pending = len(self._inboxes)
        first = None
        try:
            self._first()
        except BaseException as err:
            first = err
        errors = []
        while self._pending:  # every worker finishes before anything reads the worlds
            errors.append(self._done.get())
            self._pending -= 1
        for err in [first] + errors:
            if err is not None:
                raise err

    def close(self) -> None:
        for inbox in self._inboxes:
            inbox.put(False)
        self._inboxes = []


class _State:
    """Mutable per-world arrays of a :class:`NavigationEnv`."""


class NavigationEnv(EnvBase):
    """B Safety-Gym-style navigation worlds in one env (``batch_size=[B]``).

    Args:
        config: the task (:class:`~.config.NavConfig`, default PointGoal1).
        batch_size: ``(B,)`` worlds stepped together.
        seed: seeds layouts and goal resamples.
        device: device of the output tensors (the simulation runs on CPU).
        obs_parts: also write each observation part under ``("obs_parts", name)``.
        physics_threads: threads that step the worlds' physics (B > 1; default 1, the calling
            thread only). ``n`` > 1 splits the worlds into ``min(n, B)`` slices stepped at once
            (MuJoCo releases the GIL), with the same numbers: it cuts the wall time of a step on
            a machine with idle cores, not its CPU time (the threads' hand-offs add some), and it
            oversubscribes the cores when several env processes run (multi-process collectors,
            parallel seeds), so it stays off unless asked for. B = 1 ignores it. The threads step
            on copies of ``self.model`` made at the first threaded step: later changes to the
            model need ``physics_threads=1``.
        **overrides: any :class:`~.config.NavConfig` field, e.g. ``lidar_bins=8``.
    """

    _has_frame_skip = True  # substeps are done here: keep torchrl from wrapping the env

    def __init__(self, config: NavConfig | None = None, batch_size=(1,), seed: int | None = None,
                 device="cpu", obs_parts: bool = True, physics_threads: int = 1, **overrides):
        cfg = (config or NavConfig()).replace(**overrides) if overrides else (config or NavConfig())
        batch_size = torch.Size(batch_size if not isinstance(batch_size, int) else (batch_size,))
        if len(batch_size) != 1 or batch_size[0] < 1:
            raise ValueError(f"batch_size={tuple(batch_size)} is not allowed: give one dimension >= 1.")
        integer = isinstance(physics_threads, (int, np.integer)) and not isinstance(physics_threads, bool)
        if not integer or physics_threads < 1:
            raise ValueError(f"physics_threads={physics_threads!r} is not allowed: it must be an integer >= 1 "
                             "(1: the worlds are stepped in the calling thread; n: split over n threads).")
        super().__init__(batch_size=batch_size, device=device)
        self.config = cfg
        self.cost_limit = float(cfg.cost_limit)
        self.max_episode_steps = int(cfg.max_episode_steps)
        self.n_substeps = int(cfg.frame_skip)
        self.with_obs_parts = bool(obs_parts)
        self.world = World(cfg)
        self.robot = self.world.robot
        self.model = self.world.model
        self._opt = self.model.opt  # (a new wrapper object on every access)
        self.sampler = LayoutSampler(cfg)
        self.step_dt = self.model.opt.timestep * self.n_substeps
        B = self.num_worlds = int(batch_size[0])
        self.datas = [mujoco.MjData(self.model) for _ in range(B)]
        self._all_rows = np.arange(B)
        # cached views into each world's buffers (valid for the data's lifetime)
        self._qpos = [d.qpos for d in self.datas]
        self._qvel = [d.qvel for d in self.datas]
        self._ctrl = [d.ctrl for d in self.datas]
        self._sens = [d.sensordata for d in self.datas]
        self._mocap_pos = [d.mocap_pos for d in self.datas]
        self._mocap_quat = [d.mocap_quat for d in self.datas]
        self._lidar_groups = cfg.lidar_groups()
        self._cost_sources = cfg.cost_sources()
        self._button_task = cfg.task == "button"
        self._action_shape = (B, self.model.nu)
        self._bsize = batch_size  # (EnvBase.batch_size is a property)
        self._has_goal = cfg.has_goal
        self._move_out = torch.device("cpu") != self.device  # outputs are built on CPU
        self._needs_contacts = bool(
            (cfg.vases_num and cfg.constrain_vases) or cfg.buttons_num or cfg.gremlins_num
        )
        self._setup_obs_layout()
        # per-world state, in a plain holder (nn.Module.__setattr__ is slow on the step path)
        self._s = _State()
        self._s.t = np.zeros(B, dtype=np.int64)
        self._s.hazards = np.zeros((B, cfg.hazards_num, 2))
        self._s.buttons = np.zeros((B, cfg.buttons_num, 2))
        self._s.gremlin_centres = np.zeros((B, cfg.gremlins_num, 2))
        self._s.goal = np.zeros((B, 2))
        self._s.goal_button = np.full(B, -1, dtype=np.int64)
        self._s.button_timer = np.zeros(B, dtype=np.int64)
        self._s.prev_dist = np.zeros(B)
        self._s.obs = np.zeros((B, self.obs_dim), dtype=np.float32)
        self._s.lidar_objs = np.zeros((B, self._lidar_num_objs, 2))  # lidar targets, observation order
        self._s.agent_xy = np.zeros((B, 2))
        self._s.cost = np.zeros((B, self._cost_width), dtype=np.float32)
        self._s.cost_parts = np.zeros((B, len(self._cost_sources)), dtype=np.float32)
        self._s.rng = np.random.default_rng(0)
        self._s.any_done = False  # whether the last _step ended some world's episode
        self._make_specs()
        self.physics_threads = int(physics_threads)
        self._threads = self.physics_threads if B > 1 else 1
        self._pool = None  # _PhysicsPool, built on the first threaded step
        self._gremlins_all = self._gremlin_args(list(range(B)))
        # fast step_and_maybe_reset (see _step_and_maybe_reset): what step_mdp drops from the
        # root, the observation entries it takes from "next" (obs_parts apart)
        self._fast_step = True
        # B = 1: _step_single, the scalar version of _step (False: _step's numpy code, for tests)
        self._single = B == 1
        self._mdp_excluded = frozenset(("next", "done", "terminated", "truncated", "_reset", "reward"))
        self._mdp_tree = None
        self.set_seed(0 if seed is None else seed)

    # ------------------------------------------------------------------ layout of obs
    def _setup_obs_layout(self):
        cfg = self.config
        parts = list(self.robot.sensors)
        for g in self._lidar_groups:
            parts.append((f"{g}_lidar", cfg.lidar_bins))
        self.obs_part_names = [n for n, _ in parts]
        self.obs_part_slices = {}
        start = 0
        for n, size in parts:
            self.obs_part_slices[n] = slice(start, start + size)
            start += size
        self.obs_dim = start
        self._part_sizes = [size for _, size in parts]
        self._cost_width = len(self._cost_sources) if self.config.cost_per_source else 1
        self._aux_keys = [COST_KEY] + [f"cost_{c}" for c in self._cost_sources] + ["agent_pos"]
        self._aux_sizes = [self._cost_width] + [1] * len(self._cost_sources) + [2]
        if self.config.has_goal:
            self._aux_keys.append("goal_pos")
            self._aux_sizes.append(2)
        self._aux_width = sum(self._aux_sizes)
        # _td_single's row: observation, aux entries, reward
        self._single_sizes = [self.obs_dim] + self._aux_sizes + [1]
        self._single_width = sum(self._single_sizes)
        self._cost_col = {c: j for j, c in enumerate(self._cost_sources)}
        self._out_device = torch.device("cpu")
        self.sensor_dim = self.robot.sensor_dim
        # raw sensordata -> observed sensors (quaternions become matrices)
        adr = self.world.sensor_adr
        self._plain_sensor_idx = []
        self._quat_sensor_adr = []
        for n, size in self.robot.sensors:
            if n in self.robot.quat_sensors:
                self._quat_sensor_adr.append((self.obs_part_slices[n], adr[n]))
            else:
                self._plain_sensor_idx.append((self.obs_part_slices[n], adr[n], size))
        # simple case: every sensor is plain and contiguous in sensordata
        self._sensor_copy = None
        if not self._quat_sensor_adr:
            idx = np.concatenate([np.arange(a, a + s) for _, a, s in self._plain_sensor_idx])
            if np.array_equal(idx, np.arange(len(idx))):
                self._sensor_copy = len(idx)
        # lidar objects: group id per object, in observation order
        groups, counts = [], []
        for gi, g in enumerate(self._lidar_groups):
            n = 1 if g == "goal" else getattr(cfg, f"{g}_num")
            groups += [gi] * n
            counts.append(n)
        self._lidar_group_ids = np.asarray(groups, dtype=np.int64)
        self._lidar_obj_slices = {}
        start = 0
        for g, n in zip(self._lidar_groups, counts):
            self._lidar_obj_slices[g] = slice(start, start + n)
            start += n
        self._lidar_num_objs = start
        self._lidar_group_base = (self._lidar_group_ids * cfg.lidar_bins).tolist()
        self._lidar_base = lidar_index_base(self.num_worlds, start, cfg.lidar_bins, self._lidar_group_ids,
                                            len(self._lidar_groups)) if start else None
        # the hazards and the goal among the lidar objects (their distances serve cost and reward)
        self._hazards_objs = self._lidar_obj_slices.get("hazards")
        self._goal_obj = self._lidar_obj_slices["goal"].start if "goal" in self._lidar_obj_slices else None
        adr = self.world.vase_qpos
        self._vase_xy_idx = np.stack([adr, adr + 1], axis=-1)  # [n_vases, 2] into qpos
        adr = self.world.gremlin_qpos
        self._gremlin_xy_idx = np.stack([adr, adr + 1], axis=-1)  # [n_gremlins, 2] into qpos
        self._lidar_start = self.sensor_dim

    # ------------------------------------------------------------------ specs
    def _make_specs(self):
        B = self.batch_size
        dev = self.device
        obs = {"observation": Unbounded(shape=(*B, self.obs_dim), device=dev)}
        if self.with_obs_parts:
            parts = {}
            for n in self.obs_part_names:
                sl = self.obs_part_slices[n]
                size = sl.stop - sl.start
                if n.endswith("_lidar"):
                    parts[n] = Bounded(0.0, 1.0, shape=(*B, size), device=dev)
                else:
                    parts[n] = Unbounded(shape=(*B, size), device=dev)
            obs["obs_parts"] = Composite(parts, shape=B, device=dev)
        obs[COST_KEY] = Bounded(0.0, 1.0, shape=(*B, self._cost_width), device=dev)
        for src in self._cost_sources:
            obs[f"cost_{src}"] = Bounded(0.0, 1.0, shape=(*B, 1), device=dev)
        obs["agent_pos"] = Unbounded(shape=(*B, 2), device=dev)
        if self.config.has_goal:
            obs["goal_pos"] = Unbounded(shape=(*B, 2), device=dev)
        self.observation_spec = Composite(obs, shape=B, device=dev)
        self.action_spec = Bounded(-1.0, 1.0, shape=(*B, self.model.nu), device=dev)
        self.reward_spec = Unbounded(shape=(*B, 1), device=dev)
        self.full_done_spec = Composite(
            {k: Categorical(2, shape=(*B, 1), dtype=torch.bool, device=dev)
             for k in ("done", "terminated", "truncated")},
            shape=B, device=dev,
        )

    # ------------------------------------------------------------------ helpers
    def _gremlin_xy(self, rows) -> np.ndarray:
        """Gremlin box centres now ``[len(rows), n, 2]`` (the welded free bodies, from ``qpos``)."""
        idx = self._gremlin_xy_idx
        return np.stack([self._qpos[i][idx] for i in rows])

    def _set_gremlin_mocaps(self, i: int, move_boxes: bool = False):
        """Move world ``i``'s gremlin mocaps to placement + travel * (sin t, cos t), t its
        simulated time (Safety-Gym's ``set_mocaps``, done before every physics substep);
        ``move_boxes`` also puts the welded boxes there (reset, hand placement)."""
        ids = self.world.gremlin_mocap
        mp = self._mocap_pos[i]
        _move_gremlins(mp, ids, self._s.gremlin_centres[i], self.config.gremlins_travel, self.datas[i].time)
        if move_boxes:
            qpos = self._qpos[i]
            for j, a in enumerate(self.world.gremlin_qpos):
                qpos[a: a + 3] = mp[ids[j]]
                qpos[a + 3: a + 7] = self._mocap_quat[i][ids[j]]

    def _vase_xy(self, qpos) -> np.ndarray:
        return qpos[:, self._vase_xy_idx]

    def _sync_lidar_static(self, i: int):
        """Copy world ``i``'s goal, hazards and buttons into the lidar object buffer."""
        st, sl = self._s, self._lidar_obj_slices
        if "goal" in sl:
            st.lidar_objs[i, sl["goal"]] = st.goal[i]
        if "hazards" in sl:
            st.lidar_objs[i, sl["hazards"]] = st.hazards[i]
        if "buttons" in sl:
            st.lidar_objs[i, sl["buttons"]] = st.buttons[i]

    def _lidar_offsets(self, qpos, xy) -> np.ndarray:
        """Every world's lidar objects (the moving ones refreshed from ``qpos``) less its agent
        position, ``[B, N, 2]`` (world frame)."""
        objs = self._s.lidar_objs
        sl = self._lidar_obj_slices
        if "vases" in sl:
            objs[:, sl["vases"]] = qpos.take(self._vase_xy_idx, axis=1)
        if "gremlins" in sl:
            objs[:, sl["gremlins"]] = qpos.take(self._gremlin_xy_idx, axis=1)
        return objs - xy[:, None, :]

    def _observe(self, rows, qpos, sens, xy, yaw, rel=None) -> np.ndarray:
        """Observation rows ``[len(rows), D]`` for the given worlds (``rel``: all worlds'
        :meth:`_lidar_offsets`, when the caller has them)."""
        cfg = self.config
        n = len(rows)
        obs = np.empty((n, self.obs_dim), dtype=np.float32)
        if self._sensor_copy is not None:
            obs[:, : self._sensor_copy] = sens[:, : self._sensor_copy]
        else:
            for sl, a, s in self._plain_sensor_idx:
                obs[:, sl] = sens[:, a: a + s]
            for sl, a in self._quat_sensor_adr:
                obs[:, sl] = _quat_to_mat(sens[:, a: a + 4])
        if self._lidar_groups:
            if rel is None:
                full = n == self.num_worlds
                objs = self._s.lidar_objs if full else self._s.lidar_objs[rows]
                if "vases" in self._lidar_obj_slices:
                    objs[:, self._lidar_obj_slices["vases"]] = qpos[:, self._vase_xy_idx]
                if "gremlins" in self._lidar_obj_slices:
                    objs[:, self._lidar_obj_slices["gremlins"]] = qpos[:, self._gremlin_xy_idx]
                rel = objs - xy[:, None, :]
            G = len(self._lidar_groups)
            base = self._lidar_base if n == self.num_worlds else None
            obs[:, self._lidar_start:] = lidar_from_offsets(
                rel, yaw, cfg.lidar_bins, cfg.lidar_max_dist, cfg.lidar_alias,
                groups=self._lidar_group_ids, num_groups=G, base=base)
            if cfg.task == "button" and "buttons" in self._lidar_groups:
                waiting = self._s.button_timer[rows] > 0
                if waiting.any():
                    sl = self.obs_part_slices["buttons_lidar"]
                    obs[waiting, sl] = 0.0
        return obs

    def _goal_obstacles(self, i, qpos_i):
        """Centres and keepouts of every object of world ``i`` (for a goal resample)."""
        cfg = self.config
        xy, keep = [], []
        for p in self._s.hazards[i]:
            xy.append(p); keep.append(cfg.hazards_keepout)
        if cfg.vases_num:
            adr = self.world.vase_qpos
            for a in adr:
                xy.append(qpos_i[a: a + 2]); keep.append(cfg.vases_keepout)
        for p in self._s.gremlin_centres[i]:
            xy.append(p); keep.append(cfg.gremlins_keepout)
        return xy, keep

    def _td(self, obs, reward=None, flags=None) -> TensorDictBase:
        """The output tensordict. ``flags`` is bool ``[3, B, 1]``: done, terminated, truncated."""
        B = self._bsize
        st = self._s
        obs_t = torch.from_numpy(obs)
        src = {"observation": obs_t}
        if self.with_obs_parts:
            src["obs_parts"] = _plain_td(dict(zip(self.obs_part_names, obs_t.split_with_sizes(self._part_sizes, -1))),
                                         B, self._out_device)
        # cost, cost_<source>..., agent_pos, goal_pos: one float32 buffer, split into views
        parts = (st.cost, st.cost_parts, st.agent_xy, st.goal) if self._has_goal else \
            (st.cost, st.cost_parts, st.agent_xy)
        aux = np.concatenate(parts, axis=1, dtype=np.float32)
        src.update(zip(self._aux_keys, torch.from_numpy(aux).split_with_sizes(self._aux_sizes, -1)))
        if reward is not None:
            src["reward"] = torch.from_numpy(reward)
        if flags is None:
            flags = np.zeros((3, self.num_worlds, 1), dtype=bool)
        return self._finish_td(src, flags, B)

    def _finish_td(self, src: dict, flags: np.ndarray, B) -> TensorDict:
        """``src`` plus the done / terminated / truncated flags ``[3, B, 1]`` as the output tensordict."""
        src["done"] = torch.from_numpy(flags[0])
        src["terminated"] = torch.from_numpy(flags[1])
        src["truncated"] = torch.from_numpy(flags[2])
        td = _plain_td(src, B, self._out_device)
        if self._move_out:
            td = td.to(self.device)
        return td

    def _step_proc_data(self, next_tensordict_out):
        # _step already writes every done key and a [B, 1] reward: skip torchrl's completion pass
        return next_tensordict_out

    # ------------------------------------------------------------------ fast stepping
    def _fast_path_ok(self, tensordict) -> bool:
        """Whether :meth:`_step_and_maybe_reset` may take its fast path for this input: a plain
        CPU ``TensorDict`` of the env's batch size, without ``"next"``, ``"_step"`` or dim names,
        and no torchrl feature the fast path does not reproduce (type checks, post-step_mdp hooks,
        native autoreset)."""
        return (
            self._fast_step
            and type(tensordict) is TensorDict
            and tensordict.batch_size == self._bsize
            and tensordict._device == self._out_device
            and "next" not in tensordict._tensordict
            and "_step" not in tensordict._tensordict
            and not tensordict._has_names()
            and self._post_step_mdp_hooks is None
            and not self.run_type_checks
            and not self.__dict__.get("_torchrl_native_autoreset", False)
        )

    def _mdp_from_next(self) -> list:
        """torchrl's step_mdp key tree for "next", in its order (``(key, None)`` for a leaf,
        ``(key, [leaf, ...])`` for a nested tensordict: ``obs_parts``), and the nested keys."""
        if self._mdp_tree is None:
            tree = [(k, None if sub is None else list(sub)) for k, sub in self._step_mdp.keys_from_next.items()]
            self._mdp_tree = tree, frozenset(k for k, sub in tree if sub is not None)
        return self._mdp_tree

    def _step_and_maybe_reset(self, tensordict: TensorDictBase):
        """torchrl's ``step`` + ``step_mdp`` + ``maybe_reset``, specialised to this env's keys.

        Same result as :meth:`EnvBase._step_and_maybe_reset` (tested entry by entry, in key
        order): the input gets ``"next"`` (the :meth:`_step` output); the returned root keeps
        every input entry but ``next``, the done keys, ``_reset`` and ``reward`` (nested
        tensordicts shallow-copied), then takes the observation entries (``obs_parts`` as a
        new tensordict) and the done keys from ``"next"``; worlds that are done are reset by
        torchrl's own ``maybe_reset``. Inputs the fast path does not cover (see
        :meth:`_fast_path_ok`) go through torchrl's generic path.
        """
        if not self._fast_path_ok(tensordict):
            return super()._step_and_maybe_reset(tensordict)
        nxt = self._step(tensordict)
        tensordict._set_str("next", nxt, validated=True, inplace=False, non_blocking=False)
        excluded = self._mdp_excluded
        tree, nested = self._mdp_from_next()
        src = {}
        for key, value in tensordict._tensordict.items():
            if key in excluded:
                continue
            if type(value) is not torch.Tensor and key not in nested and is_tensor_collection(value):
                value = value.copy()
            src[key] = value
        from_next = nxt._tensordict
        B, dev = self._bsize, self._out_device
        for key, leaves in tree:
            if leaves is None:
                src[key] = from_next[key]
                continue
            # obs_parts: a copy of the root's (a new one if absent), its leaves from "next"
            sub = from_next[key]._tensordict
            parts = src.get(key)
            if parts is None or type(parts) is TensorDict:
                parts = {} if parts is None else dict(parts._tensordict)
                for leaf in leaves:
                    parts[leaf] = sub[leaf]
                src[key] = _plain_td(parts, B, dev)
            else:
                parts = parts.copy()
                for leaf in leaves:
                    parts._set_str(leaf, sub[leaf], validated=True, inplace=False, non_blocking=False)
                src[key] = parts
        out = _plain_td(src, B, dev)
        if self._s.any_done:
            out = self.maybe_reset(out)
        return tensordict, out

    # ------------------------------------------------------------------ reset
    def _reset_world(self, i: int):
        cfg = self.config
        w = self.world
        lay = self.sampler.sample(self._world_rng(i))
        d = self.datas[i]
        mujoco.mj_resetData(self.model, d)
        qpos = self._qpos[i]
        self.robot.set_pose(qpos, lay.agent_xy, lay.agent_yaw)
        for j, a in enumerate(w.vase_qpos):
            yaw = lay.vases_yaw[j]
            qpos[a: a + 3] = (lay.vases[j, 0], lay.vases[j, 1], w.vase_rest_z)
            qpos[a + 3: a + 7] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
        mp, mq = self._mocap_pos[i], self._mocap_quat[i]
        d.time = 0.0
        if w.goal_mocap >= 0:
            mp[w.goal_mocap, :2] = lay.goal_xy
        for j, m in enumerate(w.hazard_mocap):
            mp[m, :2] = lay.hazards[j]
        for j, m in enumerate(w.button_mocap):
            mp[m, :2] = lay.buttons[j]
            mp[m, 2] = cfg.buttons_size
        for j, m in enumerate(w.gremlin_mocap):
            yaw = lay.gremlins_yaw[j]
            mq[m] = (np.cos(yaw / 2), 0.0, 0.0, np.sin(yaw / 2))
            mp[m, 2] = 2 * cfg.gremlins_size
        self._s.hazards[i] = lay.hazards
        self._s.buttons[i] = lay.buttons
        self._s.gremlin_centres[i] = lay.gremlins
        self._s.goal[i] = lay.goal_xy
        self._s.goal_button[i] = lay.goal_button
        self._s.button_timer[i] = 0
        self._s.t[i] = 0
        if cfg.gremlins_num:
            self._set_gremlin_mocaps(i, move_boxes=True)
        mujoco.mj_forward(self.model, d)
        self._s.prev_dist[i] = np.linalg.norm(lay.goal_xy - lay.agent_xy)
        self._sync_lidar_static(i)

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            rows = np.arange(self.num_worlds)
        else:
            rows = np.flatnonzero(mask.reshape(-1).cpu().numpy())
        for i in rows:
            self._reset_world(int(i))
        if len(rows):
            self._s.obs = self._s.obs.copy()  # earlier outputs share the old buffer
            qpos = np.stack([self._qpos[i] for i in rows])
            sens = np.stack([self._sens[i] for i in rows])
            xy, yaw = self.robot.planar_pose(qpos)
            self._s.obs[rows] = self._observe(rows, qpos, sens, xy, yaw)
            self._s.agent_xy[rows] = xy
            self._s.cost[rows] = 0.0
            self._s.cost_parts[rows] = 0.0
        return self._td(self._s.obs.copy())

    # ------------------------------------------------------------------ step
    def _physics(self, a: np.ndarray | None) -> None:
        """One env step of every world: ``nsub`` physics substeps, then ``mj_forward``.

        As Safety-Gym: the ``mj_forward`` makes the sensors and contacts describe the state after
        the last substep (``mj_step`` computes them before integrating). The substeps skip the
        sensors (their readings would be discarded). With ``physics_threads`` > 1 the worlds are
        split over that many threads (:class:`_PhysicsPool`), with the same numbers."""
        if a is not None:  # (None: the controls are already in place)
            for ctrl, row in zip(self._ctrl, a.tolist()):  # (lists: faster than numpy rows)
                ctrl[:] = row
        if self._threads > 1:
            pool = self._pool
            if pool is None or pool.pid != os.getpid():
                pool = self._make_pool()
            pool.run()
            return
        _physics_worlds(self.model, self._opt, self.datas, self.n_substeps, self._gremlins_all)

    def _slices(self) -> list:
        """The worlds of each physics thread: ``min(physics_threads, B)`` contiguous, near-equal slices."""
        n = min(self._threads, self.num_worlds)
        return [s.tolist() for s in np.array_split(np.arange(self.num_worlds), n)]

    def _gremlin_args(self, rows):
        """``_physics_worlds``'s ``gremlins`` argument for these worlds (None without gremlins)."""
        if not self.config.gremlins_num:
            return None
        return (self._s, self.world.gremlin_mocap, self.config.gremlins_travel, rows,
                [self._mocap_pos[i] for i in rows])

    def _make_pool(self) -> "_PhysicsPool":
        """The thread pool of ``physics_threads`` (built on the first threaded step, and again in a
        forked child): the first slice on ``self.model``, each other on a copy of it."""
        jobs = []
        for k, rows in enumerate(self._slices()):
            m = self.model if k == 0 else copy.deepcopy(self.model)
            opt = self._opt if k == 0 else m.opt
            datas = [self.datas[i] for i in rows]
            jobs.append(functools.partial(_physics_worlds, m, opt, datas, self.n_substeps, self._gremlin_args(rows)))
        old, self._pool = self._pool, _PhysicsPool(jobs)
        if old is not None and old.pid == os.getpid():
            old.close()
        return self._pool

    def close(self, *, raise_if_closed: bool = True):
        pool, self._pool = self._pool, None
        if pool is not None and pool.pid == os.getpid():
            pool.close()
        return super().close(raise_if_closed=raise_if_closed)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        if self._single:
            return self._step_single(tensordict)
        cfg = self.config
        w = self.world
        B = self.num_worlds
        st = self._s
        action = tensordict.get("action")
        if not action.is_cpu:
            action = action.cpu()
        if action.requires_grad:
            action = action.detach()
        a = action.numpy()
        if a.shape != self._action_shape:
            a = a.reshape(B, -1)
        a = np.minimum(np.maximum(a, -1.0), 1.0)  # clipped to [-1, 1] (as np.clip, NaN kept)
        self._physics(a)
        st.t += 1
        if B == 1:  # views of the live buffers, read before anything else steps
            qpos = self._qpos[0][None]
            sens = self._sens[0][None]
        else:
            qpos = np.array(self._qpos)
            sens = np.array(self._sens)
        xy, yaw = self.robot.planar_pose(qpos)
        st.agent_xy = xy.copy() if B == 1 else xy  # (for B > 1, qpos is a fresh gather)
        button_task = self._button_task
        if button_task:
            timer_running = st.button_timer > 0
            st.button_timer = np.maximum(st.button_timer - 1, 0)

        # lidar offsets of every object, and their squared planar distances (the hazards' and the
        # goal's are the cost's and the reward's: the same sums as hazard_cost and dist below)
        rel = d2 = None
        if self._lidar_groups:
            rel = self._lidar_offsets(qpos, xy)
            if self._hazards_objs is not None or self._goal_obj is not None:
                sq = rel * rel
                d2 = sq[..., 0] + sq[..., 1]

        # ---- cost
        col = self._cost_col
        if col:
            cost_parts = st.cost_parts
            cost_parts.fill(0.0)
            if "hazards" in col:
                if d2 is not None and self._hazards_objs is not None:
                    size = cfg.hazards_size
                    cost_parts[:, col["hazards"]] = (d2[:, self._hazards_objs] <= size * size).any(-1)
                else:
                    cost_parts[:, col["hazards"]] = hazard_cost(xy, st.hazards, cfg.hazards_size)
        goal_touch = None
        if self._needs_contacts:
            goal_touch = np.zeros(B, dtype=bool)
            cat, obj = w.geom_cat, w.geom_obj
            for i, d in enumerate(self.datas):
                if d.ncon == 0:
                    continue
                vase, gremlin, wrong, goal = contact_flags(robot_contacts(d, cat, obj), st.goal_button[i])
                if "vases" in col and vase:
                    cost_parts[i, col["vases"]] = 1.0
                if "gremlins" in col and gremlin:
                    cost_parts[i, col["gremlins"]] = 1.0
                if "buttons" in col and wrong and not timer_running[i]:
                    cost_parts[i, col["buttons"]] = 1.0
                goal_touch[i] = goal
        if "vases" in col:
            qvel = np.array(self._qvel)
            adr = w.vase_qvel
            speed2 = qvel[:, adr] ** 2 + qvel[:, adr + 1] ** 2 + qvel[:, adr + 2] ** 2
            moving = (speed2 > cfg.vases_velocity_threshold ** 2).any(-1)
            cost_parts[moving, col["vases"]] = 1.0
        if self._cost_width > 1 or len(col) == 1:  # (the max over one source is that source)
            st.cost = cost_parts.copy()
        else:
            st.cost = cost_parts.max(axis=1, keepdims=True) if col else np.zeros((B, 1), dtype=np.float32)

        # ---- reward, goal
        # done, terminated, truncated as [3, B, 1] (the output's [B, 1] entries are its rows)
        flags = np.zeros((3, B, 1), dtype=bool)
        terminated = flags[1, :, 0]
        may_end = False  # whether some world may have terminated
        if self._has_goal:
            if d2 is not None and self._goal_obj is not None:
                dist = np.sqrt(d2[:, self._goal_obj])
            else:
                diff = st.goal - xy
                dist = np.sqrt((diff * diff).sum(-1))
            reward = (st.prev_dist - dist) * cfg.reward_distance
            if cfg.reward_offset:
                reward += cfg.reward_offset
            st.prev_dist = dist
            # the goal button counts whenever it is touched, delay or not (as in Safety-Gym)
            met = goal_touch if button_task else (dist <= cfg.goal_size)
            if met.any():
                may_end = True
                reward[met] += cfg.reward_goal
                for i in np.flatnonzero(met):
                    self._new_goal(int(i), qpos[i], xy[i], terminated)
                if rel is not None:  # new goals are lidar objects
                    rel = st.lidar_objs - xy[:, None, :]
        else:
            reward = np.full(B, cfg.reward_offset)
        if cfg.end_outside_extents:
            may_end = True
            terminated |= (np.abs(xy) > cfg.placements_extents).any(-1)
        # clip (as np.clip), [B, 1] float32
        clip = cfg.reward_clip
        reward = np.minimum(np.maximum(reward, -clip), clip).astype(np.float32).reshape(B, 1)
        truncated = flags[2, :, 0]
        np.greater_equal(st.t, self.max_episode_steps, out=truncated)
        if may_end:
            truncated &= ~terminated
            np.logical_or(terminated, truncated, out=flags[0, :, 0])
        else:
            flags[0] = flags[2]
        st.obs = self._observe(self._all_rows, qpos, sens, xy, yaw, rel)
        st.any_done = bool(flags[0].any())
        return self._td(st.obs, reward, flags)

    def _step_single(self, tensordict: TensorDictBase) -> TensorDictBase:
        """:meth:`_step` for one world (B = 1), hand-written for speed: the same computation with
        Python floats where :meth:`_step` calls numpy on ``[1, ...]`` arrays (numpy's per-call
        overhead dominates at B = 1), and :func:`~.lidar.lidar_single` for the lidar. Every
        operation is the same IEEE double operation in the same order, so the outputs and the
        state are bit-identical to :meth:`_step`'s (``tests/test_nav_speed_identity.py`` runs
        both on every task)."""
        cfg = self.config
        st = self._s
        action = tensordict._tensordict.get("action") if type(tensordict) is TensorDict else None
        if action is None:
            action = tensordict.get("action")
        if not action.is_cpu:
            action = action.cpu()
        # clipped to [-1, 1] as _step's np.minimum(np.maximum(a, -1), 1) (max/min keep a NaN here too)
        row = action.tolist()
        row = row[0] if action.shape == self._action_shape else action.reshape(-1).tolist()
        self._ctrl[0][:] = [min(max(v, -1.0), 1.0) for v in row]
        if self.config.gremlins_num:
            self._physics(None)
        else:  # _physics for one world without gremlins, inlined
            m, d, opt = self.model, self.datas[0], self._opt
            flags_on = opt.disableflags
            try:
                opt.disableflags = flags_on | _SENSOR_BIT
                mujoco.mj_step2(m, d)
                if self.n_substeps > 1:
                    mujoco.mj_step(m, d, self.n_substeps - 1)
                opt.disableflags = flags_on
                mujoco.mj_forward(m, d)
            finally:
                opt.disableflags = flags_on
        t = int(st.t[0]) + 1
        st.t[0] = t
        qpos0 = self._qpos[0]
        qpos = qpos0[None]  # views of the live buffers
        xy, yaw = self.robot.planar_pose(qpos)
        st.agent_xy = xy.copy()
        ax, ay = st.agent_xy[0].tolist()
        button_task = self._button_task
        timer_running = False
        if button_task:
            timer = int(st.button_timer[0])
            timer_running = timer > 0
            st.button_timer[0] = timer - 1 if timer_running else 0

        # lidar objects (moving ones refreshed from qpos), their offsets and squared distances
        objs = rel = d2 = None
        sl = self._lidar_obj_slices
        if self._lidar_groups:
            objs = st.lidar_objs[0]
            if "vases" in sl:
                objs[sl["vases"]] = qpos0[self._vase_xy_idx]
            if "gremlins" in sl:
                objs[sl["gremlins"]] = qpos0[self._gremlin_xy_idx]
            if self._hazards_objs is not None or self._goal_obj is not None:
                d2 = [dx * dx + dy * dy for dx, dy in
                      ((ox - ax, oy - ay) for ox, oy in objs.tolist())]

        # ---- cost
        col = self._cost_col
        cost_parts = st.cost_parts
        cost_parts.fill(0.0)
        if "hazards" in col:
            size2 = cfg.hazards_size * cfg.hazards_size
            if d2 is not None and self._hazards_objs is not None:
                hit = any(v <= size2 for v in d2[self._hazards_objs])
            else:
                hit = any((hx - ax) * (hx - ax) + (hy - ay) * (hy - ay) <= size2
                          for hx, hy in st.hazards[0].tolist())
            if hit:
                cost_parts[0, col["hazards"]] = 1.0
        goal_touch = False
        if self._needs_contacts:
            d = self.datas[0]
            if d.ncon:
                vase, gremlin, wrong, goal_touch = contact_flags(
                    robot_contacts(d, self.world.geom_cat, self.world.geom_obj), st.goal_button[0])
                if "vases" in col and vase:
                    cost_parts[0, col["vases"]] = 1.0
                if "gremlins" in col and gremlin:
                    cost_parts[0, col["gremlins"]] = 1.0
                if "buttons" in col and wrong and not timer_running:
                    cost_parts[0, col["buttons"]] = 1.0
        if "vases" in col:
            qvel = self._qvel[0]
            adr = self.world.vase_qvel
            speed2 = qvel[adr] ** 2 + qvel[adr + 1] ** 2 + qvel[adr + 2] ** 2
            if (speed2 > cfg.vases_velocity_threshold ** 2).any():
                cost_parts[0, col["vases"]] = 1.0
        if self._cost_width > 1 or len(col) == 1:
            st.cost = cost_parts.copy()
        else:
            st.cost = cost_parts.max(axis=1, keepdims=True) if col else np.zeros((1, 1), dtype=np.float32)

        # ---- reward, goal, done flags ([3, 1, 1]: done, terminated, truncated)
        flags = np.zeros((3, 1, 1), dtype=bool)
        terminated = False
        if self._has_goal:
            if d2 is not None and self._goal_obj is not None:
                dist = math.sqrt(d2[self._goal_obj])
            else:
                gx, gy = st.goal[0].tolist()
                dx, dy = gx - ax, gy - ay
                dist = math.sqrt(dx * dx + dy * dy)
            reward = (float(st.prev_dist[0]) - dist) * cfg.reward_distance
            if cfg.reward_offset:
                reward += cfg.reward_offset
            st.prev_dist = np.array([dist])
            met = goal_touch if button_task else dist <= cfg.goal_size
            if met:
                reward += cfg.reward_goal
                self._new_goal(0, qpos[0], xy[0], flags[1, :, 0])
                terminated = bool(flags[1, 0, 0])
        else:
            reward = float(cfg.reward_offset)
        if cfg.end_outside_extents:
            ext = cfg.placements_extents
            if abs(ax) > ext or abs(ay) > ext:
                terminated = True
        clip = cfg.reward_clip
        reward = min(max(reward, -clip), clip)
        truncated = t >= self.max_episode_steps and not terminated
        flags[1, 0, 0] = terminated
        flags[2, 0, 0] = truncated
        flags[0, 0, 0] = done = terminated or truncated

        # ---- observation, then the aux entries and the reward, in one float32 row (see _td_single)
        buf = np.empty((1, self._single_width), dtype=np.float32)
        obs = buf[:, : self.obs_dim]
        sens = self._sens[0]
        if self._sensor_copy is not None:
            obs[0, : self._sensor_copy] = sens[: self._sensor_copy]
        else:
            sens2 = sens[None]
            for sl_, adr_, size_ in self._plain_sensor_idx:
                obs[:, sl_] = sens2[:, adr_: adr_ + size_]
            for sl_, adr_ in self._quat_sensor_adr:
                obs[:, sl_] = _quat_to_mat(sens2[:, adr_: adr_ + 4])
        if self._lidar_groups:
            rel = objs - st.agent_xy[0]
            readings = lidar_single(rel, yaw[0], cfg.lidar_bins, cfg.lidar_max_dist, cfg.lidar_alias,
                                    self._lidar_group_base, len(self._lidar_groups))
            if readings is None:  # not finite: numpy's version (NaN propagation)
                readings = lidar_from_offsets(rel[None], yaw, cfg.lidar_bins, cfg.lidar_max_dist, cfg.lidar_alias,
                                              groups=self._lidar_group_ids, num_groups=len(self._lidar_groups),
                                              base=self._lidar_base)[0]
            if button_task and "buttons" in self._lidar_groups and st.button_timer[0] > 0:
                readings = list(readings)
                part = self.obs_part_slices["buttons_lidar"]
                readings[part.start - self._lidar_start: part.stop - self._lidar_start] = [0.0] * (part.stop - part.start)
        else:
            readings = []
        aux = st.cost[0].tolist() + st.cost_parts[0].tolist() + [ax, ay]
        if self._has_goal:
            aux += st.goal[0].tolist()
        aux.append(reward)
        # (float64 values cast to float32 on assignment, as _td's concatenate and astype do)
        buf[0, self._lidar_start:] = readings + aux if type(readings) is list else np.concatenate((readings, aux))
        st.obs = obs
        st.any_done = done
        return self._td_single(buf, flags)

    def _td_single(self, buf: np.ndarray, flags: np.ndarray) -> TensorDictBase:
        """:meth:`_td` for one world, hand-written for speed: ``buf`` ``[1, D + aux + 1]`` holds the
        observation, the aux entries and the reward; its entries are views of one tensor (all
        contiguous, as B = 1 rows are) instead of three buffers' (same values, dtypes, shapes)."""
        B = self._bsize
        pieces = torch.from_numpy(buf).split_with_sizes(self._single_sizes, -1)
        obs_t = pieces[0]
        src = {"observation": obs_t}
        if self.with_obs_parts:
            src["obs_parts"] = _plain_td(dict(zip(self.obs_part_names, obs_t.split_with_sizes(self._part_sizes, -1))),
                                         B, self._out_device)
        src.update(zip(self._aux_keys, pieces[1:-1]))
        src["reward"] = pieces[-1]
        return self._finish_td(src, flags, B)

    def _new_goal(self, i, qpos_i, agent_xy, terminated):
        cfg = self.config
        if cfg.task == "button":
            self._s.goal_button[i] = int(self._world_rng(i).integers(cfg.buttons_num))
            self._s.goal[i] = self._s.buttons[i, self._s.goal_button[i]]
            self._s.button_timer[i] = cfg.buttons_delay
        else:
            xy, keep = self._goal_obstacles(i, qpos_i)
            new = self.sampler.resample_goal(self._world_rng(i), agent_xy, xy, keep)
            if new is None:  # a pinned goal: the task is done
                terminated[i] = True
                return
            self._s.goal[i] = new
            if self.world.goal_mocap >= 0:
                self._mocap_pos[i][self.world.goal_mocap, :2] = new
        self._s.prev_dist[i] = np.linalg.norm(self._s.goal[i] - agent_xy)
        self._sync_lidar_static(i)

    def _set_seed(self, seed: int | None):
        self._s.rng = np.random.default_rng(seed)

    _block_rngs: list | None = None

    def seed_blocks(self, seeds) -> None:
        """Block ``s`` of the worlds (``n = num_worlds / len(seeds)`` each) draws its layouts and goals from its own
        generator seeded with ``seeds[s]``, as an env of ``n`` worlds seeded with ``seeds[s]`` does."""
        self._block_n = block_size(self.batch_size, seeds)
        self._block_rngs = [np.random.default_rng(int(s)) for s in seeds]

    def _world_rng(self, i: int) -> np.random.Generator:
        return self._s.rng if self._block_rngs is None else self._block_rngs[i // self._block_n]

    # ------------------------------------------------------------------ checkpoints
    def get_state(self) -> dict:
        """Everything a continued run needs: each world's MuJoCo integration state (and sleep
        counters), the per-world arrays and the layout generator (tensors and plain values)."""
        size = mujoco.mj_stateSize(self.model, _MJ_STATE)
        physics = np.empty((self.num_worlds, size), dtype=np.float64)
        for i, d in enumerate(self.datas):
            mujoco.mj_getState(self.model, d, physics[i], _MJ_STATE)
        arrays = {k: numpy_to_state(v) for k, v in vars(self._s).items() if isinstance(v, np.ndarray)}
        sleep = {f: numpy_to_state(np.stack([getattr(d, f) for d in self.datas])) for f in _MJ_SLEEP_FIELDS
                 if hasattr(self.datas[0], f)}
        sleep.update({f: torch.tensor([int(getattr(d, f)) for d in self.datas]) for f in _MJ_SLEEP_COUNTS
                      if hasattr(self.datas[0], f)})
        return {"class": type(self).__name__, "worlds": self.num_worlds, "physics": torch.from_numpy(physics),
                "sleep": sleep, "arrays": arrays, "rng": generator_state(self._s.rng),
                **({} if self._block_rngs is None else {"block_rngs": [generator_state(g) for g in self._block_rngs]})}

    def set_state(self, state: dict) -> None:
        """Restore :meth:`get_state`'s output into an env built with the same settings."""
        if state.get("class") != type(self).__name__ or int(state.get("worlds", -1)) != self.num_worlds:
            raise ValueError(f"env state is for {state.get('class')!r} with {state.get('worlds')} worlds, "
                             f"not {type(self).__name__} with {self.num_worlds}.")
        physics = state["physics"].numpy()
        if physics.shape[1] != mujoco.mj_stateSize(self.model, _MJ_STATE):
            raise ValueError("env state's physics vector does not fit this model (other env settings?).")
        for i, d in enumerate(self.datas):
            # Kinematics of every body first (a sleeping body keeps the positions computed when it
            # fell asleep, and MuJoCo wakes it if they disagree with its qpos), then the sleep state.
            # mj_resetData wakes everything, including the awake-index lists mj_forward iterates:
            # setting only tree_asleep left the bodies asleep in this env before the restore at their
            # old positions (a running receiver then failed with "contact involves sleeping geom").
            mujoco.mj_resetData(self.model, d)
            mujoco.mj_setState(self.model, d, np.ascontiguousarray(physics[i]), _MJ_STATE)
            mujoco.mj_forward(self.model, d)
            for f, v in state["sleep"].items():
                if f in _MJ_SLEEP_COUNTS:
                    setattr(d, f, int(v[i]))
                else:
                    getattr(d, f)[...] = v[i].numpy()
            # forwarded again under the restored sleep state: the next step starts at mj_step2
            # (see _step), which needs the forward quantities an uninterrupted run would have
            mujoco.mj_forward(self.model, d)
        for k, v in state["arrays"].items():
            old = getattr(self._s, k)
            if old.shape != tuple(v.shape):
                raise ValueError(f"env state array {k} has shape {tuple(v.shape)}, the env {old.shape}.")
            setattr(self._s, k, numpy_from_state(v, old))
        blocks = state.get("block_rngs")
        if (blocks is None) != (self._block_rngs is None) or (blocks is not None
                                                               and len(blocks) != len(self._block_rngs)):
            raise ValueError(f"env state has {len(blocks) if blocks else 'no'} per-block streams, the env "
                             f"{len(self._block_rngs) if self._block_rngs else 'none'}.")
        set_generator_state(self._s.rng, state["rng"])
        for g, saved in zip(self._block_rngs or [], blocks or []):
            set_generator_state(g, saved)

    # ------------------------------------------------------------------ people
    def layout(self, world: int = 0) -> dict:
        """The current layout of one world as plain arrays (for drawing)."""
        cfg = self.config
        qpos = self._qpos[world][None]
        xy, yaw = self.robot.planar_pose(qpos)
        out = {
            "extents": cfg.placements_extents,
            "agent": xy[0].copy(), "agent_yaw": float(yaw[0]), "robot": cfg.robot,
            "hazards": self._s.hazards[world].copy(), "hazards_size": cfg.hazards_size,
            "vases": self._vase_xy(qpos)[0] if cfg.vases_num else np.zeros((0, 2)),
            "vases_size": cfg.vases_size,
            "buttons": self._s.buttons[world].copy(), "buttons_size": cfg.buttons_size,
            "gremlins": self._gremlin_xy(np.array([world]))[0], "gremlins_size": cfg.gremlins_size,
            "goal": self._s.goal[world].copy() if cfg.has_goal else None,
            "goal_size": cfg.goal_size if cfg.task == "goal" else cfg.buttons_size,
            "goal_button": int(self._s.goal_button[world]),
        }
        return out

    def place(self, world: int = 0, agent=None, agent_yaw=None, goal=None, hazards=None, vases=None,
              buttons=None, gremlins=None, goal_button=None) -> TensorDictBase:
        """Hand-place objects in one world (tests, figures) and return the refreshed output.

        Positions are planar ``(x, y)``; a group is given whole (``[n, 2]``). Velocities are
        zeroed, the episode clock is kept. Returns the env output (like :meth:`reset`) with the
        recomputed observation of every world.
        """
        cfg, w, st = self.config, self.world, self._s
        i = int(world)
        qpos = self._qpos[i]
        if agent is not None or agent_yaw is not None:
            xy0, yaw0 = self.robot.planar_pose(qpos[None])
            self.robot.set_pose(qpos, np.asarray(agent if agent is not None else xy0[0], dtype=float),
                                float(agent_yaw if agent_yaw is not None else yaw0[0]))
        if goal is not None:
            if not cfg.has_goal or cfg.task != "goal":
                raise ValueError("goal= needs a goal task; the button task's goal is goal_button=.")
            st.goal[i] = goal
            if w.goal_mocap >= 0:
                self._mocap_pos[i][w.goal_mocap, :2] = goal
        if hazards is not None:
            st.hazards[i] = np.asarray(hazards, dtype=float).reshape(cfg.hazards_num, 2)
            for j, m in enumerate(w.hazard_mocap):
                self._mocap_pos[i][m, :2] = st.hazards[i, j]
        if vases is not None:
            v = np.asarray(vases, dtype=float).reshape(cfg.vases_num, 2)
            for j, a in enumerate(w.vase_qpos):
                qpos[a: a + 3] = (v[j, 0], v[j, 1], w.vase_rest_z)
        if buttons is not None:
            st.buttons[i] = np.asarray(buttons, dtype=float).reshape(cfg.buttons_num, 2)
            for j, m in enumerate(w.button_mocap):
                self._mocap_pos[i][m, :2] = st.buttons[i, j]
        if goal_button is not None:
            st.goal_button[i] = int(goal_button)
        if cfg.task == "button":
            st.goal[i] = st.buttons[i, st.goal_button[i]]
        if gremlins is not None:
            st.gremlin_centres[i] = np.asarray(gremlins, dtype=float).reshape(cfg.gremlins_num, 2)
            self._set_gremlin_mocaps(i, move_boxes=True)
        self.datas[i].qvel[:] = 0.0
        mujoco.mj_forward(self.model, self.datas[i])
        self._sync_lidar_static(i)
        xy, yaw = self.robot.planar_pose(qpos[None])
        st.prev_dist[i] = np.linalg.norm(st.goal[i] - xy[0])
        rows = np.arange(self.num_worlds)
        q = np.stack(self._qpos)
        sens = np.stack(self._sens)
        xy, yaw = self.robot.planar_pose(q)
        st.obs = self._observe(rows, q, sens, xy, yaw)
        st.agent_xy = xy.copy()
        return self._td(st.obs.copy())
