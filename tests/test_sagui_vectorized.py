"""``recipes/sagui.py seeds=[...]``: S guides, then S students, in one process with one batched update per stage
(issue 16): each run is the run its seed gives alone, resumes exactly, and bad groups are refused before work."""

from __future__ import annotations

import json
import os
import sys
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from tests import launch

REPO = Path(__file__).resolve().parents[1]
SMALL = ["env=spy_unimodal", "guide_training.env=spy_unimodal", "guide_training.certify_episodes=4",
         "schedule.frames_per_batch=100",
         "schedule.updates_per_batch=2", "schedule.batch_size=16", "schedule.update_after=100",
         "schedule.init_random_frames=100", "schedule.checkpoint_every=100", "network.hidden_sizes=[8]",
         "env.eval_num_envs=2", "guide_training.auxiliary_reward=none", "guide_training.total_frames=100",
         "guide_training.epoch_frames=100", "guide_training.cost_limit=1000", "guide_training.eval_episodes=2",
         "total_frames=300", "epoch_frames=100", "test_episodes=2", "eval_episodes=4", "logger=csv"]
KILL = "TORCHRL_SAFE_TEST_SIGKILL_AT_FRAMES"


def _run(args, expect=0, env=None):
    out = launch.run([sys.executable, str(REPO / "recipes" / "sagui.py"), *SMALL, *args], capture_output=True,
                     text=True, timeout=300, env={**os.environ, **(env or {})})
    assert out.returncode == expect, (out.stdout[-2000:], out.stderr[-3000:])
    return out


def _runs(root: Path) -> dict[int, Path]:
    return {int(OmegaConf.load(c).seed): c.parent.parent for c in root.glob("*/.hydra/config.yaml")}


def _same(a: Path, b: Path) -> None:
    """Two runs' guide checks, student epochs (pi_b and pi° tests, schedule) and final evaluation agree."""
    rows = [json.loads((d / "guide" / "selection.json").read_text())["rows"] for d in (a, b)]
    assert len(rows[0]) == len(rows[1]) > 0
    for x, y in zip(*rows):
        assert (y["frames"], y["kept"]) == (x["frames"], x["kept"])
        assert (y["cost"], y["return"]) == pytest.approx((x["cost"], x["return"]), rel=1e-5)
    curves = [json.loads((d / "student" / "curves.json").read_text())["rows"] for d in (a, b)]
    assert [r["frames"] for r in curves[0]] == [r["frames"] for r in curves[1]]
    for x, y in zip(*curves):
        assert x.keys() == y.keys()
        for key in x:
            assert y[key] == pytest.approx(x[key], rel=1e-4, abs=1e-6, nan_ok=True), key
    ea, eb = (json.loads((d / "student" / "eval.json").read_text()) for d in (a, b))
    assert eb["expected_cost"] == pytest.approx(ea["expected_cost"], rel=1e-4)
    assert eb["cvar"] == pytest.approx(ea["cvar"], rel=1e-4)


def test_each_run_of_a_killed_and_resumed_group_is_its_single_run(tmp_path):
    """seeds=[5,0] with the look-ahead switch (the guide's cost critic, two buffers, eq 5.8's ratios), killed in the
    student stage after 200 of 300 frames and resumed: run 0, on the second block of env rows, ends as the single run
    of seed 0 (every guide check, epoch test and schedule row, and the final evaluation), so the group continues the
    streams seed 0 starts alone and its resume is exact."""
    args = ["sampling=lookahead_switch"]
    _run(args + ["seed=0", f"hydra.run.dir={tmp_path / 'single'}"])
    _run(args + ["seeds=[5,0]", f"hydra.run.dir={tmp_path / 'group'}"], env={KILL: "200"}, expect=-9)
    runs = _runs(tmp_path / "group")
    assert sorted(runs) == [0, 5]
    assert not (runs[0] / "student" / "eval.json").exists()
    _run(args + ["seeds=[5,0]", f"hydra.run.dir={tmp_path / 'group'}", "resume=true"])
    for d in runs.values():
        assert {"policy.pt", "selection.json", "checkpoint.pt"} <= {p.name for p in (d / "guide").iterdir()}
        assert {"policy.pt", "eval.json", "curves.json", "checkpoint.pt"} <= {p.name for p in (d / "student").iterdir()}
    _same(tmp_path / "single", runs[0])
    five, zero = (json.loads((runs[s] / "student" / "curves.json").read_text())["rows"] for s in (5, 0))
    assert [r["frames"] for r in zero] == [100, 200, 300]
    assert five[-1]["target_cost"] != zero[-1]["target_cost"]  # two runs, not one run twice


def test_linear_decay_decreg_group_equals_its_single_run(tmp_path):
    """The policy's per-run schedule (Algorithm 5's decay) and the loss's (DECREG's w) in a group."""
    args = ["sampling=linear_decay", "reg=decreg", "total_frames=200"]
    _run(args + ["seed=1", f"hydra.run.dir={tmp_path / 'single'}"])
    _run(args + ["seeds=[1,2]", f"hydra.run.dir={tmp_path / 'group'}"])
    runs = _runs(tmp_path / "group")
    _same(tmp_path / "single", runs[1])
    rows = json.loads((runs[2] / "student" / "curves.json").read_text())["rows"]
    assert rows[0]["p_guide"] > rows[-1]["p_guide"] and rows[0]["kl_weight"] > rows[-1]["kl_weight"]


def test_refused_guides_train_no_student_and_a_student_group_checks_every_guide_first(tmp_path):
    """stage=all: guides that never meet their limit leave no student to train (the launch exits with both
    refusals). stage=student with one guide per run (guide=[...]): a guide unsafe in the student env stops the
    launch before any student trains."""
    out = _run(["seeds=[0,1]", "guide_training.cost_limit=0.001", f"hydra.run.dir={tmp_path / 'all'}"], expect=1)
    assert out.stderr.count("no guide epoch met the guide's cost limit 0.001") == 2
    assert not list((tmp_path / "all").glob("*/student"))
    guides = sorted((tmp_path / "all").glob("*/guide/last_policy.pt"))  # the refused guides' last epochs
    assert len(guides) == 2
    out = _run(["stage=student", "seeds=[0,1]", f"guide=[{guides[0]},{guides[1]}]", "guide_training.cost_limit=0.001",
                f"hydra.run.dir={tmp_path / 's'}"], expect=1)
    assert "fails its safety check in the student env" in out.stderr
    assert not list((tmp_path / "s").glob("*/student/checkpoint.pt"))


def test_a_guide_list_needs_one_guide_per_seed():
    from omegaconf import OmegaConf

    from torchrl_safe.training.config import ConfigError
    from torchrl_safe.training.vectorized import validate_seeds

    cfg = OmegaConf.create({"seeds": [0, 1, 2], "guide": ["a", "b"], "alpha": 1.0, "cost_limit": None,
                            "algo": {"name": "sac_lag"}, "critic": {"name": "expected"}})
    with pytest.raises(ConfigError, match="guide=.*2 entries for 3 seeds"):
        validate_seeds(cfg, per_run=("alpha", "cost_limit", "guide"))
