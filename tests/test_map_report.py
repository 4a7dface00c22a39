"""The map report (mmprl_rl.report, recipes/map_report.py): the data it extracts, its
errors, and the page itself in a headless Chromium (skipped without playwright or a
Chromium)."""

import csv
import json
import re
import shutil

import numpy as np
import pytest

from mmprl_rl.report import (
    EMPTY_COLOUR,
    ClipRequest,
    ReportError,
    adaptation_data,
    archive_data,
    clip_plan,
    find_map,
    map_data,
    metrics_data,
    nested_positions,
    report_html,
    write_report,
)
from mmprl_rl.report.browser import find_chromium
from mmprl_rl.report.data import (
    cell_reevaluation_data,
    elite_rounds,
    producer_names,
    read_run_config,
    report_qd_offset,
)
from mmprl_rl.viz.map_plots import nested_grid, nested_position
from tests.recipes import load_recipe
from tests.test_adapt_eval import small_map

METRICS = ("round", "iteration", "map_updates", "env_steps", "wall_time", "num_elites",
           "coverage", "qd_score", "obj_max")


def _with_provenance(n=12, seed=0):
    """small_map's elites re-added with known provenance (agent, iteration, update)."""
    import torch

    from mmprl_rl.archive import GridArchive

    archive = small_map("walker2d", n=n, seed=seed)
    columns = archive.as_columns()
    copy = GridArchive(archive.descriptor_space, network_config=archive.network_config,
                       domain="walker2d")
    stacked = torch.stack([archive.snapshot(tuple(c)) for c in columns["cell"]])
    copy.add(stacked, columns["performance"], columns["raw_descriptor"],
             agent_id=np.arange(n) % 3, iteration=10 * np.arange(n),
             map_update=np.arange(1, n + 1), wall_time=1.8e9 + 60.0 * np.arange(n))
    return copy


def _write_metrics(run_dir, rows=4):
    with open(run_dir / "metrics.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(METRICS)
        for k in range(rows):
            writer.writerow([k, k, 10 * (k + 1), 1000 * (k + 1), 5.0 * (k + 1), 3 * (k + 1),
                             3 * (k + 1) / 15625, 1.5 * k, "" if k == 1 else 0.5 * k])
    with open(run_dir / "reevaluation.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(("round", "map_updates", "env_steps", "wall_time", "num_elites",
                         "stored_best", "best_median", "mean_of_medians", "mean_of_means",
                         "top", "episodes", "seconds"))
        writer.writerow([rows - 1, 10 * rows, 1000 * rows, 5.0 * rows, 3 * rows, 1.5, 1.2, 0.8,
                         0.7, 5, 3, 1.0])


CELL_FIELDS = ("round", "map_updates", "cell", "stored", "median", "mean", "episodes")


