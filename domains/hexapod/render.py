"""Offscreen figures of the hexapod for docs/hexapod.md (MuJoCo's EGL backend, no display).

    MUJOCO_GL=egl .venv/bin/python -m domains.hexapod.render --out docs/img

Writes hexapod_neutral.png (leg numbers), hexapod_top.png (the paper's Fig. 2 view: legs,
forward arrow, the 12 observation grid points), hexapod_T3.png, hexapod_gait.png (one
cycle of the open-loop tripod gait), hexapod_stairs.png (training terrain) and
hexapod_staircase_S10.png.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np


def _project(camera, points: np.ndarray) -> np.ndarray:
    """Pixel (u, v) of world points under a dm_control camera."""
    hom = np.concatenate([points, np.ones((len(points), 1))], axis=1)
    uvw = hom @ camera.matrix.T
    return uvw[:, :2] / uvw[:, 2:3]


def _settle(env, steps: int = 30) -> None:
    env.reset()
    for _ in range(steps):
        env.step(np.zeros(18))


def render_all(out: Path, *, width: int = 960, height: int = 720) -> list[Path]:
    """Renders every figure into ``out``; returns the written paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from dm_control.mujoco.engine import Camera, MovableCamera

    from domains import hexapod
    from domains.hexapod.gaits import tripod_gait

    out.mkdir(parents=True, exist_ok=True)
    written = []

    def save(fig, name: str) -> None:
        path = out / name
        fig.savefig(path, dpi=100, bbox_inches="tight", pad_inches=0.02)
        plt.close(fig)
        written.append(path)

    def figure(img: np.ndarray):
        fig = plt.figure(figsize=(img.shape[1] / 100, img.shape[0] / 100))
        ax = fig.add_axes((0, 0, 1, 1))
        ax.imshow(img)
        ax.set_axis_off()
        return fig, ax

    def feet(physics) -> np.ndarray:
        return np.array([physics.named.data.site_xpos[f"foot_{k}"] for k in range(6)])

    # Neutral stance with leg numbers.
    env = hexapod.load("walk", scenario="N", random=0)
    _settle(env)
    p = env.physics
    cam = Camera(p, height, width, camera_id="track")
    fig, ax = figure(cam.render())
    for k, (u, v) in enumerate(_project(cam, feet(p))):
        ax.annotate(str(k), (u, v), xytext=(0, -28), textcoords="offset points", ha="center",
                    fontsize=18, color="white",
                    bbox={"boxstyle": "circle", "fc": "green", "ec": "none"})
    save(fig, "hexapod_neutral.png")

    # Top view, forward up: legs, forward arrow, observation grid.
    cam = Camera(p, height, width, camera_id="top")
    fig, ax = figure(cam.render())
    for k, (u, v) in enumerate(_project(cam, feet(p))):
        ax.annotate(str(k), (u, v), ha="center", va="center", fontsize=18, color="white",
                    bbox={"boxstyle": "circle", "fc": "green", "ec": "none"})
    grid = np.concatenate([p.grid_points(), np.zeros((12, 1))], axis=1)
    uv = _project(cam, grid)
    ax.plot(uv[:, 0], uv[:, 1], "o", color="red", markersize=9)
    base, tip = _project(cam, np.array([[0.0, 0.0, 0.25], [0.25, 0.0, 0.25]]))
    ax.annotate("", tip, base, arrowprops={"arrowstyle": "->", "lw": 3, "color": "yellow"})
    ax.text(*tip, "  +x (forward)", color="yellow", fontsize=14, va="center")
    save(fig, "hexapod_top.png")

    # T3: leg 3's toe replaced by a 1 mm link.
    env = hexapod.load("walk", scenario="T3", random=0)
    _settle(env)
    cam = Camera(env.physics, height, width, camera_id="track")
    fig, ax = figure(cam.render())
    (u, v), = _project(cam, feet(env.physics)[3:4])
    ax.annotate("leg 3: toe is a 1 mm link", (u, v), xytext=(-40, -80),
                textcoords="offset points", fontsize=16, color="white",
                arrowprops={"arrowstyle": "->", "lw": 2, "color": "red"},
                bbox={"fc": "red", "ec": "none"})
    save(fig, "hexapod_T3.png")

    # One cycle of the 1 Hz tripod gait after 10 s of walking, a frame every 0.1 s.
    env = hexapod.load("walk", scenario="N", random=0)
    env.reset()
    frames, times, xs = [], [], []
    for k in range(220):
        env.step(tripod_gait(k * hexapod.CONTROL_TIMESTEP, frequency=1.0))
        if k >= 200 and k % 2 == 1:
            cam = MovableCamera(env.physics, height // 2, width // 2)
            cam.set_pose(lookat=env.physics.body_position(), distance=0.9, azimuth=90,
                         elevation=-15)
            frames.append(cam.render())
            times.append((k + 1) * hexapod.CONTROL_TIMESTEP)
            xs.append(env.physics.body_position()[0])
    fig, axes = plt.subplots(2, 5, figsize=(15, 4.6))
    for axis, img, t, x in zip(axes.ravel(), frames, times, xs, strict=True):
        axis.imshow(img)
        axis.set_axis_off()
        axis.set_title(f"t = {t:.1f} s, x = {x:.2f} m", fontsize=11)
    fig.tight_layout()
    save(fig, "hexapod_gait.png")

    # Terrains, from above and behind.
    for name, kwargs in {"hexapod_stairs.png": {"terrain": "stairs"},
                         "hexapod_staircase_S10.png": {"scenario": "S10"}}.items():
        env = hexapod.load(random=1, **kwargs)
        _settle(env, 5)
        cam = MovableCamera(env.physics, height, width)
        cam.set_pose(lookat=np.array([2.6, 0.3, 0.0]), distance=4.5, azimuth=25,
                     elevation=-22)
        fig, _ = figure(cam.render())
        save(fig, name)
    return written


def main() -> None:
    parser = argparse.ArgumentParser(description="Render the hexapod docs figures.")
    parser.add_argument("--out", type=Path, default=Path("docs/img"))
    args = parser.parse_args()
    for path in render_all(args.out):
        print(path)


if __name__ == "__main__":
    main()
