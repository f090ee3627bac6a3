"""Rendering of navigation layouts: matplotlib top-down (headless) and MuJoCo frames."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from torchrl_safe.envs import make_env  # noqa: E402
from torchrl_safe.envs.navigation.render import draw_layout  # noqa: E402


@pytest.mark.parametrize("name", ["pointgoal", "carbutton", "sagui_semidynamic"])
def test_draw_layout_with_trajectory(tmp_path, name):
    env = make_env(name, batch_size=2, seed=0)
    r = env.rollout(30)
    ax = draw_layout(env, world=1, trajectory=r["next", "agent_pos"][1], title=name)
    lay = env.layout(1)
    n_objects = len(lay["hazards"]) + len(lay["vases"]) + len(lay["buttons"]) + len(lay["gremlins"])
    assert len(ax.patches) >= n_objects + 2  # objects, extents, robot (+ goal)
    assert len(ax.lines) == 1
    np.testing.assert_allclose(ax.lines[0].get_xydata(), r["next", "agent_pos"][1].numpy(), atol=1e-6)
    path = tmp_path / f"{name}.png"
    ax.figure.savefig(path)
    assert path.stat().st_size > 1000


_FRAME_SCRIPT = """
import numpy as np
from torchrl_safe.envs import make_env
from torchrl_safe.envs.navigation.render import RenderingUnavailable, render_frame
env = make_env("pointgoal", seed=0)
env.reset()
try:
    f = render_frame(env, width=64, height=48)
except RenderingUnavailable as exc:
    print("UNAVAILABLE", exc)
else:
    print("FRAME", f.shape, f.dtype, float(f.std()))
"""


def test_mujoco_frame_or_skip():
    # in a subprocess: a broken GL stack may abort the interpreter instead of raising
    import subprocess
    import sys

    out = subprocess.run([sys.executable, "-c", _FRAME_SCRIPT], capture_output=True, text=True, timeout=120)
    if "FRAME" not in out.stdout:
        pytest.skip(f"no offscreen GL here: {out.stdout.strip()[-200:]} {out.stderr.strip()[-200:]}")
    line = out.stdout.split("FRAME", 1)[1].split()
    assert line[:3] == ["(48,", "64,", "3)"] and line[3] == "uint8"
    assert float(line[4]) > 0
