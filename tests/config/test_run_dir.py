"""Run and sweep folder names (conf/config.yaml, conf/evaluate.yaml, psp.config.run_dir): no two runs, sweep jobs
or evaluations get the same folder."""

from __future__ import annotations

import re
from pathlib import Path

from hydra import compose, initialize_config_dir
from omegaconf import open_dict

import psp.evaluation.config  # noqa: F401  (registers the evaluation's resolvers)
from psp.config.run_dir import sweep_job
from tests.config.helpers import CONF


def _compose(name: str, overrides: list[str], num: int = 0):
    """The composed config with its Hydra node, ``hydra.job.num`` set as Hydra's launchers set it per job."""
    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose(name, overrides=overrides, return_hydra_config=True)
    with open_dict(cfg):
        cfg.hydra.job.num = num
    return cfg


def test_sweep_subdir_names_the_swept_key():
    dirs = [_compose("config", ["+experiment=smoke", f"algo.lr={lr}", "algo.total_frames=1024"], num).hydra.sweep.subdir
            for num, lr in enumerate(("1e-3", "3e-4"))]
    assert dirs[0] != dirs[1], dirs
    assert dirs == ["smoke__Duke__0__0-algo.lr=1e-3,algo.total_frames=1024",
                    "smoke__Duke__0__1-algo.lr=3e-4,algo.total_frames=1024"]
    # the overrides alone tell the jobs apart too (a job number restarting, e.g. a second sweep into the folder)
    same_num = {_compose("config", ["+experiment=smoke", f"algo.lr={lr}"]).hydra.sweep.subdir for lr in ("1", "2")}
    assert len(same_num) == 2


def test_sweep_subdir_keeps_the_parsed_prefix_and_drops_keys_in_it():
    sub = _compose("config", ["+experiment=crossval", "holdout=Fats", "seed=3", "logger.mode=disabled"], 4)
    assert sub.hydra.sweep.subdir == "crossval__Fats__3__4"  # protocol__tag__seed first (gather, notebooks)
    assert sub.hydra.sweep.subdir.split("__")[:3] == ["crossval", "Fats", "3"]


def test_sweep_job_name_is_a_single_safe_folder():
    assert sweep_job(2, "") == "2"
    name = sweep_job(0, "init_from=runs/a b/c," + "x" * 300)
    assert "/" not in name and " " not in name and name.startswith("0-init_from=runs_a_b_c") and len(name) < 120


def test_two_default_run_dirs_in_the_same_second_differ():
    cfgs = [_compose("config", ["+experiment=smoke"]) for _ in range(2)]
    names = [Path(c.hydra.run.dir).name for c in cfgs]
    assert names[0] != names[1], names
    for n in names:
        assert re.fullmatch(r"smoke__Duke__0__\d{8}-\d{6}-[0-9a-f]{4}", n), n
    assert cfgs[0].hydra.run.dir == cfgs[0].hydra.run.dir  # one name per launch, however often resolved
    assert cfgs[0].hydra.sweep.dir != cfgs[1].hydra.sweep.dir


def test_resume_keeps_its_folder(tmp_path):
    (tmp_path / "config.yaml").write_text("seed: 0\n")
    assert _compose("config", ["+experiment=smoke", f"resume={tmp_path}"]).hydra.run.dir == str(tmp_path)


def test_two_default_evaluation_dirs_in_the_same_second_differ(tmp_path):
    for r in ("r1", "a", "b"):
        (tmp_path / r).mkdir()
    dirs = [_compose("evaluate", [f"run={tmp_path / 'r1'}"]).hydra.run.dir for _ in range(2)]
    assert dirs[0] != dirs[1]
    for d in dirs:
        assert re.fullmatch(rf"{tmp_path}/r1/evaluation/\d{{8}}-\d{{6}}-[0-9a-f]{{4}}", d), d
    jobs = {_compose("evaluate", [f"run={tmp_path / r}", "safety.lmbda=1"], num).hydra.sweep.subdir
            for num, r in enumerate(("a", "b"))}
    assert jobs == {"0-safety.lmbda=1", "1-safety.lmbda=1"}  # run= is excluded from the name: the number differs
