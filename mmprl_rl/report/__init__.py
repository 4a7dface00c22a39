"""The map report: one self-contained HTML page to explore a behaviour-performance map.

The page (``recipes/map_report.py``, docs/map_report.md) draws the 6-D grid as the nested
2-D grid of the quality-diversity literature, in the layout of
:mod:`mmprl_rl.viz.map_plots` (paper Sec. II-B-1, the map of Algorithm 1), coloured by
stored distance; hovering a cell shows its descriptor, distance and provenance, clicking
plays a short clip of the elite walking (for the best cells and those M-BOA tried).
With a run directory it plots the map's creation (paper Fig. 3); with an output of
``recipes/adapt_eval.py`` the adaptation runs: the cells M-BOA tested per scenario,
trials to stop and distances after adaptation (Figs. 4-5), best-so-far curves (Fig. 7).

- :mod:`mmprl_rl.report.data`: the data, as compact arrays (no torch needed);
- :mod:`mmprl_rl.report.clips`: the clips (MuJoCo offscreen rendering);
- :mod:`mmprl_rl.report.html`: the HTML file (script and style inlined);
- :mod:`mmprl_rl.report.build`: all of it from a map directory (:func:`make_report`);
- :mod:`mmprl_rl.report.browser`: headless Chromium for load timing and screenshots.
"""

from mmprl_rl.report.build import archive_data, load_map, make_report
from mmprl_rl.report.clips import Clip, ClipRequest, clip_plan, render_clip, render_clips
from mmprl_rl.report.data import (
    EMPTY_COLOUR,
    FORMAT,
    MapSource,
    ReportError,
    adaptation_data,
    cell_reevaluation_data,
    colour_scale,
    elite_rounds,
    find_map,
    map_data,
    metrics_data,
    nested_positions,
    producer_names,
    read_run_config,
    report_qd_offset,
)
from mmprl_rl.report.html import report_html, write_report

__all__ = [
    "EMPTY_COLOUR",
    "FORMAT",
    "Clip",
    "ClipRequest",
    "MapSource",
    "ReportError",
    "adaptation_data",
    "archive_data",
    "cell_reevaluation_data",
    "clip_plan",
    "colour_scale",
    "elite_rounds",
    "find_map",
    "load_map",
    "make_report",
    "map_data",
    "metrics_data",
    "nested_positions",
    "producer_names",
    "read_run_config",
    "render_clip",
    "render_clips",
    "report_html",
    "report_qd_offset",
    "write_report",
]
