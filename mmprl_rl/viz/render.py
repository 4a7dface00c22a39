"""Offscreen time-lapse renders of a policy's walk (paper Figs. 1 and 6).

The paper shows a Walker2D walking as a time lapse: several poses of one episode side by
side ("from time steps 50 to 500"). Here an episode is simulated once, noise-free, with the
domain's own dm_control environment, and every physics state is recorded
(:func:`record_rollout`); images are then rendered from the recorded states with MuJoCo's
offscreen renderer:

* :func:`save_strip`: a strip of frames from the domain's tracking camera, each titled
  with its time and forward position (PNG);
* :func:`save_overlay`: one wide image from a fixed side camera in which the poses are
  composited over the empty scene, the classic time lapse of the paper's figures (PNG);
* :func:`save_gif`: an animation of the episode (GIF, through Pillow).

Rendering needs an OpenGL backend; on a machine without a display use EGL: set
``MUJOCO_GL=egl`` in the environment, or in ``os.environ`` before anything imports
``mmprl_rl`` (which imports dm_control); the recipes do. This module sets it as a default
too (:func:`mmprl_rl.mujoco_gl.prepare_mujoco_gl`), which only helps when nothing
imported dm_control before it. A ``MUJOCO_GL`` that cannot render is refused when a
renderer is made (:func:`mmprl_rl.mujoco_gl.check_rendering`), not when this module is
imported.
"""

from __future__ import annotations

from mmprl_rl.mujoco_gl import prepare_mujoco_gl

prepare_mujoco_gl()

from collections.abc import Sequence  # noqa: E402
from dataclasses import dataclass  # noqa: E402
from pathlib import Path  # noqa: E402
from typing import Any  # noqa: E402

import numpy as np  # noqa: E402
import torch  # noqa: E402
from dm_control.rl import control  # noqa: E402
from torch import nn  # noqa: E402

from mmprl_rl.mujoco_gl import check_rendering  # noqa: E402
from mmprl_rl.sim.envs import make_dm_env  # noqa: E402

__all__ = ["Rollout", "record_rollout", "render_frames", "save_gif", "save_overlay",
           "save_strip"]


@dataclass
class Rollout:
    """One recorded, noise-free episode of a policy.

    Attributes:
        env: The dm_control environment it ran in (its physics is used for rendering).
        states: Physics state (``Physics.get_state()``) after each control step, with the
            reset state first: ``(steps + 1, state_size)``.
        x_positions: Forward position at each recorded state, ``(steps + 1,)``.
        control_timestep: Seconds per control step.
        performance: Forward distance covered (m), the paper's performance.
        episode_return: Sum of rewards.
        steps: Control steps until the episode ended (a fall or the step limit).
        terminated: Whether the episode ended by a fall.
    """

    env: control.Environment
    states: np.ndarray
    x_positions: np.ndarray
    control_timestep: float
    performance: float
    episode_return: float
    steps: int
    terminated: bool

    @property
    def times(self) -> np.ndarray:
        """Time (s) of each recorded state."""
        return np.arange(self.states.shape[0]) * self.control_timestep


def _x(observation: Any) -> float:
    return float(np.asarray(observation["x_position"]).reshape(-1)[0])


@torch.no_grad()
def record_rollout(actor: nn.Module, domain: str = "walker2d", *, scenario: str = "N",
                   seed: int = 0, max_steps: int | None = None,
                   task_kwargs: dict[str, Any] | None = None,
                   env: control.Environment | None = None) -> Rollout:
    """Runs ``actor`` for one noise-free episode and records every physics state.

    Args:
        actor: A TorchRL actor (TensorDictModule ``"observation" -> "action"``) or its
            plain network.
        domain: Domain name.
        scenario: Scenario name (e.g. ``"N"``, ``"L3"``).
        seed: Seed of the task (initial-state noise, terrain).
        max_steps: Episode cap (None: the domain's episode length).
        task_kwargs: Extra arguments of the domain's ``load``.
        env: Use this environment instead of building one (it is reset here).

    Returns:
        The :class:`Rollout`.
    """
    if max_steps is not None and max_steps < 1:
        raise ValueError(f"max_steps must be >= 1 or None, got {max_steps}")
    net = getattr(actor, "module", actor)
    if env is None:
        env = make_dm_env(domain, scenario=scenario, seed=seed, **dict(task_kwargs or {}))
    ts = env.reset()
    physics = env.physics
    states = [physics.get_state().copy()]
    xs = [_x(ts.observation)]
    total = 0.0
    steps = 0
    terminated = False
    while not ts.last() and (max_steps is None or steps < max_steps):
        obs = torch.as_tensor(ts.observation["observation"], dtype=torch.float32)
        action = net(obs).numpy().astype(np.float64)
        ts = env.step(action)
        total += float(ts.reward)
        steps += 1
        states.append(physics.get_state().copy())
        xs.append(_x(ts.observation))
        terminated = bool(ts.last() and ts.discount == 0.0)
    return Rollout(env=env, states=np.stack(states), x_positions=np.asarray(xs),
                   control_timestep=float(env.control_timestep()),
                   performance=xs[-1] - xs[0], episode_return=total, steps=steps,
                   terminated=terminated)


