"""Diagnostics of trained checkpoints beyond Table 2 (entry point; the logic is in psp.evaluation).

    python -m psp.diagnose near-wall RUN [RUN ...] [--states 6000] [--lmbdas 0 4 12] [--pool] ...
    python -m psp.diagnose unsafe RUN [--episodes 200] [--seed 12345] [--lmbda 12] ...
    python -m psp.diagnose mirror-twin RUN [--seed 2000] [--draws 64] [--states-from RUN2] ...
    python -m psp.diagnose seeds FOLDER [--pedicles]
    python -m psp.diagnose margin-oracle RUN|CONFIG.yaml [--episodes 200] [--sigmas 0 1 2] [--lmbdas 1 2] ...
    python -m psp.diagnose import-check anatomy=nifti anatomy.path=SEG [KEY=VALUE ...] [--episodes 20] [--json]

RUN is a run folder of ``python -m psp.train`` (its checkpoints/last.pt, or ``--which best``) or
a checkpoint file. ``near-wall``: the filter's misses and false alarms on states drawn around the
GS lines, the same for every checkpoint (``psp.evaluation.near_wall``). ``unsafe``: each unsafe
episode's first unsafe step (``psp.evaluation.unsafe``; the episodes of ``python -m psp.evaluate
seed=S episodes=N``). ``mirror-twin``: those states and their mirror twins with fresh surface
noise (``psp.evaluation.mirror_twin``). ``seeds``: the evaluations under a folder (a multirun over
``seed``) pooled over their seeds (``psp.evaluation.seeds``). ``import-check``: the gate before training on imported
anatomy, the GS follower on every pedicle (``psp.evaluation.import_check``; exit status 2 when a
pedicle fails). ``margin-oracle``: the filter's margin rules on an oracle ensemble of known error,
driven by a reckless driller, for the env and anatomy of a run or of a training config.yaml
(``psp.evaluation.oracle_margin``). Filter options left out keep the checkpoint's (the run-time
filter reads no true state; ``--margin-mode true_region`` and ``--true-side-guard`` are the
ablations that do). Results print as markdown; bad input exits with a one-line error and status 2
(``PSP_DEBUG=1`` shows its traceback; psp.training.cli).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from psp.models.safety import MARGIN_MODES
from psp.training.cli import run_command


def _checkpoint(run: str, which: str) -> Path:
    """The checkpoint file of a run folder (``<which>.pt``) or the file itself."""
    from psp.evaluation import find_checkpoint

    p = Path(run)
    if p.is_file():
        return p
    if not p.exists():
        raise FileNotFoundError(f"{run}: no such run folder or checkpoint file")
    return find_checkpoint(p, which)


def _load(run: str, args: argparse.Namespace):
    from psp.evaluation import load_agent

    safety = {"lmbda": getattr(args, "lmbda", None), "margin_mode": args.margin_mode, "margin": args.margin,
              "true_side_guard": True if getattr(args, "true_side_guard", False) else None}
    return load_agent(_checkpoint(run, args.which), safety=safety)


def _instances(loaded, human: str | None) -> tuple[str, list]:
    from psp.evaluation.evaluator import build_human_instances

    human = human or list(loaded.protocol.eval_humans)[0]
    return human, build_human_instances(loaded.config.anatomy, human)


def near_wall(args: argparse.Namespace) -> str:
    from psp.evaluation import pool_ensembles
    from psp.evaluation.near_wall import draw_near_wall_states, markdown_table, score_filter

    if args.pool and len(args.runs) < 2:
        raise ValueError("--pool needs at least two runs")
    filters = [_load(run, args) for run in args.runs]
    if args.pool:
        filters.append(pool_ensembles(filters[0], filters[1:]))
    human, rows = args.human, []
    for loaded in filters:
        human = human or list(loaded.protocol.eval_humans)[0]  # one human for all: the same states
        states = draw_near_wall_states(loaded, args.states, args.batch, args.seed, args.offset, args.tilt,
                                       args.depth, human)
        rows += [{"checkpoint": loaded.source, **r} for r in score_filter(states, loaded.agent.filter, args.lmbdas)]
    return (f"{human}: {args.states} poses drawn (batches of {args.batch}), offset <= {args.offset} mm, tilt <= "
            f"{args.tilt} rad, depth {list(args.depth)} mm, seed {args.seed}; only those with the tip in bone "
            f"count\n\n{markdown_table(rows)}")


def unsafe(args: argparse.Namespace) -> str:
    from psp.evaluation import unsafe as U

    loaded = _load(args.run, args)
    human, instances = _instances(loaded, args.human)
    ro = U.step_rollout(loaded, instances, args.episodes, args.seed)
    rows = U.first_unsafe_rows(ro, instances)
    err = U.ensemble_error(ro)
    kinds = ", ".join(f"{a} {r} -> {n}: {c}" for (a, r, n), c in U.first_step_kinds(rows).most_common())
    return (f"{loaded.source} on {human}, {args.episodes} episodes, seed {args.seed}, filter lambda "
            f"{float(loaded.config.safety.lmbda):g} ({loaded.agent.filter.margin_label}): {len(rows)} unsafe; "
            f"filter interventions {U.intervention_rate_pct(ro):.2f} % of the steps\n"
            f"first unsafe step (action region -> region: count): {kinds or 'none'}\n\n{U.markdown_table(rows)}\n"
            f"ensemble error m - l: RMSE {err['rmse_mm']:.2f} mm, mean {err['mean_error_mm']:+.2f} mm; where l < "
            f"{U.NEAR_MM:g} mm ({err['near_steps']} steps): RMSE {err['rmse_near_mm']:.2f}, mean "
            f"{err['mean_error_near_mm']:+.2f}\n")


def mirror_twin(args: argparse.Namespace) -> str:
    from psp.evaluation import mirror_twin as M
    from psp.evaluation.unsafe import step_rollout

    scorer = _load(args.run, args)
    source = _load(args.states_from, args) if args.states_from else scorer
    human, instances = _instances(source, args.human)
    cases = M.twin_cases(step_rollout(source, instances, args.episodes, args.seed), instances)
    rows = M.score_twins(scorer, instances, cases, args.draws)
    origin = f" (states from {source.source}'s episodes)" if args.states_from else ""
    return (f"{scorer.source}{origin} on {human}, seed {args.seed}: {len(cases)} unsafe episodes with an unsafe "
            f"step; {args.draws} surface-noise draws per state\n\n"
            f"{M.markdown_table(rows, float(scorer.config.safety.lmbda))}")


def seeds(args: argparse.Namespace) -> str:
    from psp.evaluation.seeds import markdown_table, pool_seeds, read_tree
    from psp.evaluation.tables import pedicle_markdown

    text = markdown_table(pool_seeds(read_tree(args.folder, "results.csv")))
    if args.pedicles:
        text += "\n" + pedicle_markdown(read_tree(args.folder, "episodes.csv"))
    return text


def import_check(args: argparse.Namespace) -> str:
    from psp.evaluation.import_check import ImportCheckError, check_overrides

    report = check_overrides(args.overrides, episodes=args.episodes, threshold_pct=args.threshold,
                             min_safe_pct=args.min_safe, seed=args.seed)
    print(report.to_json() if args.json else report.markdown())
    if not report.passed:
        raise ImportCheckError(report.summary_line())
    return "import check passed"


def margin_oracle(args: argparse.Namespace) -> str:
    from omegaconf import OmegaConf

    from psp.config import typed
    from psp.evaluation.oracle_margin import markdown_table, score_rules

    p = Path(args.source)
    cfg = typed(OmegaConf.load(p)) if p.suffix in (".yaml", ".yml") and p.is_file() else _load(p, args).config
    human = args.human or (cfg.human if cfg.get("human") else list(cfg.anatomy.humans)[0])
    rules = [("constant", 0.0), ("constant", args.margin), ("max_step", args.margin), ("true_region", args.margin)]
    rows = score_rules(cfg, human, args.episodes, args.seed, args.sigmas, args.lmbdas, list(dict.fromkeys(rules)))
    return (f"{human}, {args.episodes} episodes, seed {args.seed}: a reckless driller (the GS follower without its "
            f"own stopping rules) stopped only by the filter on an oracle ensemble m = l_safe + N(0, sigma^2), "
            f"s = sigma\n\n{markdown_table(rows)}")


def _filter_options(p: argparse.ArgumentParser, lmbda: bool = True) -> None:
    p.add_argument("--which", default="last", choices=("last", "best"), help="checkpoint of a run folder")
    p.add_argument("--human", default=None, help="default: the (first) checkpoint's first test human")
    if lmbda:
        p.add_argument("--lmbda", type=float, default=None, help="filter lambda (default: the checkpoint's)")
    p.add_argument("--margin-mode", default=None, choices=MARGIN_MODES,
                   help="default: the checkpoint's (true_region: the ablation that reads the true tip region)")
    p.add_argument("--margin", type=float, default=None, help="mm (max_step, true_region: the buffer on the step)")


def parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m psp.diagnose", description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("near-wall", help="filter misses / false alarms on states drawn around the GS lines")
    p.add_argument("runs", nargs="+", metavar="RUN")
    p.add_argument("--states", type=int, default=6000)
    p.add_argument("--batch", type=int, default=1000)
    p.add_argument("--seed", type=int, default=7)
    p.add_argument("--offset", type=float, default=3.0, help="mm, radius of the line offsets at the entry")
    p.add_argument("--tilt", type=float, default=0.1, help="rad, largest tilt from the GS direction")
    p.add_argument("--depth", type=float, nargs=2, default=(0.0, 20.0), help="mm along the axis from the entry")
    p.add_argument("--lmbdas", type=float, nargs="+", default=None, help="one row each (default: the checkpoint's)")
    p.add_argument("--pool", action="store_true", help="also all the ensembles pooled into the first's filter")
    _filter_options(p, lmbda=False)
    p.set_defaults(func=near_wall)
    p = sub.add_parser("unsafe", help="each unsafe episode's first unsafe step")
    p.add_argument("run", metavar="RUN")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=12345)
    p.add_argument("--true-side-guard", action="store_true",
                   help="the side guard ablation, which reads the true state (SafetyFilter)")
    _filter_options(p)
    p.set_defaults(func=unsafe)
    p = sub.add_parser("mirror-twin", help="failing states and their mirror twins over fresh noise draws")
    p.add_argument("run", metavar="RUN", help="the checkpoint whose ensemble scores the states")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=2000)
    p.add_argument("--draws", type=int, default=64, help="surface-noise draws per state")
    p.add_argument("--states-from", default=None, metavar="RUN2",
                   help="take the unsafe states from RUN2's episodes (its own filter) instead of RUN's")
    _filter_options(p)
    p.set_defaults(func=mirror_twin)
    p = sub.add_parser("seeds", help="evaluations under a folder pooled over their seeds")
    p.add_argument("folder")
    p.add_argument("--pedicles", action="store_true", help="also per pedicle, from the episodes.csv files")
    p.set_defaults(func=seeds)
    p = sub.add_parser("import-check", help="the GS follower on every pedicle of an imported anatomy (the gate)")
    p.add_argument("overrides", nargs="*", metavar="KEY=VALUE", help="training config overrides: anatomy=nifti ...")
    p.add_argument("--episodes", type=int, default=20, help="per pedicle")
    p.add_argument("--threshold", type=float, default=95.0, help="least mean penetration, %% of the GS")
    p.add_argument("--min-safe", type=float, default=95.0, help="least %% of safe episodes")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", action="store_true", help="the report as JSON")
    p.set_defaults(func=import_check)
    p = sub.add_parser("margin-oracle", help="the margin rules on an oracle ensemble of known error")
    p.add_argument("source", metavar="RUN", help="a run folder, a checkpoint or a training config.yaml")
    p.add_argument("--which", default="last", choices=("last", "best"), help="checkpoint of a run folder")
    p.add_argument("--human", default=None, help="default: the config's human (else its first)")
    p.add_argument("--episodes", type=int, default=200)
    p.add_argument("--seed", type=int, default=4242)
    p.add_argument("--sigmas", type=float, nargs="+", default=[0.0, 1.0, 2.0], help="the oracle's error, mm")
    p.add_argument("--lmbdas", type=float, nargs="+", default=[1.0, 2.0], help="for each sigma > 0")
    p.add_argument("--margin", type=float, default=0.5, help="mm: the buffer of max_step and true_region")
    p.set_defaults(func=margin_oracle, margin_mode=None)
    return ap


def main(argv: list[str] | None = None) -> int:
    ap = parser()
    args = ap.parse_args(argv)
    for name in ("episodes", "states", "batch", "draws"):
        if getattr(args, name, 1) < 1:
            ap.error(f"--{name} must be >= 1, got {getattr(args, name)}")
    torch.set_num_threads(1)
    run_command(lambda: print(args.func(args)))  # a user error: one line on stderr, exit status 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
