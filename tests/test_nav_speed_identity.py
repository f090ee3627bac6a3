"""The navigation envs' speed work (issue 15) changes no output: bit-identical to main's code.

``tests/data/nav_reference.json`` holds digests of every output entry on fixed action sequences,
recorded from main at f522028 by ``tests/data/make_nav_reference.py`` (see there); this test
replays the same cases on the current code. The fast ``step_and_maybe_reset`` path is also
compared, entry by entry and in key order, with torchrl's generic ``EnvBase`` path.
"""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import EnvBase

from torchrl_safe.envs import make_env

DATA = Path(__file__).parent / "data"
sys.path.insert(0, str(DATA))
import make_nav_reference  # noqa: E402

REFERENCE = json.loads((DATA / "nav_reference.json").read_text())["cases"]


@pytest.mark.parametrize("case", REFERENCE, ids=lambda c: f"{c['name']}-B{c['B']}-{len(c['overrides'])}")
def test_outputs_bit_identical_to_main(case):
    got = make_nav_reference.run_case(case["name"], case["B"], case["overrides"], case["steps"], case["seed"])
    summary = {k: got[k] for k in ("reward", "cost", "resets", "terminated", "goals")}
    assert summary == {k: case[k] for k in summary}, "totals differ from main's"
    assert got["digest"] == case["digest"], f"outputs differ from main's (totals agree: {summary})"


def _same(a, b):
    assert list(a.keys(True, True)) == list(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), key
    assert a.batch_size == b.batch_size and a.device == b.device


@pytest.mark.parametrize("name,B,kw", [("pointgoal", 2, {}), ("pointgoal", 1, {"obs_parts": False}),
                                       ("carbutton", 2, {}), ("static", 3, {"goal_size": 2.2})])
def test_fast_step_and_maybe_reset_matches_torchrl(name, B, kw):
    """The env's own step_and_maybe_reset gives what torchrl's generic EnvBase path gives, keys in
    the same order, through resets; also from a root holding only the action and extra entries."""
    fast, slow = (make_env(name, batch_size=B, seed=1, max_episode_steps=25, **kw) for _ in range(2))
    rng = np.random.default_rng(0)
    tf, ts = fast.reset(), slow.reset()
    dones = 0
    for t in range(60):
        a = torch.from_numpy(rng.uniform(-0.3, 1, size=tuple(fast.action_spec.shape)).astype(np.float32))
        if t == 5:  # a root with only the action: step_mdp builds obs_parts itself
            tf, ts = tf.select("action"), ts.select("action")
        if t == 10:  # extra entries (a policy's outputs) are carried over, nested ones copied
            for td in (tf, ts):
                td["extra"] = torch.ones(B, 3)
                td["policy"] = TensorDict({"h": torch.zeros(B, 4)}, batch_size=[B])
        tf["action"], ts["action"] = a, a.clone()
        assert fast._fast_path_ok(tf)
        of, tf = fast.step_and_maybe_reset(tf)
        os_, ts = EnvBase._step_and_maybe_reset(slow, ts)
        _same(of, os_)
        _same(tf, ts)
        if t == 10:
            assert tf["policy"] is not of["policy"]  # a shallow copy, as torchrl's step_mdp makes
        dones += int(of["next", "done"].sum())
    assert dones >= B  # resets happened


def test_fast_path_falls_back_on_partial_steps():
    """A ``_step`` mask is torchrl's business: the generic path runs, with torchrl's result."""
    env, ref = (make_env("pointgoal", batch_size=2, seed=0) for _ in range(2))
    td, tr = env.reset(), ref.reset()
    for x in (td, tr):
        x["action"] = torch.full((2, 2), 0.5)
    assert env._fast_path_ok(td)
    for x in (td, tr):
        x["_step"] = torch.tensor([True, True])
    assert not env._fast_path_ok(td)
    out, nxt = env.step_and_maybe_reset(td)
    out_r, nxt_r = EnvBase._step_and_maybe_reset(ref, tr)
    _same(out, out_r)
    _same(nxt, nxt_r)


_BIG = {"hazards_size": 0.5, "goal_size": 0.7}  # costs and goals often in short runs


@pytest.mark.parametrize("name,kw", [(n, {}) for n in ("pointgoal", "pointgoal2", "carbutton", "pointgoal_8bins",
                                                       "static", "dynamic", "sagui_semidynamic",
                                                       "sagui_dynamic_guide")]
                         + [("pointgoal", _BIG),
                            ("pointgoal", {**_BIG, "cost_per_source": True, "lidar_alias": False}),
                            ("pointgoal2", {**_BIG, "cost_per_source": True, "observe_hazards": False}),
                            ("pointgoal", {**_BIG, "constrain_vases": True, "vases_num": 8}),
                            ("carbutton", {"buttons_size": 0.3, "observe_goal_lidar": False}),
                            ("carbutton", {"buttons_size": 0.3, "gremlins_size": 0.2}),
                            ("static", {"goal_size": 2.2})])
