"""The analysis tools in tools/: compare_runs (finished runs side by side at equal budgets),
candidate_origins (who made a map's elites, from candidates.csv) and sweep (variants of a
preset for a CPU budget)."""

import pytest

from tests.recipes import load_tool


def _write_csv(path, header: str, rows: list[tuple]) -> None:
    path.write_text(header + "\n" + "".join(",".join(map(str, r)) + "\n" for r in rows))


def test_compare_runs_reads_each_budget_with_the_latest_reevaluation(tmp_path, capsys):
    compare = load_tool("compare_runs")
    run = tmp_path / "run"
    run.mkdir()
    _write_csv(run / "metrics.csv", "round,wall_time,env_steps,num_elites,qd_score,obj_max",
               [(5, 60.0, 1e5, 3, 1.0, 0.5), (10, 130.0, 2e5, 6, 4.0, 1.5),
                (15, 200.0, 3e5, 9, 9.0, 2.5)])
    _write_csv(run / "reevaluation.csv", "round,wall_time,env_steps,best_median,mean_of_medians",
               [(10, 130.0, 2e5, 2.0, 1.0), (15, 200.0, 3e5, 3.0, 1.5)])
    metrics, fresh = compare.read_run(run)
    early = compare.at_budget(metrics, fresh, minutes=2.0)  # 120 s: round 5 only
    assert (early.round, early.elites, early.reevaluated_round) == (5, 3, None)
    at_10 = compare.at_budget(metrics, fresh, minutes=130 / 60)
    assert (at_10.round, at_10.reevaluated_round, at_10.best_median) == (10, 10, 2.0)
    between = compare.at_budget(metrics, fresh, rounds=14)
    assert (between.round, between.qd_score, between.mean_of_medians) == (10, 4.0, 1.0)
    assert compare.at_budget(metrics, fresh, rounds=15).best_median == 3.0
    assert compare.at_budget(metrics, fresh, minutes=0.5) is None
    with pytest.raises(ValueError, match="one budget"):
        compare.at_budget(metrics, fresh)

    figure = tmp_path / "compare.png"
    assert compare.main(["--run", f"a={run}", "--minutes", "2.2", "--rounds", "15",
                         "--figure", str(figure)]) == 0
    table = capsys.readouterr().out
    assert "| a | 2.2 min | 10 | 2.2 | 0.20 | 6 | 4 | 1.50 | 2.00 / 1.00 (round 10) |" in table
    assert "| a | round 15 | 15 |" in table
    assert figure.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    for argv, message in ((["--run", f"b={tmp_path / 'missing'}"], "no metrics.csv"),
                          (["--run", f"a={run}", "--minutes", "0"], "--minutes 0.0"),
                          (["--run", f"a={run}", "--run", f"a={run}"], "given twice"),
                          (["--run", str(run)], "LABEL=RUN_DIR")):
        with pytest.raises(SystemExit):
            compare.main(argv)
        assert message in capsys.readouterr().err


def test_candidate_origins_replays_offers_as_the_map_does(tmp_path, capsys):
    origins = load_tool("candidate_origins")
    offers = [  # (agent, distance, cell)
        (0, 1.0, "0 0"), (-1, 2.0, "0 0"), (1, 2.0, "0 0"),  # an equal one is not better
        (-1, 5.0, "1 0"), (1, 6.0, "1 0"), (0, 0.5, "1 1"), (-1, 9.0, "1 1")]
    path = tmp_path / "candidates.csv"
    path.write_text("round,map_update,agent_id,performance,cell\n" + "".join(
        f"1,{i + 1},{a},{d},{c}\n" for i, (a, d, c) in enumerate(offers)))
    owner, counts = origins.replay(path)
    assert owner == {"0 0": ("children", 2.0), "1 0": ("agents", 6.0),
                     "1 1": ("children", 9.0)}
    assert counts == {"agents: new cells": 2, "children: new cells": 1,
                      "children: replaced agents' elites": 2,
                      "agents: replaced children's elites": 1}
    assert origins.replay(path, until=3)[0] == {"0 0": ("children", 2.0)}
    assert origins.main(["--candidates", str(path), "--top", "2", "--cell", "1 0"]) == 0
    out = capsys.readouterr().out
    assert "the 2 best by stored distance: agents 1, children 1; the last at 6.00 m" in out
    assert "cell 1 0: agents, 6.00 m" in out
    # policy-gradient children (-2) and the greedy actor (-3) are producers of their own
    path.write_text("round,map_update,agent_id,performance,cell\n1,1,-2,1.0,0 0\n"
                    "1,2,-3,2.0,0 0\n1,3,-1,3.0,1 1\n")
    assert origins.replay(path) == ({"0 0": ("greedy", 2.0), "1 1": ("children", 3.0)}, {
        "pg: new cells": 1, "greedy: replaced pg children's elites": 1,
        "children: new cells": 1})


def test_sweep_checks_every_variant_before_the_first_runs(tmp_path, capsys):
    sweep = load_tool("sweep")
    with pytest.raises(SystemExit):
        sweep.main(["--variant", "no_equals_sign", "--out", str(tmp_path)])
    assert "--variant needs NAME=SET[,SET...], got 'no_equals_sign'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        sweep.main(["--variant", "demo=", "--variant", "bad=emitter.no_such_field=1",
                    "--out", str(tmp_path)])
    assert "--variant bad:" in capsys.readouterr().err
    assert not (tmp_path / "demo").exists()
    assert sweep._variant("lists=emitter.i_init=[400,400],seed=3") == (
        "lists", ["emitter.i_init=[400,400]", "seed=3"])
