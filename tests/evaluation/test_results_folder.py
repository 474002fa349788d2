"""An evaluation's results are written as one set into a folder of its own."""

from __future__ import annotations

import pytest

from psp.evaluation import atomic
from psp.evaluation.gather import find_results, newest_test_evaluation
from psp.training.run_folder import FolderBusy


def _write_set(folder, tag="a"):
    paths = {}
    for name in ("results.csv", "episodes.csv", "results.md"):
        paths[name] = atomic.write_text(folder / name, f"{tag}\n")
    return paths


def test_the_set_appears_as_a_whole_with_hydras_files(tmp_path):
    out = tmp_path / "evaluation" / "20250101-120000-abcd"
    (out / ".hydra").mkdir(parents=True)  # what Hydra writes before the evaluation starts
    (out / ".hydra" / "config.yaml").write_text("x: 1\n")
    (out / "evaluate.log").write_text("log\n")
    with atomic.results_folder(out) as stage:
        _write_set(stage)
        assert stage.parent == out.parent and stage.name.startswith(".")
        assert not (out / "results.csv").exists()  # nothing in place until the set is complete
    assert sorted(p.name for p in out.iterdir()) == [".hydra", "episodes.csv", "evaluate.log", "results.csv",
                                                     "results.md"]
    assert (out / ".hydra" / "config.yaml").read_text() == "x: 1\n"
    assert [p.name for p in out.parent.iterdir()] == [out.name]  # no staging folder left


def test_an_occupied_evaluation_folder_is_refused(tmp_path):
    out = tmp_path / "ev"
    with atomic.results_folder(out) as stage:
        _write_set(stage, "first")
    with pytest.raises(FolderBusy, match=rf"evaluation folder {out} already holds results \(episodes.csv, "
                                         r"results.csv, results.md\): evaluate into a new folder"):
        with atomic.results_folder(out) as stage:
            _write_set(stage, "second")
    assert (out / "results.csv").read_text() == "first\n"


def test_a_folder_filled_meanwhile_is_refused_at_commit(tmp_path):
    out = tmp_path / "ev"
    with pytest.raises(FolderBusy, match="already holds results"):
        with atomic.results_folder(out) as stage:
            _write_set(stage, "late")
            out.mkdir()
            (out / "results.csv").write_text("other\n")  # another evaluation finished first
    assert (out / "results.csv").read_text() == "other\n" and sorted(p.name for p in tmp_path.iterdir()) == ["ev"]


def test_an_interrupted_evaluation_leaves_no_partial_results(tmp_path):
    from psp.evaluation.evaluator import write_results

    out = tmp_path / "run" / "evaluation" / "x"
    out.mkdir(parents=True)
    (out / "evaluate.log").write_text("log\n")

    def boom(folder):
        assert (folder / "results.csv").is_file()  # halfway: some of the set written
        raise KeyboardInterrupt

    result = _tiny_result()
    with pytest.raises(KeyboardInterrupt):
        write_results(result, out, figures=False, extra=boom)
    assert [p.name for p in out.iterdir()] == ["evaluate.log"]
    assert [p.name for p in out.parent.iterdir()] == ["x"]
    assert newest_test_evaluation(tmp_path / "run") is None and find_results(tmp_path) == []
    paths = write_results(result, out, figures=False)  # a complete evaluation then lands there
    assert paths["results"] == out / "results.csv" and paths["results"].is_file()
    with pytest.raises(FolderBusy):
        write_results(result, out, figures=False)


def test_gather_skips_a_killed_evaluations_staging_folder(tmp_path):
    stage = tmp_path / "run" / "evaluation" / f".x{atomic.STAGING_MARK}0000"
    stage.mkdir(parents=True)
    (stage / "results.csv").write_text("partial\n")
    assert find_results(tmp_path) == [] and newest_test_evaluation(tmp_path / "run") is None


def _tiny_result():
    from psp.evaluation.evaluator import evaluate_scripted

    anatomy = {"_target_": "psp.anatomy.library.build_instances", "levels": ["L3"], "spacing": 1.0}
    return evaluate_scripted(["random"], ["Duke"], anatomy, {"observation": False}, episodes=2, seed=0)