def _set_state(rollout: Rollout, step: int) -> None:
    physics = rollout.env.physics
    physics.set_state(rollout.states[step])
    physics.forward()


def _pick(rollout: Rollout, num_frames: int, first: int, last: int | None) -> list[int]:
    if num_frames < 1:
        raise ValueError(f"num_frames must be >= 1, got {num_frames}")
    last = rollout.steps if last is None else min(int(last), rollout.steps)
    first = max(0, min(int(first), last))
    return sorted({int(round(s)) for s in np.linspace(first, last, num_frames)})


def render_frames(rollout: Rollout, steps: Sequence[int], *, width: int = 320,
                  height: int = 240, camera: str | int = "track") -> list[np.ndarray]:
    """Images ``(height, width, 3)`` uint8 of the recorded states at ``steps``.

    Args:
        rollout: A recorded episode.
        steps: Control steps (0 = the reset state) to render.
        width: Image width in pixels.
        height: Image height in pixels.
        camera: A camera of the domain's model (name or id); both domains define a
            tracking camera ``"track"``.
    """
    for s in steps:
        if not 0 <= int(s) < rollout.states.shape[0]:
            raise ValueError(f"step {s} outside the recorded episode [0, {rollout.steps}]")
    physics = rollout.env.physics
    if isinstance(camera, str):
        camera = physics.model.name2id(camera, "camera")
    images = []
    with _renderer(rollout, width, height) as renderer:
        for s in steps:
            _set_state(rollout, int(s))
            renderer.update_scene(physics.data.ptr, camera=int(camera))
            images.append(renderer.render().copy())
    return images


class _renderer:
    """A ``mujoco.Renderer`` of the rollout's model (its offscreen buffer grown to fit)."""

    def __init__(self, rollout: Rollout, width: int, height: int) -> None:
        import mujoco

        check_rendering()  # a MUJOCO_GL that cannot render: one line naming it
        model = rollout.env.physics.model.ptr
        model.vis.global_.offwidth = max(int(model.vis.global_.offwidth), int(width))
        model.vis.global_.offheight = max(int(model.vis.global_.offheight), int(height))
        try:
            self.renderer = mujoco.Renderer(model, height=int(height), width=int(width))
        except mujoco.FatalError as err:
            raise RuntimeError(
                f"MuJoCo could not create an offscreen OpenGL context ({err}); on a machine "
                f"without a display set MUJOCO_GL=egl in the environment, before Python "
                f"imports dm_control or mmprl_rl") from err

    def __enter__(self) -> Any:
        return self.renderer

    def __exit__(self, *exc: Any) -> None:
        self.renderer.close()


