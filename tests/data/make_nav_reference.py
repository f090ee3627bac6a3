"""Record the navigation envs' outputs on fixed action sequences, as SHA-256 digests.

``tests/test_nav_speed_identity.py`` replays the same cases and compares digests, so that speed
work on :mod:`torchrl_safe.envs.navigation` keeps every output bit-identical. The reference in
``nav_reference.json`` was recorded from main at f522028 (before the speed work of issue 15)::

    PYTHONPATH=. python tests/data/make_nav_reference.py > tests/data/nav_reference.json

Each case steps ``env.step_and_maybe_reset`` with actions from ``numpy.random.default_rng(seed)``
(float32, uniform on [-0.3, 1]: mostly forward, so that the robot meets hazards, vases, buttons
and goals) over short episodes (``max_episode_steps``), so that resets of some
or all worlds happen; every entry of both returned tensordicts (the step with its ``"next"``,
and the next root after a possible reset) enters the digest, keys in sorted order with dtype and
shape. Plain totals (reward, cost, resets) are kept beside the digest for diagnosis.
"""

from __future__ import annotations

import hashlib
import json
import sys

import numpy as np
import torch

# name, batch size, overrides, steps
CASES = [
    ("pointgoal", 1, {"max_episode_steps": 120}, 300),
    ("pointgoal", 3, {"max_episode_steps": 90}, 200),
    ("pointgoal", 3, {"max_episode_steps": 150, "hazards_size": 0.5, "goal_size": 0.7}, 300),
    ("pointgoal2", 2, {"max_episode_steps": 100}, 200),
    ("pointgoal2", 2, {"max_episode_steps": 100, "cost_per_source": True}, 120),
    ("carbutton", 2, {"max_episode_steps": 80}, 170),
    ("static", 2, {"max_episode_steps": 100, "goal_size": 2.2}, 200),
    ("sagui_dynamic_guide", 2, {"max_episode_steps": 100}, 150),
]


def _feed(h, td) -> None:
    for key in sorted(td.keys(True, True), key=str):
        v = td.get(key)
        h.update(repr((key, str(v.dtype), tuple(v.shape))).encode())
        h.update(v.detach().contiguous().numpy().tobytes())


def run_case(name: str, B: int, overrides: dict, steps: int, seed: int = 3) -> dict:
    from torchrl_safe.envs import make_env

    env = make_env(name, batch_size=B, seed=seed, **overrides)
    rng = np.random.default_rng(seed)
    h = hashlib.sha256()
    td = env.reset()
    _feed(h, td)
    reward = cost = 0.0
    resets = terminated = goals = 0
    for _ in range(steps):
        td["action"] = torch.from_numpy(rng.uniform(-0.3, 1.0, size=tuple(env.action_spec.shape)).astype(np.float32))
        out, td = env.step_and_maybe_reset(td)
        _feed(h, out)
        _feed(h, td)
        reward += float(out["next", "reward"].double().sum())
        cost += float(out["next", "cost"].double().sum())
        resets += int(out["next", "done"].sum())
        terminated += int(out["next", "terminated"].sum())
        goals += int((out["next", "reward"] > 0.5).sum())
    return {"name": name, "B": B, "overrides": overrides, "steps": steps, "seed": seed,
            "digest": h.hexdigest(), "reward": round(reward, 6), "cost": cost, "resets": resets,
            "terminated": terminated, "goals": goals}


def main() -> None:
    torch.set_num_threads(1)
    json.dump({"cases": [run_case(*c) for c in CASES]}, sys.stdout, indent=1)
    sys.stdout.write("\n")


if __name__ == "__main__":
    main()
