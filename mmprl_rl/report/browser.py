"""Opening the map report in a headless Chromium (Playwright): load timing and screenshots.

Needs the optional ``playwright`` package (``pip install '.[report]'``) and a Chromium
on the machine (Debian: ``apt-get install chromium``); Playwright's own browser download
is not used. :func:`find_chromium` looks at ``$MMPRL_CHROMIUM``, then ``chromium``,
``chromium-browser``, ``google-chrome`` on the ``PATH``.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

__all__ = ["BrowserUnavailable", "ReportPage", "find_chromium", "open_report",
           "save_screenshot"]

_NAMES = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")


class BrowserUnavailable(RuntimeError):
    """Playwright or a Chromium executable is missing (the message says which)."""


def find_chromium() -> str | None:
    """Path of a Chromium executable, or None."""
    env = os.environ.get("MMPRL_CHROMIUM")
    if env:
        return env if Path(env).is_file() else None
    for name in _NAMES:
        found = shutil.which(name)
        if found:
            return found
    return None


@dataclass
class ReportPage:
    """A loaded report.

    Attributes:
        page: The Playwright ``Page``.
        ready_ms: Milliseconds from the start of navigation until the page set
            ``window.reportReady`` (the page's own ``performance.now()``).
        open_s: Wall time from the call to open the file until the page was ready, seen
            from Python (Chromium's start excluded).
        errors: Console errors and uncaught page errors so far.
    """

    page: Any
    ready_ms: float
    open_s: float
    errors: list[str] = field(default_factory=list)


@contextlib.contextmanager
def open_report(path: str | Path, *, width: int = 1400, height: int = 1000,
                timeout_s: float = 30.0) -> Iterator[ReportPage]:
    """Opens the report at ``path`` in headless Chromium and waits until it is ready.

    Raises:
        BrowserUnavailable: No playwright package or no Chromium.
    """
    try:
        from playwright.sync_api import sync_playwright
    except ImportError as err:
        raise BrowserUnavailable("the playwright package is missing: pip install "
                                 "'.[report]' (or pip install playwright)") from err
    executable = find_chromium()
    if executable is None:
        raise BrowserUnavailable("no Chromium found (apt-get install chromium, or set "
                                 "MMPRL_CHROMIUM to its executable)")
    url = Path(path).resolve().as_uri()
    with sync_playwright() as playwright:
        browser = playwright.chromium.launch(executable_path=executable, headless=True)
        try:
            page = browser.new_page(viewport={"width": width, "height": height})
            errors: list[str] = []
            page.on("console", lambda msg: errors.append(f"console: {msg.text}")
                    if msg.type == "error" else None)
            page.on("pageerror", lambda err: errors.append(f"page error: {err}"))
            start = time.perf_counter()
            page.goto(url, wait_until="load", timeout=timeout_s * 1000)
            page.wait_for_function("window.reportReady === true", timeout=timeout_s * 1000)
            open_s = time.perf_counter() - start
            ready_ms = float(page.evaluate("window.reportReadyMs"))
            yield ReportPage(page=page, ready_ms=ready_ms, open_s=open_s, errors=errors)
        finally:
            browser.close()


def save_screenshot(report: str | Path, png: str | Path, *, width: int = 1400,
                    height: int = 1000, full_page: bool = True,
                    scenario: str | None = None) -> Path:
    """Saves a PNG screenshot of the report (the whole page by default).

    Args:
        report: The HTML file.
        png: The PNG to write.
        width: Viewport width in pixels.
        height: Viewport height in pixels.
        full_page: The whole page (else the viewport only).
        scenario: Adaptation scenario to select first (its tested cells are drawn).
    """
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    with open_report(report, width=width, height=height) as loaded:
        if scenario is not None:
            loaded.page.evaluate("(name) => window.report.setScenario(name)", scenario)
        loaded.page.screenshot(path=str(png), full_page=full_page)
    return png