def save_strip(rollout: Rollout, path: str | Path, *, num_frames: int = 8, first: int = 50,
               last: int | None = 500, width: int = 320, height: int = 240,
               camera: str | int = "track", title: str = "") -> Path:
    """A PNG strip of ``num_frames`` evenly spaced frames between steps ``first`` and ``last``.

    Steps beyond the end of the episode (a fall) are clipped to its last step.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    steps = _pick(rollout, num_frames, first, last)
    images = render_frames(rollout, steps, width=width, height=height, camera=camera)
    fig, axes = plt.subplots(1, len(images), figsize=(2.4 * len(images), 2.4 * height / width
                                                       + 0.5), squeeze=False)
    for axis, img, s in zip(axes[0], images, steps, strict=True):
        axis.imshow(img)
        axis.set_axis_off()
        axis.set_title(f"t={s * rollout.control_timestep:.2f} s\n"
                       f"x={rollout.x_positions[s] - rollout.x_positions[0]:.2f} m",
                       fontsize=8)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _savefig(fig, path)


def save_overlay(rollout: Rollout, path: str | Path, *, num_frames: int = 8, first: int = 50,
                 last: int | None = 500, width: int = 1600, height: int = 360,
                 elevation: float = -5.0, threshold: int = 24, title: str = "") -> Path:
    """One wide time-lapse image: the poses at ``num_frames`` steps over the empty scene.

    A fixed side camera frames the whole path (at least 5 centre-of-mass heights away); each pose
    is rendered, and the pixels that differ from a render of the scene without the robot
    (moved 1 km away) by more than ``threshold`` (0-255, summed over the colour channels)
    are pasted onto that background, later poses over earlier ones.
    """
    from PIL import Image

    steps = _pick(rollout, num_frames, first, last)
    physics = rollout.env.physics
    xs = rollout.x_positions[steps]
    fovy = float(physics.model.vis.global_.fovy)
    _set_state(rollout, steps[0])
    com = physics.data.subtree_com[1]  # the robot's root body
    size = max(float(com[2]), 0.1)  # height of its centre of mass: the robot's scale
    span = float(xs.max() - xs.min()) + 2.0 * size
    distance = max(5.0 * size,
                   span / (2 * np.tan(np.radians(fovy) / 2) * width / height) * 1.05)
    lookat = np.array([float(xs.mean()), float(com[1]), 0.6 * float(com[2])])

    import mujoco

    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.lookat[:] = lookat
    cam.distance, cam.azimuth, cam.elevation = distance, 90.0, elevation
    with _renderer(rollout, width, height) as renderer:
        def render() -> np.ndarray:
            renderer.update_scene(physics.data.ptr, camera=cam)
            return renderer.render().astype(np.int32)

        # background: the first pose shifted far out of view along x
        _set_state(rollout, steps[0])
        physics.data.qpos[0] += 1000.0
        physics.forward()
        background = render()
        composite = background.copy()
        for s in steps:
            _set_state(rollout, s)
            img = render()
            mask = np.abs(img - background).sum(axis=-1) > threshold
            composite[mask] = img[mask]
    out = Image.fromarray(composite.astype(np.uint8))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if title:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig = plt.figure(figsize=(width / 100, height / 100 + 0.4))
        ax = fig.add_axes((0, 0, 1, height / (height + 40)))
        ax.imshow(np.asarray(out))
        ax.set_axis_off()
        fig.suptitle(title, fontsize=10, y=0.99)
        return _savefig(fig, path, tight=False)
    out.save(path)
    return path


def save_gif(rollout: Rollout, path: str | Path, *, every: int = 4, width: int = 320,
             height: int = 240, camera: str | int = "track", speed: float = 1.0) -> Path:
    """An animated GIF of the episode, one frame every ``every`` control steps.

    Args:
        rollout: A recorded episode.
        path: Output ``.gif``.
        every: Control steps between frames.
        width: Frame width in pixels.
        height: Frame height in pixels.
        camera: Camera name or id.
        speed: Playback speed relative to real time (GIF frame durations are whole
            milliseconds, at least 20 ms in most viewers).
    """
    from PIL import Image

    if every < 1:
        raise ValueError(f"every must be >= 1, got {every}")
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    steps = list(range(0, rollout.steps + 1, every))
    images = render_frames(rollout, steps, width=width, height=height, camera=camera)
    frames = [Image.fromarray(img) for img in images]
    duration = max(20, int(round(1000 * every * rollout.control_timestep / speed)))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    frames[0].save(path, save_all=True, append_images=frames[1:], duration=duration, loop=0)
    return path


def _savefig(fig: Any, path: str | Path, *, tight: bool = True) -> Path:
    from mmprl_rl.viz.plotting import save_figure

    return save_figure(fig, path, dpi=100, bbox_inches="tight" if tight else None)
