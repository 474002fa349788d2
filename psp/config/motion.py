"""What the filter reads from the env section of a training config: the forward step per tip region."""

from __future__ import annotations

from omegaconf import DictConfig


def forward_steps(cfg: DictConfig) -> list[float]:
    """Forward step (mm) per tip region (air, soft, cortical, cancellous) from the env's motion
    table (``env.motion_scale``, else the simulator's default), for ``safety.margin_mode`` max_step (the
    largest of them) and true_region (the tip region's)."""
    table = cfg.env.get("motion_scale") if cfg.env is not None else None
    if table is None:
        from psp.sim.config import MOTION_SCALE

        table = MOTION_SCALE
    return [float(row[0]) for row in table]
