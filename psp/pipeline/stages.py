"""A fold's whole recipe in one run folder: the policy, a safety ensemble for it, the filter's lambda chosen on
validation episodes, the final evaluation on test episodes.

    run_pipeline(cfg, run_dir)               # every stage of cfg.pipeline.stages not done yet
    run_pipeline(cfg, run_dir, "select")     # one stage (its inputs must exist)

Stages (``STAGES``; ``pipeline.stages`` lists the ones a config runs, ``stage=`` picks one):

    policy   PPO actor-critic + joint safety ensemble in ``run_dir`` (psp.training.trainer), then eval.json
    safety   a fresh ensemble for the fixed policy in ``run_dir/safety`` (``init_from`` the policy,
             ``algo.train_policy=false``, ``pipeline.safety.overrides`` on top of the run's config)
    select   the filter's lambda: the smallest of ``pipeline.select.lmbdas`` whose safe rate on the validation
             episodes reaches ``pipeline.select.safe_rate_pct`` (else the safest); ``select.json`` and ``select/``
    test     the policy without and with the chosen filter on the test episodes (``episodes.test``), once;
             ``test.json`` (rates with Wilson intervals, means with bootstrap intervals), ``test/`` (the
             evaluation's files) and ``final.pt`` (inference weights with the chosen filter: a few MB)

Each stage records itself in ``stages.json`` when it finishes; a resume (``resume=<run folder>``) skips the
finished ones and continues the first unfinished one (a training stage from its own last.pt, exactly). A stage
that runs again (a resume with more ``algo.total_frames``, say) moves the outputs of the stages after it to
``superseded/<stage>-<k>/``: nothing is deleted, and nothing stale is reported.
"""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path
from typing import Any

from omegaconf import DictConfig, OmegaConf

from psp.config import typed
from psp.config.checks import STAGES, STAGES_FILE, SUPERSEDED, check_pipeline
from psp.pipeline.report import FINAL_CHECKPOINT, TEST_DIR, TEST_FILE
from psp.training.run_folder import atomic_write_json, atomic_write_text

log = logging.getLogger(__name__)

SAFETY_DIR, SELECT_DIR, SELECT_FILE = "safety", "select", "select.json"
#: what each stage writes into the run folder (moved to superseded/ when an earlier stage runs again)
OUTPUTS: dict[str, tuple[str, ...]] = {
    "policy": (),
    "safety": (SAFETY_DIR,),
    "select": (SELECT_DIR, SELECT_FILE),
    "test": (TEST_DIR, TEST_FILE, FINAL_CHECKPOINT),
}


def stages_of(cfg: DictConfig, stage: str | None = None) -> list[str]:
    """The stages this command runs: ``pipeline.stages``, or the one ``stage`` names ("all" or None: every
    configured one); ValueError for a name that is not a stage of this config (``psp.config.checks``)."""
    check_pipeline(OmegaConf.merge(cfg, {"stage": "all" if stage is None else stage}))
    configured = [str(s) for s in cfg.pipeline.stages]
    return configured if stage in (None, "all") else [stage]


# --- the record of finished stages -------------------------------------------------------------------------


def read_stages(run_dir: str | Path) -> dict[str, dict]:
    """{stage: what it recorded when it finished} from ``stages.json`` ({} when none has)."""
    path = Path(run_dir) / STAGES_FILE
    if not path.is_file():
        return {}
    try:
        return json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"{path} is not valid JSON ({err}): remove it (and move test.json away) to run every "
                         "stage again") from None


def _record(run_dir: Path, stage: str, info: dict[str, Any]) -> None:
    done = read_stages(run_dir)
    done[stage] = info
    atomic_write_json(run_dir / STAGES_FILE, done)


def _move_aside(run_dir: Path, stages: list[str]) -> list[str]:
    """Move the outputs of ``stages`` to superseded/<stage>-<k>/ (k: 1 + the folders there already) and drop their
    records; returns the stages that had outputs."""
    found = [(s, n) for s in stages for n in OUTPUTS[s] if (run_dir / n).exists()]
    if found:
        old = run_dir / SUPERSEDED
        k = 1 + (sum(1 for _ in old.iterdir()) if old.is_dir() else 0)
        for s, name in found:
            target = old / f"{s}-{k}" / name
            target.parent.mkdir(parents=True, exist_ok=True)
            shutil.move(str(run_dir / name), target)
    _drop_records(run_dir, stages)
    return sorted({s for s, _ in found})


