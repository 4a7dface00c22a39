"""``MUJOCO_GL``, MuJoCo's choice of OpenGL backend, set before MuJoCo loads.

MuJoCo (``import mujoco``, which TorchRL, dm_control and the domains import) and
dm_control check ``MUJOCO_GL`` when they are imported, not when they render: a value they
do not know (``MUJOCO_GL=bogus``) raises ``RuntimeError`` at import and kills every
command, rendering or not. :func:`prepare_mujoco_gl` runs at the start of every command,
before anything imports MuJoCo: it sets the headless default (EGL) when the variable is
unset, and replaces a value MuJoCo does not know with ``disable`` (MuJoCo and dm_control
then load without a renderer) while it remembers the value asked for. A command that
does not render runs as if the variable were unset; rendering checks
:func:`check_rendering` first, which names the bad value and the allowed ones in one
line. The remembered value is kept in the environment, so the processes a run starts
(Ray workers, collectors) know it too.

This module imports nothing but the standard library, so a command imports it first.
"""

from __future__ import annotations

import os

__all__ = ["ALLOWED", "REQUESTED_VARIABLE", "MujocoGLError", "check_rendering",
           "prepare_mujoco_gl"]

ALLOWED: tuple[str, ...] = ("egl", "osmesa", "glfw")
"""The rendering backends a user may name in ``MUJOCO_GL`` (Linux)."""

REQUESTED_VARIABLE = "MMPRL_MUJOCO_GL_REQUESTED"
"""Where :func:`prepare_mujoco_gl` keeps a ``MUJOCO_GL`` value it replaced."""

# What both MuJoCo (mujoco/rendering/classic/gl_context.py) and dm_control
# (dm_control/_render/constants.py) accept; dm_control compares exactly.
_RENDERING = ("egl", "osmesa", "glfw", "on", "enable", "enabled", "true", "1", "")
_OFF = ("off", "disable", "disabled", "false", "0")


class MujocoGLError(ValueError):
    """Rendering asked for with a ``MUJOCO_GL`` that cannot render (one-line message)."""


def prepare_mujoco_gl(*, default: str = "egl") -> str | None:
    """Makes ``MUJOCO_GL`` one that MuJoCo and dm_control import with; call it before
    anything imports MuJoCo.

    Unset: ``default`` (EGL renders without a display). A known value is kept (in lower
    case, as MuJoCo reads it and dm_control needs it). Any other
    is replaced by ``disable`` and kept in :data:`REQUESTED_VARIABLE` for
    :func:`check_rendering`. Calling it again (or in a child process) changes nothing.

    Args:
        default: The backend when ``MUJOCO_GL`` is unset.

    Returns:
        The replaced value, or None when ``MUJOCO_GL`` was usable.
    """
    requested = os.environ.get(REQUESTED_VARIABLE)
    if requested is not None:
        return requested
    value = os.environ.get("MUJOCO_GL")
    if value is None:
        os.environ["MUJOCO_GL"] = default
        return None
    known = value.strip().lower()
    if known in _RENDERING or known in _OFF:
        os.environ["MUJOCO_GL"] = known  # MuJoCo lower-cases it, dm_control does not
        return None
    os.environ[REQUESTED_VARIABLE] = value
    os.environ["MUJOCO_GL"] = "disable"
    return value


def check_rendering() -> None:
    """Raises :class:`MujocoGLError` when ``MUJOCO_GL`` cannot render.

    Raises:
        MujocoGLError: :func:`prepare_mujoco_gl` replaced the user's value, or the user
            turned rendering off (``MUJOCO_GL=disable``, ``off``, ...).
    """
    requested = os.environ.get(REQUESTED_VARIABLE)
    value = os.environ.get("MUJOCO_GL", "").strip().lower()
    if requested is None and value not in _OFF:
        return
    shown = requested if requested is not None else value
    allowed = ", ".join(ALLOWED)
    if requested is None:
        raise MujocoGLError(f"MUJOCO_GL={shown} turns MuJoCo's rendering off: this command "
                            f"renders, set MUJOCO_GL to one of {allowed} (egl without a "
                            f"display)")
    raise MujocoGLError(f"MUJOCO_GL={shown} is not one of the allowed values ({allowed}): "
                        f"set one of them to render (egl without a display)")
