"""psp.evaluation.gather: run folders and results files under one folder -> one Table 2."""

import math

import pytest

from psp.evaluation.gather import combine, find_run_folders, gather
from psp.evaluation.tables import SUMMARY_COLUMNS, read_csv, to_csv
from tests.evaluation.helpers import make_run


def _row(**kw):
    r = {k: math.nan for k in SUMMARY_COLUMNS}
    r.update(source="individual__Duke__0__x", protocol="individual", policy="agent", role="without_filter",
             human="Duke", filter=0, lmbda=math.nan, margin="", seed=200_000_000, episode_set="test", episodes=10,
             safe_rate_pct=90.0,
             penetration_mm=40.0, ideal_penetration_mm=53.0, damage_mm=30.0, ideal_damage_mm=40.0)
    r.update(kw)
    return r


def test_lambda_multirun_jobs_become_one_tradeoff(tmp_path):
    # two jobs of `-m safety.lmbda=0,2`: each has the same unfiltered row and its own filter row
    for lm in (0.0, 2.0):
        d = tmp_path / f"safety.lmbda={lm:g}"
        d.mkdir()
        rows = [_row(), _row(role="with_filter", filter=1, lmbda=lm, margin="0", safe_rate_pct=95.0 + lm)]
        (d / "results.csv").write_text(to_csv(rows, SUMMARY_COLUMNS))
    rows = combine(sorted(tmp_path.rglob("results.csv")), tmp_path)
    roles = sorted((r["role"], r["lmbda"]) for r in rows if r["filter"])
    # no run config to name the configured lambda: the smallest stays "with_filter"
    assert roles == [("sweep", 2.0), ("with_filter", 0.0)]
    assert sum(r["role"] == "without_filter" for r in rows) == 1  # de-duplicated
    _, paths = gather(tmp_path, figures=True)
    md = paths["markdown"].read_text()
    assert "| individual | Duke | 90.0 | 95.0 |" in md and "trade-off" in md
    assert paths["tradeoff"].is_file()
    # the outputs are not read back by a second gather
    again, _ = gather(tmp_path, figures=False)
    assert len(again) == len(rows)


def test_run_folders_are_found_and_evaluated(tmp_path):
    sweep = tmp_path / "multirun"
    make_run(sweep / "individual__Duke__0")
    make_run(sweep / "crossval__Ella__0", protocol="crossval", human=None, holdout="Ella")
    (sweep / "not_a_run").mkdir()
    assert [p.name for p in find_run_folders(sweep)] == ["crossval__Ella__0", "individual__Duke__0"]
    calls = []

    def fake_eval(run_dir, out):  # writes what a real evaluation of that run would list
        calls.append(run_dir.name)
        out.mkdir(parents=True)
        human = "Ella" if "Ella" in run_dir.name else "Duke"
        proto = run_dir.name.split("__")[0]
        rows = [_row(source=run_dir.name, protocol=proto, human=human),
                _row(source=run_dir.name, protocol=proto, human=human, role="with_filter", filter=1, lmbda=1.0)]
        (out / "results.csv").write_text(to_csv(rows, SUMMARY_COLUMNS))

    summary, paths = gather(sweep, evaluate_run=fake_eval, figures=False)
    assert sorted(calls) == ["crossval__Ella__0", "individual__Duke__0"]
    protos = {(r["protocol"], r["human"]) for r in summary}
    assert protos == {("crossval", "Ella"), ("individual", "Duke")}
    assert read_csv(paths["csv"])[0]["source"] in calls
    calls.clear()
    gather(sweep, evaluate_run=fake_eval, figures=False)
    assert calls == []  # evaluated once; the second gather reuses the evaluations


def test_empty_folder_fails_clearly(tmp_path):
    with pytest.raises(FileNotFoundError, match="no results.csv and no evaluable run folder"):
        gather(tmp_path)
    with pytest.raises(FileNotFoundError, match="no such folder"):
        gather(tmp_path / "nope")


def _results(folder, *rows):
    folder.mkdir(parents=True)
    (folder / "results.csv").write_text(to_csv(list(rows) or [_row()], SUMMARY_COLUMNS))
    return folder / "results.csv"


@pytest.mark.parametrize("content, reason", [
    (b"\xff\xfe\x00garbage\x9c\x80", "not UTF-8 text"),
    (b"name,value\nx,1\n", "no source, policy, human, role, filter column"),
    (b"source,policy,human,role,filter\nr,agent,Duke,with_filter,yes\n", "could not convert string to float: .yes."),
])
def test_one_corrupt_results_file_is_named_and_the_rest_gathered(tmp_path, caplog, content, reason):
    _results(tmp_path / "good")
    bad = tmp_path / "bad" / "results.csv"
    bad.parent.mkdir()
    bad.write_bytes(content)
    with pytest.raises(ValueError, match=rf"^{bad} is not a psp results.csv: {reason}"):
        combine([bad])
    with caplog.at_level("WARNING", logger="psp.evaluate"):
        summary, paths = gather(tmp_path, figures=False)
    assert len(summary) == 1 and summary[0]["safe_rate_pct"] == 90.0  # the intact file's row
    assert f"skipped 1 unreadable results file(s): {bad} is not a psp results.csv" in caplog.text
    assert f"skipped: {bad}" in paths["markdown"].read_text()
    # the corrupt file alone: refused, naming it, and nothing written
    only = tmp_path / "bad"
    with pytest.raises(ValueError, match=rf"gather={only}: no readable results.csv: {bad} is not a psp results.csv"):
        gather(only, figures=False)
    assert not (only / "table2").exists()


def test_superseded_outputs_and_a_pipelines_safety_stage_are_never_rows(tmp_path):
    from psp.evaluation.gather import find_results, find_run_folders

    run = tmp_path / "run"
    for folder in (run / "test", run / "superseded" / "policy-1" / "test", run / "select"):
        folder.mkdir(parents=True)
        (folder / "results.csv").write_text("source\n")
    (run / "stages.json").write_text("{}")
    for folder in (run, run / "safety", run / "superseded" / "policy-1" / "safety"):
        (folder / "checkpoints").mkdir(parents=True, exist_ok=True)
        (folder / "config.yaml").write_text("seed: 0\n")
    assert sorted(p.relative_to(run).as_posix() for p in find_results(tmp_path)) == ["select/results.csv",
                                                                                     "test/results.csv"]
    assert find_run_folders(tmp_path) == [run]