def _write_cells(run_dir, rows, *, tail=""):
    """A ``reevaluation_cells.csv`` of ``rows`` (``(round, map_updates, cell, stored,
    median, mean, episodes)``, ``cell`` a tuple) and ``tail`` (a line cut short)."""
    with open(run_dir / "reevaluation_cells.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(CELL_FIELDS)
        for row in rows:
            writer.writerow([*row[:2], " ".join(map(str, row[2])), *row[3:]])
        handle.write(tail)


# -- data extraction ------------------------------------------------------------------------

@pytest.mark.parametrize(("shape", "x_dims", "y_dims"), [((5,) * 6, None, None),
                                                          ((3, 4, 2), (2, 0), (1,)),
                                                          ((2, 3), (1,), (0,))])
def test_nested_positions_agree_with_map_plots(shape, x_dims, y_dims):
    positions = nested_positions(shape, x_dims=x_dims, y_dims=y_dims)
    image = nested_grid(np.arange(int(np.prod(shape))).reshape(shape), x_dims=x_dims,
                        y_dims=y_dims)
    assert positions.shape == (int(np.prod(shape)), 2)
    for flat in range(0, int(np.prod(shape)), 7):
        cell = np.unravel_index(flat, shape)
        assert tuple(positions[flat]) == nested_position(cell, shape, x_dims=x_dims,
                                                         y_dims=y_dims)
        assert image[tuple(positions[flat])] == flat
    with pytest.raises(ValueError, match="must split"):
        nested_positions(shape, x_dims=(0,), y_dims=(0,))


def test_map_data_holds_every_elite_with_its_values_and_place():
    archive = _with_provenance()
    data = archive_data(archive, path="somewhere")
    columns = archive.as_columns()
    m, e = data["map"], data["elites"]
    assert m["num_elites"] == len(e["index"]) == len(archive) == 12
    assert m["shape"] == [5] * 6 and m["rows"] == m["cols"] == 125
    assert m["labels"] == list(archive.descriptor_space.labels)
    assert e["index"] == columns["index"].tolist()
    np.testing.assert_allclose(e["distance"], columns["performance"], atol=5e-5)
    np.testing.assert_allclose(np.reshape(e["raw"], (12, 6)), columns["raw_descriptor"],
                               atol=0.5)  # walker2d bounds span 1400: whole units
    assert e["agent"] == (np.arange(12) % 3).tolist()
    assert e["iteration"] == (10 * np.arange(12)).tolist()
    assert e["map_update"] == list(range(1, 13))
    np.testing.assert_allclose(e["wall"], 60.0 * np.arange(12))
    assert e["wall_base"] == pytest.approx(1.8e9)
    for k, cell in enumerate(columns["cell"]):
        assert (e["row"][k], e["col"][k]) == nested_position(cell, archive.grid_shape)
    assert m["best_index"] == int(np.ravel_multi_index(archive.stats.best_cell,
                                                       archive.grid_shape))
    assert m["best"] == pytest.approx(archive.stats.obj_max)
    # the report's QD score: offset -20 m (DISTANCE_QD_OFFSET), not the archive's 0
    assert (m["qd_offset"], m["archive_qd_offset"]) == (-20.0, 0.0)
    assert m["qd_score"] == pytest.approx(archive.stats.qd_score + 20.0 * len(archive))
    space = archive.descriptor_space  # each entry's 5 evenly spaced values, low to high
    for k in (0, 2):
        assert m["bin_values"][k] == pytest.approx(np.linspace(space.low[k], space.high[k], 5))
    colour = data["colour"]
    assert (colour["vmin"], colour["vmax"]) == (pytest.approx(columns["performance"].min()),
                                                pytest.approx(columns["performance"].max()))
    assert len(bytes.fromhex(colour["lut"])) == 256 * 3 and colour["empty"] == EMPTY_COLOUR
    assert EMPTY_COLOUR[1:] not in [colour["lut"][6 * k:6 * k + 6] for k in range(256)]


def _columns(n=3):
    return {"index": np.arange(n), "performance": np.linspace(0, 1, n),
            "raw_descriptor": np.zeros((n, 2)), "agent_id": np.zeros(n, int),
            "iteration": np.zeros(n, int), "map_update": np.ones(n, int),
            "wall_time": np.zeros(n)}


@pytest.mark.parametrize(("change", "message"), [
    ({"index": np.array([0, 1, 1])}, "two elites in one cell"),
    ({"index": np.array([0, 1, 9])}, "outside the grid"),
    ({"performance": np.array([0.0, np.nan, 1.0])}, "non-finite distances"),
    ({"agent_id": np.zeros(2, int)}, "column 'agent_id' has shape"),
])
def test_map_data_rejects_inconsistent_columns(change, message):
    with pytest.raises(ValueError, match=message):
        map_data({**_columns(), **change}, shape=(3, 3), labels=("a", "b"), low=(0, 0),
                 high=(1, 1), domain="toy", map_updates=3)
    with pytest.raises(ValueError, match="2 grid dimensions need 2 labels, got 1"):
        map_data(_columns(), shape=(3, 3), labels=("a",), low=(0, 0), high=(1, 1),
                 domain="toy", map_updates=3)


ISO_LINE_RUN = {"domain": "walker2d",
                "emitter": {"kind": "mmprl", "num_agents": 3},
                "side_emitters": {"iso_line": {"kind": "iso_line", "offspring": 16}}}


def test_producer_names_name_every_producer_from_the_run_configuration():
    ids = np.array([2, -1, 0, -1, 2])
    assert producer_names(ids, ISO_LINE_RUN) == {-1: "iso_line (iso+line children)",
                                                 0: "agent 0", 2: "agent 2"}
    assert producer_names(ids, None) == {-1: "not an agent", 0: "agent 0", 2: "agent 2"}
    assert producer_names(ids, {"emitter": {"kind": "mmprl"}})[-1] == "not an agent"
    gaussian = {"emitter": {"kind": "gaussian"}}
    assert producer_names([-1], gaussian) == {
        -1: "MAP-Elites: random policies, then Gaussian mutation"}
    both = {"emitter": {"kind": "gaussian"},
            "side_emitters": {"kids": {"kind": "iso_line"}, "mine": {"kind": "plugin"}}}
    assert producer_names([-1], both)[-1] == (
        "MAP-Elites: random policies, then Gaussian mutation or kids (iso+line children) "
        "or mine (plugin)")


def test_read_run_config_beside_the_map_or_in_the_archive(tmp_path):
    (tmp_path / "run" / "map").mkdir(parents=True)
    assert read_run_config(tmp_path / "run" / "map") is None
    assert read_run_config(None, stored={"preset": "x"}) == {"preset": "x"}
    legacy = {"domain": "walker2d", "emitter": {"kind": "mmprl", "iso_line": {"offspring": 8}}}
    (tmp_path / "run" / "config.json").write_text(json.dumps(legacy))
    config = read_run_config(tmp_path / "run" / "map", stored={"preset": "x"})
    assert config["side_emitters"]["iso_line"]["offspring"] == 8  # today's form
    assert producer_names([-1], config)[-1] == "iso_line (iso+line children)"
    (tmp_path / "run" / "config.json").write_text("[1]")
    with pytest.raises(ReportError, match="holds no run configuration"):
        read_run_config(tmp_path / "run" / "map")


def test_elite_rounds_from_the_logged_rounds(tmp_path):
    assert elite_rounds(None, [1]) is None and elite_rounds(tmp_path, [1]) is None
    _write_metrics(tmp_path)  # rounds 0-3 logged at map updates 10, 20, 30, 40
    assert elite_rounds(tmp_path, [1, 10, 11, 35, 41]) == ([0, 0, 1, 3, -1], [0, 0, 1, 3, -1])
    with open(tmp_path / "metrics.csv", "w", newline="") as handle:  # every 5th round
        csv.writer(handle).writerows([("round", "map_updates"), (5, 40), (10, 80)])
    assert elite_rounds(tmp_path, [1, 40, 41, 80]) == ([1, 1, 6, 6], [5, 5, 10, 10])


def test_the_qd_score_offset_makes_every_elite_count_non_negative():
    assert report_qd_offset(np.array([1.0, 5.0])) == -20.0  # DISTANCE_QD_OFFSET
    assert report_qd_offset(np.array([1.0]), archive_offset=-30.0) == -30.0
    assert report_qd_offset(np.array([-25.5, 3.0])) == -26.0  # below the usual offset
    assert report_qd_offset(np.array([])) == -20.0
    distances = np.array([-3.5, -0.25, 2.0, -25.5])
    data = map_data({**_columns(4), "performance": distances}, shape=(3, 3),
                    labels=("a", "b"), low=(0, 0), high=(1, 1), domain="toy", map_updates=4)
    m = data["map"]
    assert m["qd_offset"] == -26.0 and m["archive_qd_offset"] == 0.0
    assert np.all(distances - m["qd_offset"] >= 0)
    assert m["qd_score"] == pytest.approx(float(np.sum(distances + 26.0))) and m["qd_score"] > 0


def test_find_map_in_a_map_a_run_and_a_checkpoint(tmp_path):
    archive = small_map("walker2d", n=3)
    archive.save(tmp_path / "run" / "map")
    _write_metrics(tmp_path / "run")
    assert find_map(tmp_path / "run").map_dir == tmp_path / "run" / "map"
    assert find_map(tmp_path / "run").run_dir == tmp_path / "run"
    assert find_map(tmp_path / "run" / "map").run_dir == tmp_path / "run"
    checkpoint = tmp_path / "live" / "checkpoints" / "round_00000007"
    archive.save(checkpoint / "map")
    (tmp_path / "live" / "checkpoints" / "latest.json").write_text(
        json.dumps({"dir": "round_00000007", "round": 7}))
    _write_metrics(tmp_path / "live")
    found = find_map(tmp_path / "live")
    assert (found.map_dir, found.run_dir) == (checkpoint / "map", tmp_path / "live")
    assert find_map(checkpoint / "map").run_dir == tmp_path / "live"
    alone = tmp_path / "alone"
    archive.save(alone)
    assert find_map(alone).run_dir is None
    for bad, message in ((tmp_path / "nothing", "no such file"),
                         (tmp_path / "live" / "checkpoints", "no map there")):
        with pytest.raises(ReportError, match=message) as info:
            find_map(bad)
        assert (info.value.source, info.value.path) == ("map", str(bad))


def test_metrics_data_reads_the_run_records(tmp_path):
    assert metrics_data(None) == {"metrics": None, "reevaluation": None}
    assert metrics_data(tmp_path) == {"metrics": None, "reevaluation": None}
    _write_metrics(tmp_path)
    data = metrics_data(tmp_path)
    assert data["metrics"]["map_updates"] == [10, 20, 30, 40]
    assert data["metrics"]["obj_max"] == [0.0, None, 1.0, 1.5]  # an empty value: None
    assert "round" not in data["metrics"]
    assert data["reevaluation"]["best_median"] == [1.2]
    # the logged QD score (the archive's offset 0) re-based to the report's offset -20
    rebased = metrics_data(tmp_path, qd_offset=-20.0, logged_qd_offset=0.0)["metrics"]
    assert rebased["qd_score"] == [1.5 * k + 20 * 3 * (k + 1) for k in range(4)]
    (tmp_path / "metrics.csv").write_text("")
    with pytest.raises(ReportError, match="unreadable metrics.csv"):
        metrics_data(tmp_path)


def test_cell_reevaluation_data_gives_each_elite_its_own_latest_reevaluation(tmp_path):
    from mmprl_rl.qd.loop import REEVALUATION_CELL_FIELDS

    assert CELL_FIELDS == REEVALUATION_CELL_FIELDS  # the loop's file, as the tests write it
    shape = (3, 4)
    cells = [(0, 1), (1, 2), (2, 3), (2, 0)]
    columns = {"index": np.ravel_multi_index(np.transpose(cells), shape),
               "performance": np.array([1.5, 2.0, 0.25, -0.5])}

    def data():
        return cell_reevaluation_data(tmp_path, columns, shape=shape, map_updates=40)

    assert data() is None  # no file
    assert cell_reevaluation_data(None, columns, shape=shape, map_updates=40) is None
    _write_cells(tmp_path, [
        (1, 10, (0, 1), 1.5, 1.0, 0.9, 5),
        (3, 30, (0, 1), 1.5 * (1 + 1e-8), 1.25, 1.125, 4),  # the latest wins (rounded)
        (2, 20, (0, 1), 1.5, 0.5, 0.5, 5),                  # an earlier one, later written
        (5, 50, (0, 1), 1.5, 7.0, 7.0, 5),                  # of a later map than this one
        (3, 30, (1, 2), 2.5, 2.25, 2.0, 5),                 # since replaced (2.0 now)
        (3, 30, (1, 0), 1.0, 0.75, 0.75, 5),                # a cell without an elite now
        (1, 10, (2, 0), -0.5, -0.25, -0.375, 3),
    ], tail="4,40,2 3,0.25,0.2\n")                          # cut short: never finished
    fresh = data()
    assert fresh["reevaluated_median"] == [1.25, None, None, -0.25]
    assert fresh["reevaluated_mean"] == [1.125, None, None, -0.375]
    assert fresh["reevaluated_episodes"] == [4, -1, -1, 3]
    assert fresh["reevaluated_map_update"] == [30, -1, -1, 10]
    earlier = cell_reevaluation_data(tmp_path, columns, shape=shape, map_updates=25)
    assert earlier["reevaluated_median"] == [0.5, None, None, -0.25]
    assert cell_reevaluation_data(tmp_path, columns, shape=shape, map_updates=5) is None
    _write_cells(tmp_path, [(1, 10, (0, 4), 1.5, 1.0, 1.0, 5)])
    with pytest.raises(ReportError, match=r"line 2: cell '0 4' is not a cell of the map's "
                                          r"grid \(3, 4\)") as info:
        data()
    assert info.value.path == str(tmp_path / "reevaluation_cells.csv")
    _write_cells(tmp_path, [(1, 10, (0, 1), "x", 1.0, 1.0, 5)])
    with pytest.raises(ReportError, match="unreadable reevaluation_cells.csv"):
        data()


def _adapt_dir(tmp_path, archive, *, domain="walker2d", rows=None):
    root = tmp_path / "adapt"
    root.mkdir(exist_ok=True)
    cells = archive.as_columns()["cell"].tolist()
    rows = rows if rows is not None else [
        {"scenario": "L3", "run": r, "seed": r, "trials": 3, "stop_reason": "alpha",
         "post_adaptation": 1.0 + r, "initial": 0.5, "best_cell": cells[r + 1],
         "wall_time_s": 1.0, "sim_time_s": 2.0, "best_so_far": [0.5, 1.0, 1.0 + r],
         "diverged_trials": 0, "trial_cells": [cells[0], cells[r + 1], cells[3]],
         "trial_distances": [0.5, 1.0 + r, 0.2]} for r in range(2)]
    (root / "runs.json").write_text(json.dumps(rows))
    (root / "config.json").write_text(json.dumps({"domain": domain, "runs": 2}))
    return root


def test_adaptation_data_reads_the_runs_and_their_tested_cells(tmp_path):
    archive = small_map("walker2d", n=6)
    columns = archive.as_columns()
    flat = columns["index"].tolist()
    data = adaptation_data(_adapt_dir(tmp_path, archive), domain="walker2d",
                           shape=archive.grid_shape, elite_index=flat)
    assert data["scenarios"] == ["L3"] and data["config"] == {"runs": 2}
    runs = data["runs"]["L3"]
    assert runs["tested"] == [[flat[0], flat[1], flat[3]], [flat[0], flat[2], flat[3]]]
    assert runs["best_index"] == [flat[1], flat[2]] and runs["post"] == [1.0, 2.0]
    assert runs["best_so_far"][1] == [0.5, 1.0, 2.0]
    plan = clip_plan(columns, top=2, adaptation=data)
    best_two = columns["index"][np.argsort(-columns["performance"])[:2]].tolist()
    assert plan[:2] == [ClipRequest(best_two[0], "N", "best"),
                        ClipRequest(best_two[1], "N", "best")]
    assert plan[2:] == [ClipRequest(flat[0], "L3", "adaptation", 0),
                        ClipRequest(flat[1], "L3", "adaptation", 0)]  # first tried first
    data["config"]["max_steps"] = 60  # the runs' episode cap goes with their clips
    assert {r.max_steps for r in clip_plan(columns, top=2, adaptation=data)} == {None, 60}
    assert clip_plan(columns, top=0, adaptation=data) == []


def test_adaptation_data_refuses_foreign_or_broken_runs(tmp_path):
    archive = small_map("walker2d", n=4)
    flat = archive.as_columns()["index"].tolist()
    args = {"domain": "walker2d", "shape": archive.grid_shape, "elite_index": flat}
    with pytest.raises(ReportError, match="no runs.json: not an output directory"):
        adaptation_data(tmp_path, **args)
    root = _adapt_dir(tmp_path, archive, domain="hexapod")
    with pytest.raises(ReportError, match="the runs are of domain 'hexapod'"):
        adaptation_data(root, **args)
    root = _adapt_dir(tmp_path, archive)
    with pytest.raises(ReportError, match=r"is no elite of this map: the adaptation ran on "
                                          r"another map") as info:
        adaptation_data(root, **{**args, "elite_index": flat[1:]})
    assert info.value.source == "adapt" and info.value.path == str(root / "runs.json")
    _adapt_dir(tmp_path, archive, rows=[{"scenario": "L3"}])
    with pytest.raises(ReportError, match="malformed run record: KeyError"):
        adaptation_data(root, **args)
    _adapt_dir(tmp_path, archive, rows=[])
    with pytest.raises(ReportError, match="runs.json holds no runs"):
        adaptation_data(root, **args)
    (root / "runs.json").write_text("{")
    with pytest.raises(ReportError, match="unreadable runs.json"):
        adaptation_data(root, **args)


def test_the_page_is_self_contained_and_escapes_what_it_embeds(tmp_path):
    archive = small_map("walker2d", n=3)
    data = archive_data(archive)
    data["map"]["labels"][0] = "</script><b>x"
    data.update(metrics=None, reevaluation=None, adaptation=None, title="a <title>",
                extra=float("nan"))
    text = report_html(data)
    assert text.count("</script>") == text.count("<script")
    assert not re.search(r"(src|href)\s*=\s*[\"']?(https?:)?//", text)
    assert "<title>a &lt;title&gt;</title>" in text
    payload = re.search(r'<script type="application/json" id="report-data">(.*?)</script>',
                        text, re.S).group(1)
    parsed = json.loads(payload)
    assert parsed["map"]["labels"][0] == "</script><b>x" and parsed["extra"] is None
    assert parsed["format"] == 1 and parsed["clips"] == []
    out = write_report(data, tmp_path / "r.html")
    with pytest.raises(ReportError, match="exists"):
        write_report(data, out)
    out.write_text("keep")
    with pytest.raises(ReportError, match="exists"):
        write_report(data, out)
    assert out.read_text() == "keep"
    write_report(data, out, overwrite=True)
    assert out.read_text() == text


# -- the recipe's errors --------------------------------------------------------------------

def _refused(capsys, argv):
    with pytest.raises(SystemExit) as info:
        load_recipe("map_report").main(argv)
    assert info.value.code == 2
    captured = capsys.readouterr()
    assert "Traceback" not in captured.err and captured.out == ""
    return captured.err.strip().splitlines()[-1].partition(": error: ")[2]


def test_recipe_refuses_bad_arguments_with_one_line(tmp_path, capsys):
    archive = small_map("walker2d", n=4)
    archive.save(tmp_path / "map")
    other = small_map("walker2d", n=4, seed=5)
    out = tmp_path / "r.html"
    base = ["--map", str(tmp_path / "map"), "--out", str(out), "--clips", "0"]
    assert f"--map {str(tmp_path / 'no')!r}: no such file" in _refused(
        capsys, ["--map", str(tmp_path / "no"), "--out", str(out)])
    assert "--clips -1: must be an integer >= 0" in _refused(capsys, [*base, "--clips", "-1"])
    assert "--adapt" in _refused(capsys, [*base, "--adapt", str(tmp_path / "none")])
    assert "--x-dims '0,2': x_dims (0, 2) and y_dims (1, 3, 5) must split" in _refused(
        capsys, [*base, "--x-dims", "0,2"])
    assert "--x-dims" in _refused(capsys, [*base, "--x-dims", "a,b"])
    (tmp_path / "empty").mkdir()
    assert f"--map {str(tmp_path / 'empty')!r}: no map there" in _refused(
        capsys, ["--map", str(tmp_path / "empty"), "--out", str(out)])
    damaged = tmp_path / "damaged"
    shutil.copytree(tmp_path / "map", damaged)
    (damaged / "elites.npz").write_bytes((damaged / "elites.npz").read_bytes()[:-9])
    line = _refused(capsys, ["--map", str(damaged), "--out", str(out)])
    assert line.startswith(f"--map {str(damaged)!r}: ") and "elites.npz" in line
    adapt = _adapt_dir(tmp_path, other)
    assert "is no elite of this map" in _refused(capsys, [*base, "--adapt", str(adapt)])
    assert not out.exists()
    out.write_text("keep")
    assert f"--out {str(out)!r}: exists (pass --overwrite" in _refused(capsys, base)
    assert out.read_text() == "keep"
    assert load_recipe("map_report").main([*base, "--overwrite"]) == 0
    written = json.loads(capsys.readouterr().out)
    assert written["elites"] == 4 and written["clips"] == 0 and out.read_text() != "keep"


# -- the page in a headless Chromium --------------------------------------------------------

def _browser_or_skip():
    try:
        import playwright.sync_api  # noqa: F401
    except ImportError:
        pytest.skip("playwright is not installed (pip install '.[report]')")
    if find_chromium() is None:
        pytest.skip("no Chromium executable (apt-get install chromium, or MMPRL_CHROMIUM)")


@pytest.fixture(scope="module")
def report(tmp_path_factory):
    """A run directory (a 12-elite map with provenance, metrics, re-evaluation), a real
    smoke adaptation run on it (recipes/adapt_eval.py), and the report with clips."""
    _browser_or_skip()
    root = tmp_path_factory.mktemp("report")
    archive = _with_provenance()
    archive.save(root / "run" / "map")
    _write_metrics(root / "run")
    cells, stored = archive.as_columns()["cell"].tolist(), archive.as_columns()["performance"]
    _write_cells(root / "run", [(1, 6, cells[5], stored[5], 9.0, 9.0, 5),
                                (2, 12, cells[5], stored[5], 1.25, 1.125, 5),  # the latest
                                (2, 12, cells[6], stored[6] + 0.5, 2.0, 2.0, 5)])  # replaced
    assert load_recipe("adapt_eval").main([
        "--domain", "walker2d", "--map", str(root / "run" / "map"), "--scenario", "N", "L3",
        "--preset", "smoke", "--runs", "2", "--out", str(root / "adapt"),
        "--no-progress"]) == 0
    from mmprl_rl.report import make_report

    written = make_report(root / "run", root / "report.html", adapt=root / "adapt", clips=2,
                          clip_seconds=0.5)
    text = (root / "report.html").read_text()
    data = json.loads(re.search(r'id="report-data">(.*?)</script>', text, re.S).group(1))
    return {"archive": archive, "root": root, "written": written, "clips": data["clips"],
            "html": root / "report.html"}


def _cell_centre(page, cell, shape):
    box = page.locator("#grid").bounding_box()
    rows = cols = 125
    row, col = nested_position(cell, shape)
    return (box["x"] + (col + 0.5) * box["width"] / cols,
            box["y"] + (rows - 1 - row + 0.5) * box["height"] / rows)


OVERLAPS = """(() => {
  const box = (e) => e.getBoundingClientRect();
  const hit = (a, b) =>
    a.left < b.right && b.left < a.right && a.top < b.bottom && b.top < a.bottom;
  const ticks = [...document.querySelectorAll('.ticks span')];
  const out = [];
  for (const title of ['x-label', 'y-label']) {
    const t = box(document.getElementById(title));
    for (const s of ticks) if (hit(t, box(s))) out.push(title + ' / ' + s.textContent);
  }
  return {overlaps: out, ticks: ticks.length};
})()"""
"""Every pair of an axis title (#x-label, #y-label) and a tick label whose bounding boxes
(getBoundingClientRect) overlap, and the number of tick labels."""


def _axes_are_clear(page):
    found = page.evaluate(OVERLAPS)
    assert found["ticks"] > 0 and found["overlaps"] == [], found


@pytest.mark.parametrize("domain", ["walker2d", "hexapod"])
def test_the_axes_name_each_entry_and_no_title_overlaps_a_tick(domain, tmp_path):
    _browser_or_skip()
    from domains.common import load_domain
    from mmprl_rl.report.browser import open_report

    space = load_domain(domain).DESCRIPTOR_SPACE
    n = 30
    cells = np.random.default_rng(0).choice(15625, size=n, replace=False)
    raw = space.value(np.stack(np.unravel_index(cells, space.grid_shape), axis=1))
    data = map_data({**_columns(n), "index": cells, "raw_descriptor": raw},
                    shape=space.grid_shape, labels=space.labels, low=space.low,
                    high=space.high, domain=domain, map_updates=n, descriptor=space.name)
    data.update(metrics=None, reevaluation=None, adaptation=None, title=domain)
    with open_report(write_report(data, tmp_path / "r.html")) as loaded:
        page = loaded.page
        _axes_are_clear(page)
        legend = page.inner_text("#axes-legend")
        assert space.name in legend
        for d, label in enumerate(space.labels):  # each entry named, with its place
            assert f"{label} (entry {d}, " in legend
        assert legend.index("Across, outer first: " + space.labels[0]) < legend.index(
            space.labels[2]) < legend.index(space.labels[4]) < legend.index("Up, outer")
        for axis in ("x", "y"):  # every nested entry has ticks, the inner ones too
            levels = page.eval_on_selector_all(
                f"#{axis}-ticks .tick-lane", "(lanes) => lanes.map((l) => [Number(l.dataset."
                "level), Number(l.dataset.dim), l.querySelectorAll('span').length])")
            dims = (0, 2, 4) if axis == "x" else (1, 3, 5)
            assert sorted((level, dim) for level, dim, _ in levels) == list(enumerate(dims))
            assert all(count >= 1 for _, _, count in levels)
            outer = next(count for level, _, count in levels if level == 0)
            assert outer == space.grid_shape[dims[0]]
        assert not loaded.errors, loaded.errors


def test_the_report_in_headless_chromium(report, tmp_path):
    from PIL import Image

    from mmprl_rl.report.browser import open_report, save_screenshot

    archive, written = report["archive"], report["written"]
    assert written["elites"] == 12 and written["run"] == str(report["root"] / "run")
    assert 2 <= written["clips"] <= 6
    columns = archive.as_columns()
    # the clip of M-BOA's first trial (the map's best) in a scenario replays the first
    # run's first episode there: its scenario, seed and episode cap
    runs = json.loads((report["root"] / "adapt" / "runs.json").read_text())
    best = int(np.ravel_multi_index(archive.stats.best_cell, archive.grid_shape))
    for name in ("N", "L3"):
        first = next(r for r in runs if r["scenario"] == name)
        clip = next(c for c in report["clips"] if (c["index"], c["scenario"], c["kind"]) ==
                    (best, name, "adaptation"))
        assert clip["seed"] == first["seed"] and clip["steps"] <= 60
        assert clip["distance"] == pytest.approx(first["initial"], abs=1e-3)
    with open_report(report["html"]) as loaded:
        page = loaded.page
        assert page.evaluate("window.report.countPainted()") == len(archive)
        assert page.get_attribute("#grid", "data-elites") == str(len(archive))
        _axes_are_clear(page)

        # hover: the tooltip shows the cell under the mouse, as the archive has it
        k = 5
        cell, flat = tuple(columns["cell"][k]), int(columns["index"][k])
        page.mouse.move(*_cell_centre(page, cell, archive.grid_shape))
        tooltip = page.locator("#tooltip")
        assert tooltip.is_visible() and tooltip.get_attribute("data-index") == str(flat)
        text = tooltip.inner_text()
        assert f"cell {tuple(int(c) for c in cell)}".replace(" ", "") in text.replace(" ", "")
        assert f"stored distance: {columns['performance'][k]:.3f} m" in text
        assert float(tooltip.get_attribute("data-distance")) == pytest.approx(
            columns["performance"][k], abs=1e-4)
        assert (f"agent {columns['agent_id'][k]} · iteration {columns['iteration'][k]} · "
                f"map update {columns['map_update'][k]}") in text
        raws = page.locator("#tooltip td[data-field=raw]").all_inner_texts()[:6]
        np.testing.assert_allclose([float(v) for v in raws], columns["raw_descriptor"][k],
                                   atol=0.5)
        # its latest re-evaluation (reevaluation_cells.csv); none for a replaced elite
        assert page.inner_text("#tooltip [data-field=reevaluated]") == (
            "re-evaluated: median 1.250 m, mean 1.125 m over 5 fresh episodes (map update 12)")
        page.mouse.move(*_cell_centre(page, tuple(columns["cell"][6]), archive.grid_shape))
        assert tooltip.get_attribute("data-index") == str(int(columns["index"][6]))
        assert page.locator("#tooltip [data-field=distance]").count() == 1
        assert page.locator("#tooltip [data-field=reevaluated]").count() == 0

        # click the best cell: its clip plays, with its fresh episode's distance
        best = archive.stats.best_cell
        page.mouse.click(*_cell_centre(page, best, archive.grid_shape))
        details = page.locator("#details-body")
        assert details.get_attribute("data-index") == str(
            int(np.ravel_multi_index(best, archive.grid_shape)))
        assert f"stored distance: {archive.stats.obj_max:.3f} m" in details.inner_text()
        assert "fresh episode in N (the map's task)" in details.inner_text()
        image = page.locator("#clip img")
        image.wait_for()
        assert page.evaluate("document.querySelector('#clip img').decode()"
                             ".then(() => document.querySelector('#clip img').naturalWidth)"
                             ) == 200
        # a cell without a clip says so
        clipped = set(page.evaluate("window.report.data.clips.map((c) => c.index)"))
        plain = next(i for i in np.argsort(columns["performance"])
                     if int(columns["index"][i]) not in clipped)
        page.mouse.click(*_cell_centre(page, tuple(columns["cell"][plain]),
                                       archive.grid_shape))
        assert "No clip for this cell" in page.locator("#clip").inner_text()
        # an empty cell
        empty = next(c for c in range(15625) if c not in set(columns["index"].tolist()))
        page.mouse.click(*_cell_centre(page, np.unravel_index(empty, archive.grid_shape),
                                       archive.grid_shape))
        assert "empty" in details.inner_text() and details.get_attribute("data-slot") == "-1"

        # the run's metrics: four charts, on every x axis
        assert page.get_attribute("#metrics-charts", "data-charts") == "4"
        for axis in ("env_steps", "wall_time", "map_updates"):
            page.select_option("#metrics-x", axis)
        assert "best median 1.200 m" in page.inner_text("#reevaluation")
        assert "the hover shows the elite's latest re-evaluation" in page.inner_text(
            "#reevaluation")

        # adaptation: the table, the charts, and the tested cells drawn on the map
        assert page.locator("#adapt-table tr[data-scenario]").count() == 2
        assert int(page.get_attribute("#adapt-charts", "data-charts")) == 3
        drawn = "(() => { const c = document.getElementById('overlay'); " \
                "const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data; " \
                "let k = 0; for (let i = 3; i < d.length; i += 4) if (d[i]) k++; return k; })()"
        before = page.evaluate(drawn)
        page.select_option("#scenario", "L3")
        assert page.evaluate(drawn) > before
        runs = json.loads((report["root"] / "adapt" / "runs.json").read_text())
        assert page.locator("#adapt-runs div[data-run]").count() == sum(
            r["scenario"] == "L3" for r in runs)
        page.select_option("#run", "0")
        assert page.locator("#adapt-runs div[data-run]").count() == 1
        # the real run's trials in the order M-BOA made them, after its best cell
        run0 = next(r for r in runs if r["scenario"] == "L3" and r["run"] == 0)
        links = page.locator("#adapt-runs div[data-run='0'] .cell-link")

        def flat(cell):
            return str(np.ravel_multi_index(tuple(cell), archive.grid_shape))

        assert [links.nth(k).get_attribute("data-index") for k in range(links.count())] == [
            flat(run0["best_cell"]), *map(flat, run0["trial_cells"])]
        assert not loaded.errors, loaded.errors

    png = save_screenshot(report["html"], tmp_path / "shot.png", scenario="L3")
    with Image.open(png) as shot:
        colours = shot.convert("RGB").getcolors(maxcolors=1 << 20)
    assert colours is not None and len(colours) > 50  # not blank: map, charts, text


def test_the_page_names_every_producer_and_says_when_each_elite_came(tmp_path):
    """A run with iso+line children (agent_id -1) beside three agents, two rounds of four
    map updates (each round's elites share one time stamp) and negative distances."""
    _browser_or_skip()
    import torch

    from mmprl_rl.archive import GridArchive
    from mmprl_rl.report import make_report
    from mmprl_rl.report.browser import open_report

    source = small_map("walker2d", n=8)
    columns = source.as_columns()
    archive = GridArchive(source.descriptor_space, network_config=source.network_config,
                          domain="walker2d")
    distance = np.array([-25.5, -1.0, 2.0, 3.0, 4.0, 1.0, 0.5, -3.0])
    agent = np.array([0, -1, 1, -1, 2, -1, 0, 1])
    update = np.array([1, 3, 4, 6, 7, 8, 2, 5])
    round_of = np.where(update <= 4, 1, 2)
    archive.add(torch.stack([source.snapshot(tuple(c)) for c in columns["cell"]]), distance,
                columns["raw_descriptor"], agent_id=agent,
                iteration=np.where(agent >= 0, 10 * round_of, round_of), map_update=update,
                wall_time=1.8e9 + 30.0 * (round_of - 1))
    run = tmp_path / "run"
    archive.save(run / "map")
    (run / "config.json").write_text(json.dumps(ISO_LINE_RUN))
    with open(run / "metrics.csv", "w", newline="") as handle:
        writer = csv.writer(handle)
        writer.writerow(METRICS)
        writer.writerow([1, 10, 4, 400, 10.0, 4, 4 / 15625, -22.25, 2.0])
        writer.writerow([2, 20, 8, 800, 20.0, 8, 8 / 15625, -19.75, 4.0])
    make_report(run, tmp_path / "r.html", clips=0)
    with open_report(tmp_path / "r.html") as loaded:
        page = loaded.page
        texts = {}
        for k, flat in enumerate(columns["index"].tolist()):
            page.evaluate(f"window.report.select({flat})")
            texts[k] = (page.inner_text("#details-body [data-field=provenance]"),
                        page.inner_text("#details-body [data-field=added]"))
            assert "not given" not in page.inner_text("body")
        for k, (provenance, added) in texts.items():
            producer = provenance.split(" · ")[0]
            assert producer == ("iso_line (iso+line children)" if agent[k] < 0
                                else f"agent {agent[k]}")
            assert f"map update {update[k]} · round {round_of[k]}" in provenance
            if update[k] == 1:
                assert added.endswith(": the earliest elite still in the map (map update 1)")
            elif round_of[k] == 1:  # the same time stamp as the first: no "0.0 s after"
                assert "in the same round as the earliest elite still in the map (map " \
                       "update 1)" in added and " s after" not in added
            else:
                assert "30.0 s after the earliest elite still in the map (map update 1)" in added
        # the QD score: offset -26 m (below the lowest distance), stated on the page
        summary = page.inner_text("#summary")
        assert f"QD score {np.sum(distance + 26.0):.1f} (offset -26.0 m" in summary
        titles = page.eval_on_selector_all("#metrics-charts canvas",
                                           "(cs) => cs.map((c) => c.dataset.title)")
        assert "QD score (offset -26.0 m)" in titles
        assert not loaded.errors, loaded.errors


def test_the_recipe_saves_a_screenshot(report, tmp_path, capsys):
    shutil.copytree(report["root"] / "run", tmp_path / "run")
    out, png = tmp_path / "r.html", tmp_path / "r.png"
    assert load_recipe("map_report").main(["--map", str(tmp_path / "run"), "--out", str(out),
                                           "--clips", "0", "--screenshot", str(png)]) == 0
    assert json.loads(capsys.readouterr().out)["screenshot"] == str(png)
    assert png.stat().st_size > 10_000
    assert f"--screenshot {str(png)!r}: exists" in _refused(
        capsys, ["--map", str(tmp_path / "run"), "--out", str(tmp_path / "s.html"),
                 "--screenshot", str(png)])


def test_the_page_draws_tested_cells_in_order_where_the_runs_record_them(tmp_path):
    _browser_or_skip()
    from mmprl_rl.report.browser import open_report

    archive = small_map("walker2d", n=6)
    flat = archive.as_columns()["index"].tolist()
    data = archive_data(archive)
    data.update(metrics=None, reevaluation=None, title="tested cells",
                adaptation=adaptation_data(_adapt_dir(tmp_path, archive), domain="walker2d",
                                           shape=archive.grid_shape, elite_index=flat))
    path = write_report(data, tmp_path / "r.html")
    with open_report(path) as loaded:
        page = loaded.page
        assert page.is_hidden("#metrics-section") and page.is_visible("#adapt-section")
        page.select_option("#scenario", "L3")
        page.select_option("#run", "1")
        links = page.locator("#adapt-runs div[data-run='1'] .cell-link")
        # the best cell, then the three tested cells in order with their distances
        assert [links.nth(k).get_attribute("data-index") for k in range(4)] == [
            str(flat[2]), str(flat[0]), str(flat[2]), str(flat[3])]
        assert links.nth(2).inner_text().startswith("2: ") and "2.00 m" in links.nth(2).inner_text()
        links.nth(3).click()
        assert page.get_attribute("#details-body", "data-index") == str(flat[3])
        assert "No clip for this cell" in page.inner_text("#clip")
        # trials are whole numbers: so are the ticks of every trial axis (3 trials here)
        ticks = page.eval_on_selector_all(
            "#adapt-charts canvas", "(cs) => cs.map((c) => [c.dataset.title, c.dataset.xTicks, "
            "c.dataset.yTicks])")
        trial_axes = [json.loads(x) for title, x, _ in ticks if title.startswith("best distance")]
        trial_axes += [json.loads(y) for title, _, y in ticks if title.startswith("trials")]
        assert len(trial_axes) == 2 and all(axis for axis in trial_axes)
        for axis in trial_axes:
            assert all(re.fullmatch(r"-?\d+", tick) for tick in axis), axis
        assert not loaded.errors, loaded.errors
