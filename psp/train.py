"""Train the safe agent (method sections 9 and 11) and run the fold's recipe: policy, safety, select, test.

    python -m psp.train +experiment=individual human=Duke      # the whole recipe (docs/pipeline.md)
    python -m psp.train +experiment=crossval holdout=Fats
    python -m psp.train +experiment=quickstart                 # a first run: the policy stage, ~12 minutes
    python -m psp.train +experiment=smoke                      # every stage on a toy budget, under a minute
    python -m psp.train resume=runs/<run folder>               # continue with the first unfinished stage
    python -m psp.train resume=runs/<run folder> stage=select  # run one stage

Wiring only: the config (conf/, schemas in psp.config) fixes the run (psp.training.resume), and
psp.pipeline runs its stages (the trainer of psp.training, the evaluations of psp.evaluation). A user error
is one line on stderr and exit status 2, and a failed start leaves no folder (psp.training.cli,
docs/training.md); Ctrl-C or SIGTERM checkpoints and exits with 130 / 143.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

import psp.config  # noqa: F401  (registers train_schema and the run folder's resolvers)
from psp.pipeline import run_pipeline, summary
from psp.training.cli import run_command
from psp.training.resume import discard_failed_start, prepare_run, release_run


def train(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    """Run the stages of ``cfg`` (``pipeline.stages``, or the one ``stage`` names) in ``run_dir``; returns
    {stage: its result} (psp.pipeline.stages). ``cfg`` is a typed TrainConfig (``prepare_run``)."""
    return run_pipeline(cfg, Path(run_dir), str(cfg.stage))


@hydra.main(config_path="../conf", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    run_dir = Path(hc.runtime.output_dir)
    try:
        cfg = prepare_run(cfg, run_dir, overrides=hc.overrides.task)  # takes the folder exclusively (.lock)
        try:
            result = train(cfg, run_dir)
        finally:
            release_run(run_dir)
    except BaseException:
        discard_failed_start(run_dir)  # a start that failed leaves no folder (psp.training.resume)
        raise
    print(summary(result, run_dir))


if __name__ == "__main__":
    run_command(main)  # a user error: one line on stderr, exit status 2 (PSP_DEBUG=1: the traceback)
