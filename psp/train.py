"""Train the safe agent (method sections 9 and 11): PPO actor-critic + safety ensemble.

    python -m psp.train +experiment=individual human=Duke
    python -m psp.train +experiment=crossval holdout=Fats
    python -m psp.train +experiment=smoke                      # a minute on CPU
    python -m psp.train resume=runs/individual__Duke__0__20250101-120000 algo.total_frames=4000000

Wiring only: the config (conf/, schemas in psp.config) fixes the run (psp.training.resume), the
trainer trains (psp.training.trainer), and the evaluation package evaluates the result without
and with the filter (psp.evaluation.after_training -> eval.json in the run folder). A user error is one line
on stderr and exit status 2, and a failed start leaves no folder (psp.training.cli, docs/training.md).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

import psp.config  # noqa: F401  (registers train_schema and the run folder's resolvers)
from psp.evaluation.after_training import eval_scalars, evaluate_after_training, summary_text, write_eval
from psp.training.cli import run_command
from psp.training.metrics import Metrics
from psp.training.resume import discard_failed_start, prepare_run, release_run
from psp.training.trainer import start_trainer


def train(cfg: DictConfig, run_dir: str | Path) -> dict[str, Any]:
    """Train (or resume, when ``cfg.resume`` is set) in ``run_dir``, then evaluate and write
    eval.json; returns the evaluation. ``cfg`` is a typed TrainConfig (``prepare_run``)."""
    run_dir = Path(run_dir)
    trainer = start_trainer(cfg, run_dir)
    metrics = Metrics(run_dir, cfg, run_dir.name)
    trainer.run(metrics)
    if trainer.interrupted is not None:  # Ctrl-C / SIGTERM: checkpointed, no evaluation
        metrics.close()
        trainer.check_interrupted()
    result = evaluate_after_training(cfg, trainer.agent, trainer.protocol, trainer.frames)
    write_eval(run_dir, result)  # an earlier evaluation (before a resume) is kept in evaluations/
    metrics.log({f"eval/{k}": v for k, v in eval_scalars(result).items()}, step=trainer.frames)
    metrics.close()
    trainer.draw_curves()  # metrics.csv and learning_curves.png with the evaluation's rows
    return result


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
    print(summary_text(result, run_dir))


if __name__ == "__main__":
    run_command(main)  # a user error: one line on stderr, exit status 2 (PSP_DEBUG=1: the traceback)
