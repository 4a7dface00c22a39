"""Writes the map report: one self-contained HTML file (data, style and script inlined).

The page needs no network: the script (``report.js``) and style (``report.css``) beside
this module are pasted into ``report.html``; the data go into a
``<script type="application/json">`` element that the script parses once, and each clip
into its own ``<script type="text/plain">`` element, read only when its cell is clicked.
The script sets ``window.reportReady = true`` once the map is drawn and the page answers
the mouse.
"""

from __future__ import annotations

import base64
import json
import math
import os
import re
import tempfile
from collections.abc import Sequence
from importlib import resources
from pathlib import Path
from typing import Any

from mmprl_rl.report.clips import Clip
from mmprl_rl.report.data import FORMAT, ReportError

__all__ = ["report_html", "write_report"]

_TOKENS = re.compile(r"/\*(STYLE|SCRIPT|DATA|CLIPS|TITLE)\*/")


def _jsonable(value: Any) -> Any:
    """``value`` with every non-finite float replaced by None (JSON has no NaN)."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    return value


def _script_text(text: str) -> str:
    """Script text safe inside a ``<script>`` element (no ``</``)."""
    if "</" in text or "<!--" in text:
        raise ValueError("the report's script must not contain '</' or '<!--'")
    return text


def _json_text(value: Any) -> str:
    """JSON safe inside a ``<script>`` element: every ``<`` written as ``\\u003c``."""
    text = json.dumps(value, separators=(",", ":"), allow_nan=False)
    return text.replace("<", "\\u003c")


def _escape(text: str) -> str:
    return (text.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;")
            .replace('"', "&quot;"))


def report_html(data: dict[str, Any], clips: Sequence[Clip] = ()) -> str:
    """The report page for ``data`` (:func:`mmprl_rl.report.build.report_data`) and
    ``clips``, as one string."""
    files = resources.files("mmprl_rl.report")
    template = (files / "report.html").read_text(encoding="utf-8")
    entries, elements = [], []
    for k, clip in enumerate(clips):
        r = clip.request
        entries.append({"id": f"clip-{k}", "index": r.index, "scenario": r.scenario,
                        "kind": r.kind, "seed": r.seed, "distance": round(clip.distance, 4),
                        "steps": clip.steps, "fell": clip.fell,
                        "seconds": round(clip.seconds, 3), "mime": clip.mime,
                        "bytes": len(clip.payload)})
        elements.append(f'<script type="text/plain" id="clip-{k}">'
                        f'{base64.b64encode(clip.payload).decode("ascii")}</script>')
    payload = _jsonable({**data, "format": FORMAT, "clips": entries})
    parts = {
        "STYLE": (files / "report.css").read_text(encoding="utf-8"),
        "SCRIPT": _script_text((files / "report.js").read_text(encoding="utf-8")),
        "DATA": _json_text(payload),
        "CLIPS": "\n".join(elements),
        "TITLE": _escape(str(data.get("title", "map report"))),
    }
    return _TOKENS.sub(lambda m: parts[m.group(1)], template)


def write_report(data: dict[str, Any], path: str | Path, *, clips: Sequence[Clip] = (),
                 overwrite: bool = False) -> Path:
    """Writes the report atomically (a temporary sibling, then a rename).

    Raises:
        ReportError: ``path`` exists and ``overwrite`` is False, or is a directory.
    """
    path = Path(path)
    if path.is_dir():
        raise ReportError("is a directory", source="out", path=path)
    if path.exists() and not overwrite:
        raise ReportError("exists (pass --overwrite / overwrite=True to replace it)",
                          source="out", path=path)
    text = report_html(data, clips)
    path.parent.mkdir(parents=True, exist_ok=True)
    handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(handle, "w", encoding="utf-8") as out:
            out.write(text)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path
