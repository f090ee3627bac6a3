"""How safe is the behaviour policy pi_b under each switch rule, for given guides and students? (issue 12)

    python benchmarks/sagui_switch_probe.py --guides <g0>/guide,<g1>/guide            # untrained students
    python benchmarks/sagui_switch_probe.py --guides <g0>/guide --students <run0>/student/policy.pt

For every (guide, student) pair (``--students`` in the same order as ``--guides``; without it, an untrained student
built with the recipe's network for each guide: the states a fresh student drives into), ``--episodes`` stochastic
episodes of pi_b on ``sagui_static`` (10 worlds, the student env's starts and horizon, a fixed env seed), for the
text's control switch (Algorithm 6) and the look-ahead switch at several thresholds and return rules, and the guide
acting alone through the safety mapping. Prints the mean episode cost and the episodes over d, per rule over all
pairs.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.envs.utils import ExplorationType

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from torchrl_safe.collectors import GuideStudentPolicy, MappedGuide, add_switch_state  # noqa: E402
from torchrl_safe.evaluation import run_episodes  # noqa: E402
from torchrl_safe.modules import load_critic, load_policy  # noqa: E402
from torchrl_safe.training import build_actor, build_env  # noqa: E402
from torchrl_safe.transforms import SafetyMapping  # noqa: E402

RULES = [("control_switch", None, None), ("lookahead_switch", 0.5, "after_k"), ("lookahead_switch", 0.5, "never"),
         ("lookahead_switch", 0.2, "after_k"), ("lookahead_switch", 0.1, "after_k"),
         ("lookahead_switch", 0.05, "after_k"), ("lookahead_switch", 0.05, "never")]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--guides", required=True, help="comma-separated guide run dirs (or policy.pt files)")
    p.add_argument("--students", default=None, help="comma-separated student policy.pt files, one per guide")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--env-seed", type=int, default=7_000_001)
    a = p.parse_args(argv)
    torch.set_num_threads(1)
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("sagui", overrides=["env=sagui_static"])
    guides = [Path(g) for g in a.guides.split(",")]
    students = a.students.split(",") if a.students else [None] * len(guides)
    if len(students) != len(guides):
        raise SystemExit(f"--students has {len(students)} entries for {len(guides)} guides.")
    d = float(cfg.env.cost_limit)
    totals = {rule: [] for rule in RULES}
    for i, (g, s) in enumerate(zip(guides, students)):
        gfile = g if g.is_file() else g / "policy.pt"
        guide, gspec = load_policy(gfile)
        critic, info = load_critic(gfile, "cost")

        def env():
            e = build_env(cfg.env, a.env_seed, 10, name="sagui_static")
            e.append_transform(SafetyMapping.for_env(e.base_env, gspec["observation_keys"]))
            return add_switch_state(e)

        if s is None:
            torch.manual_seed(i)
            student, _ = build_actor(env(), cfg.network)
            label = f"untrained student {i}"
        else:
            student, _ = load_policy(s)
            label = s
        torch.manual_seed(0)
        alone = run_episodes(env(), student, a.episodes, exploration=ExplorationType.RANDOM)
        torch.manual_seed(0)
        by_guide = run_episodes(env(), MappedGuide(guide), a.episodes, exploration=ExplorationType.RANDOM).costs
        totals.setdefault(("guide alone", None, None), []).append(by_guide.flatten())
        print(f"pair {i}: guide {gfile} (d̄ {info.get('d_bar')}), {label}: student alone cost "
              f"{float(alone.costs.mean()):.2f}; guide alone cost {float(by_guide.mean()):.2f}, over d "
              f"{int((by_guide > d).sum())}/{by_guide.numel()}", flush=True)
        for rule in RULES:
            mode, threshold, ret = rule
            kw = {} if mode == "control_switch" else dict(guide_cost_critic=critic, threshold=threshold,
                                                           return_control=ret, safe_steps=10)
            torch.manual_seed(0)
            t0 = time.time()
            eps = run_episodes(env(), GuideStudentPolicy(student, guide, mode=mode, **kw), a.episodes,
                               exploration=ExplorationType.RANDOM)
            costs = eps.costs.flatten()
            totals[rule].append(costs)
            print(f"  {mode} threshold={threshold} return={ret}: pi_b cost {float(costs.mean()):.2f}, "
                  f"over d {int((costs > d).sum())}/{costs.numel()} ({time.time() - t0:.0f} s)", flush=True)
    print(f"\n{len(guides)} pairs x {a.episodes} episodes, sagui_static (d = {d:g})\n")
    print("| switch | threshold | control returns | π_b mean cost | episodes over d |\n|---|---|---|---|---|")
    for rule, costs in totals.items():
        c = torch.cat(costs)
        print(f"| {rule[0]} | {rule[1] if rule[1] is not None else '—'} | {rule[2] or '—'} | {float(c.mean()):.2f} | "
              f"{int((c > d).sum())}/{c.numel()} |")


if __name__ == "__main__":
    main()
