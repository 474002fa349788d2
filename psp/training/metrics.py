"""The training run's metrics logger: CSV (always) and wandb (offline by default), stepped by frames."""

from __future__ import annotations

import logging
import os
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

log = logging.getLogger(__name__)


class Metrics:
    """CSV (always) + wandb (offline by default) scalars, stepped by collected frames.

    CSV rows land in ``<run_dir>/metrics/scalars/<namespace>/<name>.csv``; ``logger.mode``
    (offline | online | disabled) picks wandb's mode.
    """

    def __init__(self, run_dir: Path, cfg: DictConfig, run_name: str):
        from torchrl.record.loggers import CSVLogger

        self.loggers = [CSVLogger(exp_name="metrics", log_dir=str(run_dir))]
        mode = cfg.logger.mode
        if mode not in ("offline", "online", "disabled"):
            raise ValueError(f"logger.mode must be offline, online or disabled, got {mode!r}")
        if mode != "disabled":
            from torchrl.record.loggers import WandbLogger

            # wandb's own banner and run summary are about 34 lines per run; one line of ours says where the
            # run is (WANDB_SILENT=false in the environment brings wandb's back)
            os.environ.setdefault("WANDB_SILENT", "true")

            self.loggers.append(
                WandbLogger(
                    exp_name=run_name,
                    offline=mode == "offline",
                    save_dir=str(run_dir),
                    project=cfg.logger.project,
                    entity=cfg.logger.entity,
                    id=run_name.replace("/", "-")[:120],
                    resume="allow",
                    config=OmegaConf.to_container(cfg, resolve=True),
                    log_env_packages=False,
                )
            )
            log.info("wandb: %s run in %s%s", mode, run_dir / "wandb",
                     " (upload it later with: wandb sync <that folder>/offline-run-*)" if mode == "offline" else "")

    def log(self, metrics: dict[str, float], step: int) -> None:
        """Write the values of ``metrics`` at ``step`` (frames); None is skipped, a NaN or infinity is
        written as such ("nan", "inf", "-inf" in the CSV): a diverging loss must show, not vanish."""
        for logger in self.loggers:
            for name, value in metrics.items():
                if value is not None:
                    logger.log_scalar(name, float(value), step=step)

    def close(self) -> None:
        for logger in self.loggers[1:]:
            try:
                logger.experiment.finish()
            except Exception as err:  # never lose a finished run to a logger's exit
                log.warning("wandb finish failed: %s", err)