def _drop_records(run_dir: Path, stages: list[str]) -> None:
    """Remove ``stages`` from stages.json (they will run again)."""
    done = read_stages(run_dir)
    if any(s in done for s in stages):
        atomic_write_json(run_dir / STAGES_FILE, {k: v for k, v in done.items() if k not in stages})


def _supersede_after(run_dir: Path, stage: str) -> None:
    """After ``stage`` ran again with another result: the outputs of every later stage describe the earlier one;
    they move to superseded/ (nothing is deleted, nothing stale is reported)."""
    moved = _move_aside(run_dir, list(STAGES[STAGES.index(stage) + 1:]))
    if moved:
        log.warning("%s ran again: the outputs of %s moved to %s", stage, moved, run_dir / SUPERSEDED)


# --- the stages ----------------------------------------------------------------------------------------------


def _train_stage(cfg: DictConfig, run_dir: Path, pipeline_dir: Path) -> dict[str, Any]:
    """Train (or resume) one training stage in ``run_dir``, then evaluate it (eval.json, kept on resume) and draw
    its curves; returns the evaluation. Raises ``TrainingInterrupted`` on Ctrl-C / SIGTERM (checkpointed), naming
    ``pipeline_dir`` (the folder to resume) in its message."""
    from psp.evaluation.after_training import eval_scalars, evaluate_after_training, write_eval
    from psp.training.metrics import Metrics
    from psp.training.trainer import start_trainer

    trainer = start_trainer(cfg, run_dir)
    trainer.resume_dir = pipeline_dir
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


def _trained(cfg: DictConfig, run_dir: Path, stage: str) -> bool:
    """A training stage (policy, safety) is recorded at the frames its config asks for (a resume may ask for
    more: ``algo.total_frames`` / ``stop_frames``, ``pipeline.safety.total_frames`` / ``stop_frames``)."""
    info = read_stages(run_dir).get(stage)
    stage_cfg = cfg if stage == "policy" else safety_config(cfg, run_dir)
    from psp.training.trainer import end_frames

    return info is not None and int(info["frames"]) >= end_frames(stage_cfg)


def _before_training(cfg: DictConfig, run_dir: Path, stage: str) -> None:
    """A recorded training stage about to train on (its config asks for more frames): what came after it
    describes the older weights, so it moves to superseded/ now, before the checkpoint moves on (a kill during
    the extension then leaves no stale record)."""
    if _recorded(run_dir, stage) is not None and not _trained(cfg, run_dir, stage):
        _supersede_after(run_dir, stage)
        _drop_records(run_dir, [stage])


def _recorded(run_dir: Path, stage: str) -> dict | None:
    return read_stages(run_dir).get(stage)


def _check_import(cfg: DictConfig) -> None:
    """Imported anatomy (anatomy=nifti / mesh) must pass the import gate before any training: the scripted GS
    follower reaches the GS on every pedicle (psp.evaluation.import_check; synthetic anatomy is not checked)."""
    from psp.config import resolve_protocol
    from psp.evaluation.import_check import require_import_check

    report = require_import_check(cfg.anatomy, cfg.env, episodes=int(cfg.pipeline.import_check_episodes),
                                  augment=bool(resolve_protocol(cfg).augment), device=cfg.device)
    if report is not None:
        log.info("import gate: %s", report.summary_line())


