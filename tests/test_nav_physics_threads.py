"""``physics_threads``: the navigation env's physics split over threads gives the same numbers.

Threaded and unthreaded envs are stepped side by side with the same actions, through resets,
goals, costs, a hand placement and a checkpoint restore, and every output entry and the final
state must be equal bit for bit; bad values are refused naming the setting.
"""

import threading

import numpy as np
import pytest
import torch

from torchrl_safe.envs import make_env
from torchrl_safe.envs.navigation.env import _PhysicsPool


def _same(a, b):
    assert list(a.keys(True, True)) == list(b.keys(True, True))
    for key in a.keys(True, True):
        x, y = a.get(key), b.get(key)
        assert x.dtype == y.dtype and x.shape == y.shape and torch.equal(x, y), key


# pointgoal: goals and hazards; pointgoal2: vase contacts and costs; carbutton: gremlin mocaps moved every
# substep (the threads' own path), buttons, contacts; B = 3 with 8 threads: one world per thread.
@pytest.mark.parametrize("name,B,threads,kw", [
    ("pointgoal", 5, 2, {"hazards_size": 0.5, "goal_size": 0.7}),
    ("pointgoal2", 4, 3, {"hazards_size": 0.4, "vases_size": 0.15}),
    ("carbutton", 5, 3, {"buttons_size": 0.3, "gremlins_size": 0.2, "hazards_size": 0.5}),
    ("pointgoal", 3, 8, {"hazards_size": 0.5}),
])
def test_threaded_physics_is_bit_identical(name, B, threads, kw):
    plain = make_env(name, batch_size=B, seed=4, max_episode_steps=70, **kw)
    fast = make_env(name, batch_size=B, seed=4, max_episode_steps=70, physics_threads=threads, **kw)
    assert fast.physics_threads == threads and plain.physics_threads == 1
    rng = np.random.default_rng(2)
    tp, tf = plain.reset(), fast.reset()
    snapshot = None
    resets = costs = 0
    for t in range(300):
        a = torch.from_numpy(rng.uniform(-1, 1, size=tuple(plain.action_spec.shape)).astype(np.float32))
        tp["action"], tf["action"] = a, a.clone()
        if t == 40:
            snapshot = plain.get_state()
        if t == 150:  # back to step 40 (set_state replaces the state arrays the threads read)
            plain.set_state(snapshot)
            fast.set_state(snapshot)
        if t == 200:  # hand placement of world 1 (the second slice)
            lay = plain.layout(1)
            _same(plain.place(1, agent=lay["agent"] * 0.5), fast.place(1, agent=lay["agent"] * 0.5))
        op, tp = plain.step_and_maybe_reset(tp)
        of, tf = fast.step_and_maybe_reset(tf)
        _same(op, of)
        _same(tp, tf)
        resets += int(op["next", "done"].sum())
        costs += int(op["next", "cost"].sum() > 0)
    assert resets >= B and costs > 0  # the run went through resets and costs
    pool = fast._pool
    assert pool is not None and len(pool.threads) == min(threads, B) - 1
    sp, sf = plain.get_state(), fast.get_state()
    assert torch.equal(sp["physics"], sf["physics"])
    for k, v in sp["arrays"].items():
        assert torch.equal(v, sf["arrays"][k]), k
    fast.close()
    for thread in pool.threads:
        thread.join(timeout=5)
        assert not thread.is_alive()


def test_threaded_env_rebuilds_its_pool_in_a_new_process():
    """A pool built in another process (a forked env) is replaced on the next step, same numbers."""
    plain = make_env("pointgoal", batch_size=4, seed=1)
    fast = make_env("pointgoal", batch_size=4, seed=1, physics_threads=2)
    tp, tf = plain.reset(), fast.reset()
    for t in range(30):
        a = torch.full((4, 2), 0.3 + 0.01 * t)
        tp["action"], tf["action"] = a, a.clone()
        if t == 10:
            fast._pool.pid = -1  # as if built before a fork
            old = fast._pool
        op, tp = plain.step_and_maybe_reset(tp)
        of, tf = fast.step_and_maybe_reset(tf)
        _same(op, of)
    assert fast._pool is not old and fast._pool.pid != -1
    old.close()
    fast.close()


def test_pool_raises_a_worker_error_and_keeps_working():
    calls = []

    def bad():
        raise RuntimeError("worker failed")

    pool = _PhysicsPool([lambda: calls.append(threading.current_thread().name), bad])
    with pytest.raises(RuntimeError, match="worker failed"):
        pool.run()
    assert calls == [threading.current_thread().name]  # the first job runs in the caller
    pool._first = lambda: None
    with pytest.raises(RuntimeError, match="worker failed"):  # the worker survived its error
        pool.run()
    pool.close()
    pool.threads[0].join(timeout=5)
    assert not pool.threads[0].is_alive()


@pytest.mark.parametrize("value", [0, -2, 2.5, True, "2", None])
def test_bad_physics_threads_refused(value):
    with pytest.raises(ValueError, match=r"physics_threads=.* is not allowed: it must be an integer >= 1"):
        make_env("pointgoal", batch_size=4, physics_threads=value)


def test_one_world_ignores_physics_threads():
    env = make_env("pointgoal", batch_size=1, physics_threads=4)
    env.reset()
    env.rand_step()
    assert env._pool is None and env._single


def test_pool_run_after_an_interrupted_wait_waits_for_the_old_workers():
    """A run interrupted while waiting for its workers (as by KeyboardInterrupt) leaves them running; the next run
    waits for them before it starts its own, so no report of the old run is taken for the new one."""
    import time

    order = []
    slow = threading.Event()

    def worker_job():
        slow.wait(5)
        order.append("worker")

    pool = _PhysicsPool([lambda: order.append("caller"), worker_job])
    pool._inboxes[0].put(True)  # a worker job started by a run that was then interrupted
    pool._pending = 1
    threading.Timer(0.2, slow.set).start()
    t0 = time.perf_counter()
    pool.run()  # drains the old report, then runs caller + worker again
    assert time.perf_counter() - t0 >= 0.15
    # the old job's report first; then this run's two jobs (in either order: they run at once), both done
    assert order[0] == "worker" and sorted(order[1:]) == ["caller", "worker"]
    pool.close()


def test_numpy_integer_physics_threads_accepted():
    env = make_env("pointgoal", batch_size=2, physics_threads=np.int64(2))
    assert env.physics_threads == 2
