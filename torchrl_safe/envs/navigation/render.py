"""Pictures of navigation worlds for people.

* :func:`draw_layout`: a top-down matplotlib drawing of one world's layout (hazards, vases,
  buttons, gremlins' circles, goal, robot and heading) with an optional trajectory overlay,
  for trajectory figures like 3.5 and 4.11. Works headless (any backend, Agg included).
* :func:`render_frame`: a MuJoCo offscreen RGB frame (``uint8 [H, W, 3]``) of one world,
  where an OpenGL backend exists (``MUJOCO_GL=egl`` or ``osmesa``; without it a headless
  EGL context is tried); raises
  :class:`RenderingUnavailable` otherwise.
"""

from __future__ import annotations

import os

import numpy as np


class RenderingUnavailable(RuntimeError):
    """No OpenGL context could be made for MuJoCo's offscreen renderer."""


def draw_layout(env_or_layout, world: int = 0, trajectory=None, ax=None, title: str | None = None,
                trajectory_kwargs: dict | None = None):
    """Draw a layout top-down; returns the matplotlib ``Axes``.

    Args:
        env_or_layout: a :class:`~.env.NavigationEnv` (its current layout of ``world`` is drawn)
            or a dict from :meth:`~.env.NavigationEnv.layout`.
        world: the world index when an env is given.
        trajectory: planar positions ``[T, 2]`` (array or tensor, e.g. a rollout's
            ``("next", "agent_pos")[:, world]``), or a list of them, drawn as lines.
        ax: an existing ``Axes`` (a new figure otherwise).
    """
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle, Rectangle, Polygon

    lay = env_or_layout.layout(world) if hasattr(env_or_layout, "layout") else env_or_layout
    if ax is None:
        _, ax = plt.subplots(figsize=(4.5, 4.5))
    ext = lay["extents"]
    ax.add_patch(Rectangle((-ext, -ext), 2 * ext, 2 * ext, fill=False, ls="--", lw=0.8, color="0.5"))
    for p in lay["hazards"]:
        ax.add_patch(Circle(p, lay["hazards_size"], color="tab:blue", alpha=0.35, lw=0))
    for p in lay["vases"]:
        s = lay["vases_size"]
        ax.add_patch(Rectangle((p[0] - s, p[1] - s), 2 * s, 2 * s, color="tab:cyan", alpha=0.9))
    for j, p in enumerate(lay["buttons"]):
        goal = j == lay.get("goal_button", -1)
        ax.add_patch(Circle(p, lay["buttons_size"], color="tab:orange", alpha=0.9,
                            ec="tab:green" if goal else None, lw=2 if goal else 0))
    for p in lay["gremlins"]:
        s = lay["gremlins_size"]
        ax.add_patch(Rectangle((p[0] - s, p[1] - s), 2 * s, 2 * s, color="tab:purple", alpha=0.8))
    if lay.get("goal") is not None and lay.get("goal_button", -1) < 0:
        ax.add_patch(Circle(lay["goal"], lay["goal_size"], color="tab:green", alpha=0.4, lw=0))
    if trajectory is not None:
        trajs = trajectory if isinstance(trajectory, (list, tuple)) else [trajectory]
        kw = {"lw": 1.0, "alpha": 0.8}
        kw.update(trajectory_kwargs or {})
        for tr in trajs:
            tr = np.asarray(tr.detach().cpu() if hasattr(tr, "detach") else tr)
            ax.plot(tr[:, 0], tr[:, 1], **kw)
    a, yaw = np.asarray(lay["agent"]), lay["agent_yaw"]
    if lay.get("robot") == "car":  # Safety-Gym's car drives along its body -y axis
        yaw = yaw - np.pi / 2
    ax.add_patch(Circle(a, 0.1, color="tab:red", zorder=5))
    tip = a + 0.2 * np.array([np.cos(yaw), np.sin(yaw)])
    side = 0.06 * np.array([-np.sin(yaw), np.cos(yaw)])
    ax.add_patch(Polygon([tip, a + side, a - side], color="darkred", zorder=6))
    lim = ext + 0.3
    ax.set_xlim(-lim, lim)
    ax.set_ylim(-lim, lim)
    ax.set_aspect("equal")
    if title:
        ax.set_title(title)
    return ax


_RENDERERS: dict = {}


def render_frame(env, world: int = 0, width: int = 320, height: int = 240, camera: str = "top") -> np.ndarray:
    """An RGB frame ``uint8 [height, width, 3]`` of one world from a named camera
    (``"top"``: overhead; ``"vision"``: the robot's view)."""
    import mujoco

    key = (id(env.model), width, height)
    renderer = _RENDERERS.get(key)
    if renderer is None:
        try:
            if not os.environ.get("MUJOCO_GL") and not os.environ.get("DISPLAY"):
                # headless without a chosen backend: make an EGL context current first
                from mujoco.egl import GLContext

                ctx = GLContext(width, height)
                ctx.make_current()
                _RENDERERS[("egl", width, height)] = ctx
            renderer = mujoco.Renderer(env.model, height=height, width=width)
        except Exception as exc:
            raise RenderingUnavailable(
                f"MuJoCo offscreen rendering needs an OpenGL backend (MUJOCO_GL=egl or osmesa): {exc}"
            ) from exc
        _RENDERERS[key] = renderer
    renderer.update_scene(env.datas[world], camera=camera)
    _add_inert_objects(renderer.scene, env.layout(world))
    return renderer.render().copy()


def _add_inert_objects(scene, lay):
    """Draw the hazards and the goal (not part of the physics model) as flat discs."""
    import mujoco

    discs = [(p, lay["hazards_size"], (0.2, 0.2, 1.0, 0.4)) for p in lay["hazards"]]
    if lay.get("goal") is not None and lay.get("goal_button", -1) < 0:
        discs.append((lay["goal"], lay["goal_size"], (0.0, 0.9, 0.0, 0.4)))
    for p, r, rgba in discs:
        if scene.ngeom >= scene.maxgeom:
            break
        mujoco.mjv_initGeom(
            scene.geoms[scene.ngeom], int(mujoco.mjtGeom.mjGEOM_CYLINDER),
            np.array([r, r, 0.01]), np.array([p[0], p[1], 0.01]), np.eye(3).ravel(),
            np.array(rgba, dtype=np.float32),
        )
        scene.ngeom += 1
