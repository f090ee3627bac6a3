import json
import sys
from pathlib import Path

from tests import launch
from tests.conftest import TINY

REPO = Path(__file__).resolve().parents[1]


def test_tiny_multirun_and_aggregate(tmp_path):
    sweep = tmp_path / "sweep"
    run = launch.run(
        [sys.executable, str(REPO / "recipes" / "wcsac.py"), "-m", "seed=0,1", "alpha=1.0",
         *TINY, "total_frames=150", f"hydra.sweep.dir={sweep}"],
        capture_output=True, text=True, timeout=300,
    )
    assert run.returncode == 0, run.stderr[-3000:]
    runs = sorted(p.parent.name for p in sweep.rglob("eval.json"))
    assert len(runs) == 2 and len(set(runs)) == 2
    agg = launch.run([sys.executable, str(REPO / "recipes" / "aggregate.py"), f"sweep_dir={sweep}"],
                     capture_output=True, text=True, timeout=120)
    assert agg.returncode == 0, agg.stderr[-3000:]
    summary = json.loads((sweep / "summary.json").read_text())
    assert len(summary) == 1
    (setting, entry), = summary.items()
    assert entry["runs"] == 2 and "seed" not in setting
    costs = [json.loads(p.read_text())["expected_cost"] for p in sweep.rglob("eval.json")]
    assert abs(entry["metrics"]["expected_cost"]["mean"] - sum(costs) / 2) < 1e-9
    assert "± " in agg.stdout and "expected_cost" in agg.stdout
