"""A small tmpfs for the tests of a full or read-only disk (skips where mount is refused)."""

import contextlib
import subprocess

import pytest


@contextlib.contextmanager
def tmpfs(path, options):
    """Mounts a tmpfs with ``options`` (e.g. ``"size=64k"``, ``"ro,size=1m"``) at ``path``."""
    path.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", options, "tmpfs", str(path)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({proc.stderr.strip() or 'not root'})")
    try:
        yield path
    finally:
        subprocess.run(["umount", "--lazy", str(path)], check=False)  # a file may be open
