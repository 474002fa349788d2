"""The filter's margin rules on an oracle ensemble: what each rule costs, and what the true region adds.

A trained ensemble's errors and a rule's own cost are mixed in every evaluation of a learned
filter. Here the ensemble is an oracle of known error, so only the rule differs:

    m = l_safe + e,  e ~ N(0, sigma^2) per drill and step,  s = sigma   (mm)

and the policy is a reckless driller: the GS follower (``psp.policies``) with its own stopping
rules off, so it keeps stepping forward along the GS line, past the GS exit, and backs out only
once unsafe. Only the filter stops it. Every rule runs on the same episodes (the same seed): safe
episodes (%), penetration (% of the GS) and interventions (% of the steps) per (rule, sigma,
lambda). The oracle (``psp.models.safety.OracleSafety``, the oracle shield's input at sigma 0) reads the
true l_safe: this is a diagnostic of the rules, never a run-time filter.
Command line: ``python -m psp.diagnose margin-oracle``; results: docs/training.md, "The filter
reads run-time information".
"""

from __future__ import annotations

from collections.abc import Sequence

from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictSequential

from psp.config import forward_steps
from psp.evaluation.after_training import gs_ideals, summarize_run
from psp.evaluation.evaluator import build_human_instances, make_eval_env
from psp.evaluation.rollout import rollout
from psp.evaluation.tables import fmt_cell, markdown_grid
from psp.models.safety import FilterSettings, OracleSafety, SafetyFilter
from psp.policies import make_policy

#: the GS follower's keywords that switch its own stopping rules off (mm): forward whatever l_safe and depth
RECKLESS = {"depth_margin": -1.0e6, "safe_margin_mm": -1.0e6, "backoff_safe_mm": -1.0}
#: (margin_mode, margin mm) of the rules compared by default
RULES: tuple[tuple[str, float], ...] = (("constant", 0.0), ("constant", 0.5), ("max_step", 0.5),
                                        ("true_region", 0.5))


def score_rules(cfg: DictConfig, human: str, episodes: int = 200, seed: int = 4242,
                sigmas: Sequence[float] = (0.0, 1.0, 2.0), lmbdas: Sequence[float] = (1.0, 2.0),
                rules: Sequence[tuple[str, float]] = RULES, num_envs: int | None = None) -> list[dict]:
    """One row per (rule, sigma, lambda) (sigma 0: lambda 0 only, the spread is 0), after a first row
    of the careful GS follower without a filter; keys policy, rule, sigma, lmbda, safe_rate_pct,
    penetration_gs_pct, intervention_rate_pct (None without a filter).

    Args:
        cfg: a typed training config: its env section (without the observation grids) and anatomy.
        human: the anatomy's human drilled (its instances, L1..L5 x sides).
        episodes, seed: the episodes, the same for every row; ``num_envs`` drills per batch (default all).
    """
    instances = build_human_instances(cfg.anatomy, human)
    env_cfg = OmegaConf.to_container(cfg.env, resolve=True) if cfg.env is not None else {}
    env = make_eval_env(env_cfg, instances, episodes, num_envs, 0, "cpu", observation=False)
    gs, chunk, steps = gs_ideals(instances), int(env.batch_size[0]), forward_steps(cfg)
    traj = rollout(env, make_policy("gs_follower", env), episodes, seed=seed, record_path=False)
    rows = [{"policy": "gs_follower", "rule": "-", "sigma": None, "lmbda": None,
             **summarize_run(traj, chunk, gs, False, episodes)}]
    for sigma in sigmas:
        for lmbda in ([0.0] if sigma == 0 else list(lmbdas)):
            for mode, margin in rules:
                filt = SafetyFilter(FilterSettings(lmbda=lmbda, margin=margin, margin_mode=mode,
                                                   forward_steps=steps))
                policy = TensorDictSequential(make_policy("gs_follower", env, **RECKLESS),
                                              OracleSafety(sigma, seed), filt)
                traj = rollout(env, policy, episodes, seed=seed, record_path=False)
                rows.append({"policy": "reckless + filter", "rule": filt.margin_label, "sigma": float(sigma),
                             "lmbda": float(lmbda), **summarize_run(traj, chunk, gs, True, episodes)})
    env.close()
    return rows


def markdown_table(rows: Sequence[dict]) -> str:
    """``score_rules`` rows as a markdown table (None as "–")."""
    keys = ("sigma", "lmbda", "safe_rate_pct", "penetration_gs_pct", "intervention_rate_pct")
    body = [[r["policy"], r["rule"], *(fmt_cell(r[k], 1) for k in keys)] for r in rows]
    return markdown_grid(["policy", "filter", "oracle sigma (mm)", "lambda", "safe (%)", "pen. (% GS)",
                          "interventions (%)"], body)