def policy_stage(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Stage 1: the policy (and its joint ensemble) in ``run_dir`` itself."""
    _before_training(cfg, run_dir, "policy")
    if not (run_dir / "checkpoints" / "last.pt").is_file() and int(cfg.pipeline.import_check_episodes) > 0:
        _check_import(cfg)
    result = _train_stage(cfg, run_dir, run_dir)
    _record(run_dir, "policy", {"frames": int(result["frames"]), "checkpoint": "checkpoints/last.pt"})
    return result


def safety_config(cfg: DictConfig, run_dir: Path) -> DictConfig:
    """The safety stage's config: the run's, with the fixed policy of ``run_dir`` (``init_from``), its own frame
    budget and seed, and ``pipeline.safety.overrides`` (a config fragment, e.g. ``{safety: {quantile: 0.05}}``)."""
    ps = cfg.pipeline.safety
    fixed = {"algo": {"train_policy": False, "total_frames": int(ps.total_frames), "stop_frames": ps.stop_frames},
             "seed": int(cfg.seed) + int(ps.seed_offset), "init_from": str(run_dir), "resume": None}
    out = OmegaConf.merge(cfg, OmegaConf.create(OmegaConf.to_container(ps.overrides or {}, resolve=True)), fixed)
    out = typed(out)
    if int(out.algo.total_frames) < 1:
        raise ValueError(f"pipeline.safety.total_frames={ps.total_frames} must be >= 1 when the safety stage runs "
                         "(or leave safety out of pipeline.stages: the policy run's ensemble is then the filter's)")
    return out


def safety_stage(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Stage 2: a fresh ensemble for the fixed policy, a training run of its own in ``run_dir/safety``."""
    _before_training(cfg, run_dir, "safety")
    sub = run_dir / SAFETY_DIR
    scfg = safety_config(cfg, run_dir)
    if (sub / "config.yaml").is_file():
        # continue it: from its last.pt, or (killed before its first one) from the policy's weights again
        scfg = typed(OmegaConf.merge(scfg, {"resume": str(sub)}))
    else:
        sub.mkdir(parents=True, exist_ok=True)
        atomic_write_text(sub / "config.yaml", OmegaConf.to_yaml(scfg, resolve=True))
    result = _train_stage(scfg, sub, run_dir)
    _record(run_dir, "safety", {"frames": int(result["frames"]), "checkpoint": f"{SAFETY_DIR}/checkpoints/last.pt"})
    return result


def filter_checkpoint(cfg: DictConfig, run_dir: Path) -> Path:
    """The checkpoint whose policy and ensemble the filter stages evaluate: the safety stage's when the run has
    one, else the policy's."""
    rel = "safety" if "safety" in [str(s) for s in cfg.pipeline.stages] else "policy"
    info = read_stages(run_dir).get(rel)
    if info is None:
        raise ValueError(f"{run_dir}: the {rel} stage has not finished (stages.json): run it first "
                         f"(stage={rel}, or stage=all)")
    return run_dir / info["checkpoint"]


def select_stage(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Stage 3: the filter's lambda on the validation episodes (psp.pipeline.select)."""
    from psp.pipeline.select import select_lambda

    before = _recorded(run_dir, "select")
    if (run_dir / SELECT_DIR).exists():  # an explicit stage=select again: the earlier choice is kept aside
        _move_aside(run_dir, ["select"])
    chosen = select_lambda(cfg, filter_checkpoint(cfg, run_dir), run_dir / SELECT_DIR)
    info = {"lmbda": chosen["lmbda"]}
    if before is not None and before != info:  # another lambda: the test evaluated the older filter
        _supersede_after(run_dir, "select")
    atomic_write_json(run_dir / SELECT_FILE, chosen)
    _record(run_dir, "select", info)
    return chosen


def test_stage(cfg: DictConfig, run_dir: Path) -> dict[str, Any]:
    """Stage 4: the test episodes, once, with the chosen filter (psp.pipeline.report); final.pt."""
    from psp.pipeline.report import evaluate_test

    if "select" in [str(s) for s in cfg.pipeline.stages]:
        info = read_stages(run_dir).get("select")
        if info is None:
            raise ValueError(f"{run_dir}: the select stage has not finished: run it first (stage=select)")
        lmbda = float(info["lmbda"])
    else:
        lmbda = float(cfg.safety.lmbda)
    if (run_dir / TEST_FILE).exists():
        done = json.loads((run_dir / TEST_FILE).read_text())
        if "test" not in read_stages(run_dir) and done.get("lmbda") == lmbda and (run_dir / FINAL_CHECKPOINT).is_file():
            _record(run_dir, "test", {"lmbda": lmbda, "file": TEST_FILE})  # killed just before recording it
            return done
        raise ValueError(f"{run_dir / TEST_FILE} exists: the test episodes are evaluated once per final artefact; "
                         "move it away first if the artefact really changed")
    if (run_dir / TEST_DIR).exists():  # an evaluation killed before its test.json: never reported, kept aside
        _move_aside(run_dir, ["test"])
    report = evaluate_test(cfg, filter_checkpoint(cfg, run_dir), lmbda, run_dir,
                           policy_frames=(_recorded(run_dir, "policy") or {}).get("frames"))
    _record(run_dir, "test", {"lmbda": lmbda, "file": TEST_FILE})
    return report


RUNNERS = {"policy": policy_stage, "safety": safety_stage, "select": select_stage, "test": test_stage}


def run_pipeline(cfg: DictConfig, run_dir: str | Path, stage: str | None = None) -> dict[str, Any]:
    """Run ``stage`` (or, for None / "all", every configured stage not finished yet) in ``run_dir``; returns
    {stage: its result} of the stages run. A stage asked for by name runs even when recorded as done, except
    the test stage, which refuses to evaluate the test episodes twice."""
    run_dir = Path(run_dir)
    todo = stages_of(cfg, stage)
    done = read_stages(run_dir)
    out: dict[str, Any] = {}
    for name in todo:
        finished = _trained(cfg, run_dir, name) if name in ("policy", "safety") else name in done
        if finished and stage in (None, "all"):
            log.info("stage %s: finished before (%s), skipped", name, run_dir / STAGES_FILE)
            continue
        log.info("stage %s: starting in %s", name, run_dir)
        out[name] = RUNNERS[name](cfg, run_dir)
        done = read_stages(run_dir)
    return out


def summary(out: dict[str, Any], run_dir: str | Path) -> str:
    """What a command's stages gave, for the terminal: each training stage's evaluation table
    (``summary_text``), the lambda chosen on validation, the test rows with their intervals."""
    from psp.evaluation.after_training import summary_text

    run_dir = Path(run_dir)
    parts = []
    if "policy" in out:
        parts.append(summary_text(out["policy"], run_dir))
    if "safety" in out:
        parts.append("safety stage (a fresh ensemble for the fixed policy):\n"
                     + summary_text(out["safety"], run_dir / SAFETY_DIR))
    if "select" in out:
        c = out["select"]
        met = "reaches" if c["target_met"] else "MISSES"
        row = next(r for r in c["candidates"] if r["lmbda"] == c["lmbda"])
        parts.append(f"select: lambda {c['lmbda']:g} on {c['episodes']} validation episodes: safe "
                     f"{row['safe_rate_pct']:.1f} % ({met} the target {c['target_safe_rate_pct']:g} %), "
                     f"{row['penetration_gs_pct']:.1f} % of the GS; {run_dir / SELECT_FILE}")
    if "test" in out:
        t = out["test"]
        lines = [f"test ({t['episode_set']} episodes, seed {t['seed']}, lambda {t['lmbda']:g}, margin {t['margin']}):"]
        for key in ("without_filter", "with_filter"):
            e = t[key]
            lo, hi = e["safe_rate_ci95_pct"]
            plo, phi = e["penetration_gs_pct_ci95"]
            lines.append(f"  {key.replace('_', ' '):<15} {e['episodes']:>5} episodes  safe {e['safe_rate_pct']:.1f} % "
                         f"[{lo:.1f}, {hi:.1f}]  penetration {e['penetration_gs_pct']:.1f} % of GS "
                         f"[{plo:.1f}, {phi:.1f}]  damage {e['damage_mm']:.1f} mm")
        lines.append(f"  {run_dir / TEST_FILE}; inference weights: {run_dir / FINAL_CHECKPOINT}")
        parts.append("\n".join(lines))
    return "\n".join(parts) if parts else f"{run_dir}: every stage had finished before ({run_dir / STAGES_FILE})"
