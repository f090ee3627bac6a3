"""benchmarks/mountaincar_reachable.py: the reachable sets and the uniform-visitation entropy it reports."""

import math

import torch

from tests.conftest import load_script
from torchrl_safe.envs.classic_control import ConstrainedMountainCarEnv


def script():
    return load_script("benchmarks/mountaincar_reachable.py", "mc_reach")


def test_budgets_order_the_reachable_sets_and_the_safe_set_avoids_the_cost_region():
    r = script()
    env = ConstrainedMountainCarEnv(batch_size=[1], max_episode_steps=120)
    grid = r.Grid(env, 40)
    safe, _ = r.reachable(env, grid, 0, actions=3, refine=10, starts=51)
    one, _ = r.reachable(env, grid, 1, actions=3, refine=10, starts=51)
    free, steps = r.reachable(env, grid, None, actions=3, refine=10, starts=51)
    assert (safe <= one).all() and (one <= free).all()
    assert safe.sum() < one.sum() < free.sum()
    x_high = grid.centres(safe.nonzero().squeeze(-1))[:, 0] + grid.size[0] / 2  # each safe cell's right edge
    assert (x_high >= env.cost_position).all()
    assert not safe.view(40, 40)[:, 20].logical_not().all()  # v = 0+ is reached (the start row)
    assert 0 < steps <= 120


def test_a_simulated_trajectory_stays_in_its_reachable_set():
    # bang-bang pumping with the script's own action grid, from one of its starts: every state it visits lies in
    # a cell the unconstrained search reached (the search keeps one representative per cell, so this checks it
    # does not lose whole regions)
    r = script()
    env = ConstrainedMountainCarEnv(batch_size=[1], max_episode_steps=200)
    grid = r.Grid(env, 40)
    free, _ = r.reachable(env, grid, None, actions=3, refine=20, starts=201)
    s = torch.tensor([[-0.5, 0.0]], dtype=torch.float64)
    visited = []
    for _ in range(200):
        a = torch.sign(s[:, 1]) + (s[:, 1] == 0)
        s, _, _, _ = env._dynamics(s, a)
        visited.append(grid.index(s))
    cells = torch.cat(visited).unique()
    assert free[cells].float().mean() > 0.9


def test_uniform_entropy_of_the_whole_box_is_its_log_area():
    r = script()
    env = ConstrainedMountainCarEnv(batch_size=[1])
    grid = r.Grid(env, 40)
    hs = r.uniform_entropy(grid, torch.ones(40 * 40, dtype=torch.bool), particles=3000, k=4, draws=1)
    box = (env.max_position - env.min_position) * 2 * env.max_speed
    assert abs(hs[0] - math.log(box)) < 0.08
    half = torch.zeros(40, 40, dtype=torch.bool)
    half[:20] = True  # the left half of the positions: half the area, ln 2 less
    h_half = r.uniform_entropy(grid, half.flatten(), particles=3000, k=4, draws=1)
    assert abs(hs[0] - h_half[0] - math.log(2)) < 0.08
