"""Evaluate a learned or scripted policy on the method section 10 protocol (the paper's Table 2).

    python -m psp.evaluate run=runs/individual__Duke__0__20250101-120000          # w/o and w/ filter
    python -m psp.evaluate checkpoint=runs/.../checkpoints/best.pt episodes=50
    python -m psp.evaluate run=RUN lambdas=[0,0.5,1,2,4]                            # lambda trade-off
    python -m psp.evaluate -m run=RUN safety.lmbda=0,1,2                            # the same as a multirun
    python -m psp.evaluate policy=gs_follower human=Duke episodes=50                # reference rows
    python -m psp.evaluate gather=multirun/table2                                   # combined Table 2

Wiring only: conf/evaluate.yaml (schema psp.evaluation.config) -> psp.evaluation.app. Output
folder: Hydra's run dir (default <run>/evaluation/<timestamp>-<4 hex>, outputs/evaluate/<policy>__<human>/...,
<gather>/table2/...), a new one each time; override with hydra.run.dir=... (a folder that already holds
results is refused). Files, written as one set: results.csv, results.md, episodes.csv, trajectories.npz,
PNG figures (docs/evaluation.md). A user error is one line on stderr and exit status 2, and a failed
evaluation leaves no folder (psp.training.cli).
"""

from __future__ import annotations

from pathlib import Path

import hydra
from hydra.core.hydra_config import HydraConfig
from omegaconf import DictConfig

from psp.evaluation.app import check_process, run_from_config
from psp.evaluation.atomic import NEW_FOLDER_HINT, check_free
from psp.evaluation.config import eval_base  # (importing it registers evaluate_schema and the psp_eval_dir resolver)
from psp.training.cli import remove_outputs, run_command
from psp.training.process import setup_process
from psp.training.run_folder import claim_folder


@hydra.main(config_path="../conf", config_name="evaluate", version_base="1.3")
def main(cfg: DictConfig) -> None:
    hc = HydraConfig.get()
    out_dir = Path(hc.runtime.output_dir)
    # the folder is this evaluation's alone: .lock held while it runs, and one that holds results is refused
    with claim_folder(out_dir, "evaluation folder", NEW_FOLDER_HINT):
        check_free(out_dir)  # refused before anything is done, and left as it is
        try:
            check_process(cfg)
            setup_process(cfg.num_threads)
            paths = run_from_config(cfg, out_dir, overrides=hc.overrides.task)
        except BaseException:
            # a failed evaluation leaves no folder (its results were never moved in), nor the empty <run>/evaluation
            base = eval_base(cfg)
            remove_outputs(out_dir, parents=[base] if base.resolve() == out_dir.resolve().parent else [])
            raise
    md = paths.get("markdown")
    if md is not None:
        print(Path(md).read_text())
    print(f"results: {out_dir}")


if __name__ == "__main__":
    run_command(main)  # a user error: one line on stderr, exit status 2 (PSP_DEBUG=1: the traceback)
