"""tests/launch.py: a forked recipe launch is the command-line run, file for file."""

import json
import os
import signal
import sys
from pathlib import Path

from tests import launch
from tests.conftest import TINY

REPO = Path(__file__).resolve().parents[1]
WCSAC = [sys.executable, str(REPO / "recipes" / "wcsac.py")]


def test_a_forked_run_writes_what_the_real_command_writes(tmp_path, monkeypatch):
    args = [*TINY, "total_frames=200", "eval_episodes=4", "env.eval_num_envs=2"]
    forked = launch.run([*WCSAC, *args, f"hydra.run.dir={tmp_path / 'forked'}"], timeout=300)
    monkeypatch.setenv(launch.FORCE_SUBPROCESS, "1")
    real = launch.run([*WCSAC, *args, f"hydra.run.dir={tmp_path / 'real'}"], timeout=300)
    assert (forked.returncode, real.returncode) == (0, 0), (forked.stderr[-2000:], real.stderr[-2000:])
    for name in ("progress.csv", "eval.json"):
        assert (tmp_path / "forked" / name).read_bytes() == (tmp_path / "real" / name).read_bytes(), name
    settings = [json.loads((tmp_path / d / "settings.json").read_text().replace(str(tmp_path / d), "RUN"))
                for d in ("forked", "real")]
    for s in settings:
        s.pop("history")  # when each was started
    assert settings[0] == settings[1]
    # The run's own printout reaches the caller, not the test process's captured streams.
    assert "expected cost EC" in forked.stdout and forked.stdout.count("expected cost EC") == 1


def test_a_refusal_exits_1_with_its_message_on_stderr(tmp_path):
    done = launch.run([*WCSAC, "alpha=2", f"hydra.run.dir={tmp_path}"], timeout=120)
    assert done.returncode == 1 and "alpha=2 is not allowed" in done.stderr and "Traceback" not in done.stderr


def test_a_forked_run_is_a_process_that_can_be_killed(tmp_path):
    proc = launch.start([*WCSAC, *TINY, "total_frames=100000", f"hydra.run.dir={tmp_path}"])
    assert isinstance(proc, launch.Forked) and proc.pid != os.getpid() and proc.poll() is None
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait(timeout=30) == -signal.SIGKILL


def test_what_cannot_be_forked_runs_as_a_subprocess(monkeypatch):
    assert launch.forkable([*WCSAC, "alpha=0.5"])
    assert launch.forkable([*WCSAC], env={**os.environ, "TORCHRL_SAFE_TEST_SIGKILL_AT_FRAMES": "100"})
    assert not launch.forkable([*WCSAC], env={**os.environ, "RL_WARNINGS": "True"})  # read by torchrl's import
    assert not launch.forkable([sys.executable, "-c", "print(1)"])
    assert not launch.forkable(["/usr/bin/python3", WCSAC[1]])  # another interpreter
    assert not launch.forkable([sys.executable, "/tmp/elsewhere.py"])
    assert launch.forkable([sys.executable, "recipes/wcsac.py"], cwd=REPO)  # relative to the command's cwd
    assert not launch.forkable([sys.executable, "recipes/wcsac.py"], cwd=REPO / "tests")
    monkeypatch.setenv(launch.FORCE_SUBPROCESS, "1")
    assert not launch.forkable([*WCSAC])
    done = launch.run([sys.executable, "-c", "import os; print(os.getpid())"], timeout=60)
    assert done.returncode == 0 and int(done.stdout) != os.getpid()
