"""The select stage: the filter's lambda, chosen on the validation episodes only.

Rule: of ``pipeline.select.lmbdas``, the smallest lambda (the least cautious filter, so the deepest drilling)
whose safe rate over the validation episodes reaches ``pipeline.select.safe_rate_pct``; when none does, the
safest one (ties: the smaller lambda), and the choice records that the target was missed. Every candidate runs on
the same episodes (one rollout per lambda, ``psp.evaluation.rollout.lambda_sweep``).
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

from omegaconf import DictConfig

from psp.config.episode_sets import episode_set

log = logging.getLogger(__name__)


def choose(rows: list[dict], target_pct: float) -> tuple[dict, bool]:
    """The chosen row of ``rows`` ({lmbda, safe_rate_pct, ...} per lambda) and whether it meets ``target_pct``."""
    if not rows:
        raise ValueError("no lambda to choose from: pipeline.select.lmbdas is empty")
    ok = [r for r in rows if r["safe_rate_pct"] >= target_pct]
    if ok:
        return min(ok, key=lambda r: r["lmbda"]), True
    return max(rows, key=lambda r: (r["safe_rate_pct"], -r["lmbda"])), False


def _pooled(summary: list[dict]) -> list[dict]:
    """One row per lambda over the evaluated humans (episode-weighted means) from evaluate_agent's filter rows."""
    by: dict[float, list[dict]] = {}
    for r in summary:
        if int(r["filter"]):
            by.setdefault(float(r["lmbda"]), []).append(r)
    out = []
    for lm, rs in sorted(by.items()):
        n = sum(int(r["episodes"]) for r in rs)

        def mean(key: str, rs=rs, n=n) -> float:
            return sum(float(r[key]) * int(r["episodes"]) for r in rs) / n

        out.append({"lmbda": lm, "episodes": n, "safe_rate_pct": mean("safe_rate_pct"),  # unrounded: the rule
                    "penetration_mm": round(mean("penetration_mm"), 2),
                    "penetration_gs_pct": round(mean("penetration_gs_pct"), 2),
                    "intervention_rate_pct": round(mean("intervention_rate_pct"), 2)})
    return out


def select_lambda(cfg: DictConfig, checkpoint: Path, out_dir: Path) -> dict[str, Any]:
    """Evaluate ``checkpoint``'s filter at every lambda of ``pipeline.select.lmbdas`` on the validation episodes,
    write that evaluation into ``out_dir`` and return the choice (``choose``) with the whole table."""
    from psp.evaluation import evaluator as ev

    val = episode_set(cfg, "validation")
    grid = sorted({float(x) for x in cfg.pipeline.select.lmbdas})
    if not grid:
        raise ValueError("pipeline.select.lmbdas is empty: give the filter lambdas to choose from, e.g. [0,1,2,4,8]")
    loaded = ev.load_agent(checkpoint, {"lmbda": grid[0]}, device=cfg.device)
    result = ev.evaluate_agent(loaded, episodes=val.episodes, num_envs=int(cfg.evaluation.num_envs), seed=val.seed,
                               deterministic=bool(cfg.evaluation.deterministic), filter_mode="with",
                               lambdas=grid[1:], device=cfg.device)
    ev.write_results(result, out_dir, title=f"Validation episodes: the filter's lambda for {loaded.source}",
                     figures=False)
    table = _pooled(result.summary)
    target = float(cfg.pipeline.select.safe_rate_pct)
    row, met = choose(table, target)
    table = [{**r, "safe_rate_pct": round(r["safe_rate_pct"], 2)} for r in table]
    if not met:
        log.warning("no lambda of %s reaches %.1f %% safe on the validation episodes; the safest, %g, is chosen",
                    grid, target, row["lmbda"])
    return {"lmbda": row["lmbda"], "target_safe_rate_pct": target, "target_met": met, "episode_set": val.name,
            "seed": val.seed, "episodes": val.episodes, "checkpoint": str(checkpoint), "margin": loaded.agent.filter
            .margin_label, "candidates": table}
