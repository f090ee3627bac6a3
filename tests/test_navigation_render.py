"""Rendering of navigation layouts: matplotlib top-down (headless) and MuJoCo frames."""

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
import pytest  # noqa: E402

from torchrl_safe.envs import make_env  # noqa: E402
from torchrl_safe.envs.navigation.render import RenderingUnavailable, draw_layout, render_frame  # noqa: E402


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


def test_mujoco_frame_or_skip():
    env = make_env("pointgoal", seed=0)
    env.reset()
    try:
        frame = render_frame(env, width=64, height=48)
    except RenderingUnavailable as exc:
        pytest.skip(str(exc))
    assert frame.shape == (48, 64, 3) and frame.dtype == np.uint8
    assert frame.std() > 0
