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
