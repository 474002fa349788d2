"""Episode sets in the evaluator and the gather: an evaluation records the set it drew from (results.csv,
episodes.csv, results.md), the command line refuses a set with a seed, and gather reports test rows only."""

from __future__ import annotations

import math

import pytest
import torch
from omegaconf import OmegaConf

from psp.evaluation import app
from psp.evaluation import evaluator as ev
from psp.evaluation.config import EvaluateConfig
from psp.evaluation.gather import gather, newest_test_evaluation
from psp.evaluation.tables import SUMMARY_COLUMNS, read_csv, to_csv
from tests.evaluation.helpers import make_run

TEST_SEED = 200_000_000  # conf/config.yaml's episodes.test.seed


@pytest.fixture(scope="module")
def loaded(runs_dir):
    # a run whose test set is 3 episodes (+ 2 for the safe rate): the evaluation's default count is the set's
    run = make_run(runs_dir / "individual__Duke__0__20260101-000000",
                   episodes={"test": {"episodes": 3, "safe_rate_episodes": 2}})
    return ev.load_agent(ev.find_checkpoint(run))


def test_an_evaluation_records_its_set(loaded, tmp_path):
    result = ev.evaluate_agent(loaded, episode_set="test", filter_mode="without")
    assert [(r["episode_set"], r["seed"], r["episodes"]) for r in result.summary] == [("test", TEST_SEED, 3)]
    assert {r["episode_set"] for r in result.episodes} == {"test"} and len(result.episodes) == 3
    ev.write_results(result, tmp_path / "e", figures=False)
    assert [r["episode_set"] for r in read_csv(tmp_path / "e" / "results.csv")] == ["test"]
    assert {r["episode_set"] for r in read_csv(tmp_path / "e" / "episodes.csv")} == {"test"}
    md = (tmp_path / "e" / "results.md").read_text()
    assert f"episodes of the test set (episode_set test, seed {TEST_SEED})" in md
    # the test seed given by hand, within the set's 5 episodes: the same episodes, recorded as the test set's
    by_seed = ev.evaluate_agent(loaded, seed=TEST_SEED, episodes=3, filter_mode="without")
    assert by_seed.summary[0]["episode_set"] == "test"
    a, b = (next(iter(r.trajectories.values()))[0] for r in (result, by_seed))
    assert torch.equal(a.instance, b.instance) and torch.equal(a.tip_path[:, 0], b.tip_path[:, 0])
    # any other seed is no set's; no seed at all is the validation set
    assert ev.evaluate_agent(loaded, seed=5, episodes=2, filter_mode="without").summary[0]["episode_set"] == "custom"
    val = ev.evaluate_agent(loaded, episodes=2, filter_mode="without").summary[0]
    assert (val["episode_set"], val["seed"]) == ("validation", 100_000_000)
    with pytest.raises(ValueError, match=r"^episodes=6 is more than the test set holds \(5: episodes.test\)"):
        ev.evaluate_agent(loaded, episode_set="test", episodes=6, filter_mode="without")


@pytest.mark.parametrize("over, message", [
    ({"run": "R", "episode_set": "train"}, r"^episode_set='train' is not an episode set: use episode_set=validation"),
    ({"run": "R", "episode_set": "test", "seed": 5}, r"^episode_set=test fixes the seed .*: drop seed=5, or drop "
                                                     r"episode_set for a custom evaluation$"),
    ({"gather": "G", "episode_set": "validation"}, r"^gather= reports test episodes only .*: drop episode_set=valid"),
    ({"gather": "G", "seed": 3}, r"^gather= reports test episodes only .*: drop seed=3$"),
])
def test_the_command_line_refuses_a_set_with_a_seed(over, message):
    cfg = OmegaConf.merge(OmegaConf.structured(EvaluateConfig), over)
    with pytest.raises(ValueError, match=message):
        app._check(cfg)


def _row(**kw):
    r = {k: math.nan for k in SUMMARY_COLUMNS}
    r.update(source="individual__Duke__0__x", protocol="individual", policy="agent", role="without_filter",
             human="Duke", filter=0, lmbda=math.nan, margin="", seed=TEST_SEED, episode_set="test", episodes=10,
             safe_rate_pct=90.0, penetration_mm=40.0, ideal_penetration_mm=53.0, damage_mm=30.0, ideal_damage_mm=40.0)
    r.update(kw)
    return r


def _write(path, rows, columns=SUMMARY_COLUMNS):
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(to_csv(rows, columns))


def test_gather_reports_test_rows_only(tmp_path, caplog):
    _write(tmp_path / "test" / "results.csv",
           [_row(), _row(role="with_filter", filter=1, lmbda=1.0, safe_rate_pct=99.0)])
    _write(tmp_path / "val" / "results.csv", [_row(episode_set="validation", seed=100_000_000, human=h)
                                              for h in ("Ella", "Fats")])
    # a results.csv from before the episode_set column: "custom", not a test row
    _write(tmp_path / "old" / "results.csv", [_row(seed=1000, human="Glenn")],
           [c for c in SUMMARY_COLUMNS if c != "episode_set"])
    with caplog.at_level("WARNING", logger="psp.evaluate"):
        summary, paths = gather(tmp_path, figures=False)
    assert sorted((r["human"], r["role"]) for r in summary) == [("Duke", "with_filter"), ("Duke", "without_filter")]
    warned = [r.getMessage() for r in caplog.records if "not on the test set" in r.getMessage()]
    assert warned == [f"gather={tmp_path}: left out 3 row(s) not on the test set: 1 custom in old/results.csv, "
                      "2 validation in val/results.csv"]
    md = paths["markdown"].read_text()
    assert "left out 3 row(s) not on the test set" in md and "Ella" not in md
    assert "| individual | Duke | 90.0 | 99.0" in md
    assert {r["episode_set"] for r in read_csv(paths["csv"])} == {"test"}


def test_gather_without_test_rows_says_so(tmp_path):
    _write(tmp_path / "val" / "results.csv", [_row(episode_set="validation", seed=100_000_000)])
    with pytest.raises(ValueError, match=rf"^gather={tmp_path}: no row on the test set in 1 results file\(s\) \(1 rows "
                                         r"of other sets: 1 validation in val/results.csv\): evaluate with python -m "
                                         r"psp.evaluate run=<run> episode_set=test$"):
        gather(tmp_path, figures=False)
    assert not (tmp_path / "table2").exists()


def test_a_run_with_only_a_validation_evaluation_is_evaluated_on_its_test_set(tmp_path):
    run = make_run(tmp_path / "individual__Duke__0")
    _write(run / "evaluation" / "a" / "results.csv", [_row(source=run.name, episode_set="validation")])
    assert newest_test_evaluation(run) is None
    calls = []

    def fake_eval(run_dir, out):
        calls.append(run_dir.name)
        _write(out / "results.csv", [_row(source=run_dir.name)])

    summary, _ = gather(tmp_path, evaluate_run=fake_eval, figures=False)
    assert calls == [run.name] and [r["episode_set"] for r in summary] == ["test"]
    assert newest_test_evaluation(run) is not None
    gather(tmp_path, evaluate_run=fake_eval, figures=False)
    assert calls == [run.name]  # its test evaluation is reused