def test_single_world_step_matches_batched_code(name, kw):
    """B = 1 steps with ``_step_single`` (scalar Python); the same env with ``_single = False`` runs
    ``_step``'s numpy code: every output entry, through goals, costs and resets, and the state match."""
    fast, plain = (make_env(name, batch_size=1, seed=2, max_episode_steps=100, **kw) for _ in range(2))
    plain._single = False
    assert fast._single
    rng = np.random.default_rng(1)
    tf, tp = fast.reset(), plain.reset()
    costs = goals = 0
    for t in range(400):
        a = rng.uniform(-0.3, 1, size=tuple(fast.action_spec.shape)).astype(np.float32)
        if t % 50 == 7:  # out of range (clipped)
            a *= 3
        tf["action"], tp["action"] = torch.from_numpy(a), torch.from_numpy(a.copy())
        if t % 23 == 11 and fast.config.has_goal:  # put the goal (button) on the robot: goal met next step
            lay = fast.layout(0)
            if fast.config.task == "button":
                buttons = lay["buttons"].copy()
                buttons[lay["goal_button"]] = lay["agent"]
                place = {"buttons": buttons}
            else:
                place = {"goal": lay["agent"] + 0.01}
            _same(fast.place(0, **place), plain.place(0, **place))
        of, tf = fast.step_and_maybe_reset(tf)
        op, tp = plain.step_and_maybe_reset(tp)
        _same(of, op)
        _same(tf, tp)
        costs += int(of["next", "cost"].sum() > 0)
        goals += int(of["next", "reward"].max() > 0.5)
    print(name, kw, "cost steps", costs, "goals", goals)
    sf, sp = fast.get_state(), plain.get_state()
    for k, v in sf["arrays"].items():
        assert torch.equal(v, sp["arrays"][k]), k
    assert torch.equal(sf["physics"], sp["physics"])


def test_single_world_lidar_matches_numpy():
    """``lidar_single`` equals ``lidar_from_offsets`` bit for bit, on edge angles and distances too."""
    from torchrl_safe.envs.navigation.lidar import lidar_from_offsets, lidar_single

    rng = np.random.default_rng(0)
    groups = np.array([0, 1, 1, 1, 2, 2, 0], dtype=np.int64)
    for trial in range(400):
        rel = rng.normal(scale=rng.choice([0.01, 1.0, 4.0]), size=(7, 2))
        if trial % 7 == 0:  # exact axes, zeros, bin edges
            rel[:3] = [[0.0, 0.0], [1.0, 0.0], [-1.0, -0.0]]
        yaw = rng.uniform(-10, 10) if trial % 5 else float(rng.choice([0.0, np.pi, -np.pi / 8]))
        for bins, alias in ((16, True), (8, True), (16, False), (3, True)):
            want = lidar_from_offsets(rel[None], np.array([yaw]), bins, 3.0, alias, groups=groups, num_groups=3)[0]
            got = lidar_single(rel, yaw, bins, 3.0, alias, (groups * bins).tolist(), 3)
            assert np.array_equal(np.asarray(got), want), (trial, bins, alias)
    rel[0, 0] = np.nan
    assert lidar_single(rel, 0.0, 16, 3.0, True, (groups * 16).tolist(), 3) is None


@pytest.mark.parametrize("name,kw", [("pointgoal", {**_BIG, "reward_distance": 0.5, "reward_offset": -0.02}),
                                     ("pointgoal2", {**_BIG, "cost_per_source": True}),
                                     ("carbutton", {"buttons_size": 0.3, "reward_clip": 0.004}),
                                     ("static_table31", {"goal_size": 2.2}),
                                     ("sagui_dynamic_guide", {})])
def test_batched_worlds_match_one_world_envs(name, kw):
    """World ``i`` of a B = 3 env (``seed_blocks``: its own layout stream) against a one-world env with that seed:
    ``_step``'s numpy code against ``_step_single``, every entry, through resets, on settings the recorded cases
    do not cover (distance weight, offset, tight clip)."""
    seeds = [5, 6, 7]
    batched = make_env(name, batch_size=3, seed=0, max_episode_steps=60, **kw)
    batched.seed_blocks(seeds)
    singles = [make_env(name, batch_size=1, seed=s, max_episode_steps=60, **kw) for s in seeds]
    tb = batched.reset()
    ts = [e.reset() for e in singles]
    rng = np.random.default_rng(3)
    rewards, dones = set(), 0
    for t in range(180):
        a = rng.uniform(-0.3, 1, size=tuple(batched.action_spec.shape)).astype(np.float32)
        tb["action"] = torch.from_numpy(a)
        ob, tb = batched.step_and_maybe_reset(tb)
        for i, env in enumerate(singles):
            ts[i]["action"] = torch.from_numpy(a[i: i + 1].copy())
            oi, ts[i] = env.step_and_maybe_reset(ts[i])
            for key in oi.keys(True, True):
                x, y = ob.get(key)[i: i + 1], oi.get(key)
                assert x.dtype == y.dtype and torch.equal(x, y), (t, i, key)
        rewards.update(ob["next", "reward"].flatten().tolist())
        dones += int(ob["next", "done"].sum())
    assert dones >= 3  # through resets
    assert len(rewards) > 10 or not batched.config.has_goal  # rewards vary (not all clipped)
