"""Short animations of elites walking, for the map report (offscreen, MuJoCo EGL).

Each clip is one noise-free episode of an elite's actor
(:func:`mmprl_rl.viz.render.record_rollout`), run to its end so that its distance is a
fresh evaluation comparable with the stored one, of which the first seconds are rendered
from the tracking camera and encoded as one animated image (WebP, or GIF where Pillow lacks
WebP). Which cells get a clip is :func:`clip_plan`'s choice: the map's best elites in the
map's own task, and the cells M-BOA tried in each adaptation scenario, in that scenario's
world.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["Clip", "ClipRequest", "clip_plan", "render_clip", "render_clips"]


@dataclass(frozen=True)
class ClipRequest:
    """One clip to render.

    Attributes:
        index: Flat cell index of the elite.
        scenario: Scenario to run it in (``"N"``: the intact robot).
        kind: ``"best"`` (one of the map's best, in the map's own task) or
            ``"adaptation"`` (a cell M-BOA tried in ``scenario``, in its world, as
            ``recipes/adapt_eval.py`` runs it).
        seed: Task seed of the episode (initial-state noise).
        max_steps: Episode cap (None: the domain's episode length; an adaptation clip
            takes its runs' cap).
    """

    index: int
    scenario: str
    kind: str
    seed: int = 0
    max_steps: int | None = None


@dataclass(frozen=True)
class Clip:
    """A rendered clip.

    Attributes:
        request: What was rendered.
        distance: Distance (m) of the whole fresh episode.
        steps: Control steps of that episode (fewer than the cap: the robot fell).
        fell: Whether the episode ended by a fall.
        seconds: Seconds of the episode shown.
        mime: ``"image/webp"`` or ``"image/gif"``.
        payload: The encoded animation.
    """

    request: ClipRequest
    distance: float
    steps: int
    fell: bool
    seconds: float
    mime: str
    payload: bytes


def clip_plan(columns: Mapping[str, np.ndarray], *, top: int,
              adaptation: Mapping[str, Any] | None = None) -> list[ClipRequest]:
    """The clips of a report: the ``top`` best elites (by stored distance) in the map's
    task, and per adaptation scenario up to ``top`` cells M-BOA tried there.

    Per scenario the tried cells are taken in the order they were first tried over the
    runs when the runs record every tested cell, else the cells known to be tried (the
    first trial, then each run's best cell), most often chosen first.

    Args:
        columns: ``index`` and ``performance`` of every elite.
        top: Clips of each group (0: none).
        adaptation: :func:`~mmprl_rl.report.data.adaptation_data`'s result.
    """
    if top < 0:
        raise ValueError(f"top must be >= 0, got {top}")
    index = np.asarray(columns["index"], dtype=np.int64)
    order = np.argsort(-np.asarray(columns["performance"], dtype=np.float64), kind="stable")
    plan = [ClipRequest(int(i), "N", "best") for i in index[order[:top]]]
    if adaptation is None or top == 0:
        return plan
    for name in adaptation["scenarios"]:
        runs = adaptation["runs"][name]
        counts: dict[int, int] = {}
        seeds: dict[int, int] = {}
        if runs["tested"] is not None:
            for seed, tested in zip(runs["seed"], runs["tested"], strict=True):
                for cell in tested or ():
                    counts.setdefault(cell, 0)
                    seeds.setdefault(cell, seed)
            chosen = list(counts)
        else:
            best = int(index[order[0]])
            counts[best] = len(runs["run"])
            seeds[best] = runs["seed"][0]
            for seed, cell in zip(runs["seed"], runs["best_index"], strict=True):
                counts[cell] = counts.get(cell, 0) + 1
                seeds.setdefault(cell, seed)
            chosen = sorted(counts, key=lambda c: -counts[c])  # stable: first tried first
        cap = adaptation.get("config", {}).get("max_steps")
        plan += [ClipRequest(c, name, "adaptation", seeds[c], cap) for c in chosen[:top]]
    return plan


def _encode(images: Sequence[np.ndarray], duration_ms: int) -> tuple[str, bytes]:
    from PIL import Image, features

    frames = [Image.fromarray(img) for img in images]
    buffer = io.BytesIO()
    if features.check("webp"):
        frames[0].save(buffer, format="WEBP", save_all=True, append_images=frames[1:],
                       duration=duration_ms, loop=0, quality=60, method=4)
        return "image/webp", buffer.getvalue()
    frames[0].save(buffer, format="GIF", save_all=True, append_images=frames[1:],
                   duration=duration_ms, loop=0)
    return "image/gif", buffer.getvalue()


def render_clip(archive: Any, request: ClipRequest, *, seconds: float = 4.0, fps: float = 15.0,
                width: int = 200, height: int = 150) -> Clip:
    """Runs and renders one clip.

    Args:
        archive: A :class:`~mmprl_rl.archive.GridArchive` (its actors are used).
        request: The elite, scenario, seed and episode cap.
        seconds: Episode time shown (from the start).
        fps: Frames per second of the animation (at most one per control step).
        width: Frame width in pixels.
        height: Frame height in pixels.
    """
    from mmprl_rl.networks import actor_from_params
    from mmprl_rl.viz.render import record_rollout, render_frames

    if not seconds > 0 or not fps > 0:
        raise ValueError(f"seconds and fps must be > 0, got {seconds} and {fps}")
    cell = tuple(int(c) for c in np.unravel_index(request.index, archive.grid_shape))
    actor = actor_from_params(archive.network_config, archive.snapshot(cell)["actor"])
    task_kwargs = None
    if request.kind == "best":  # the map's own task (e.g. the hexapod's stairs)
        task_kwargs = dict((archive.config or {}).get("task_kwargs") or {})
    rollout = record_rollout(actor, archive.domain, scenario=request.scenario,
                             seed=request.seed, max_steps=request.max_steps,
                             task_kwargs=task_kwargs)
    dt = rollout.control_timestep
    every = max(1, int(round(1.0 / (fps * dt))))
    last = min(rollout.steps, max(1, int(round(seconds / dt))))
    steps = list(range(0, last + 1, every))
    mime, payload = _encode(render_frames(rollout, steps, width=width, height=height),
                            max(20, int(round(1000 * every * dt))))
    return Clip(request=request, distance=float(rollout.performance), steps=rollout.steps,
                fell=rollout.terminated, seconds=last * dt, mime=mime, payload=payload)


def render_clips(archive: Any, plan: Sequence[ClipRequest], *, progress: Any = None,
                 **options: Any) -> list[Clip]:
    """:func:`render_clip` for each request of ``plan`` (``options`` are its keyword
    options); ``progress`` is called with ``(done, total)`` after each clip."""
    clips = []
    for done, request in enumerate(plan, start=1):
        clips.append(render_clip(archive, request, **options))
        if progress is not None:
            progress(done, len(plan))
    return clips
