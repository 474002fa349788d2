"""Combine evaluations and run folders under one folder into the paper's Table 2.

    python -m psp.evaluate gather=multirun/table2          # or: python -m psp.evaluation.gather DIR

Under the folder (searched recursively):
- run folders (``config.yaml`` + ``checkpoints/``, from ``python -m psp.train``, single runs or
  Hydra multiruns of both protocols): their ``evaluation/*/results.csv`` files are read; a run
  folder without one that holds test rows is evaluated first on its test set (``evaluate_missing``,
  method section 10 defaults) into ``<run>/evaluation/<timestamp>-<4 hex>/``.
- any other ``results.csv`` (scripted references ``outputs/evaluate/gs_follower__Duke/...``, the
  jobs of a ``-m safety.lmbda=...`` multirun).

Only rows on the test set (``episode_set`` "test", psp.config.episode_sets) make the table: the others
(validation, custom, and files from before the column) are left out with one warning line naming how many
and from where, and a gather with no test row is refused.

A results.csv that cannot be read (not text, other columns, values that do not parse) is named in the
error when it is the only one, and otherwise left out with a warning (logged, and listed in table2.md's
notes). Rows are de-duplicated by (source, policy, human, filter, lambda, role, seed), the newest file
winning. When one (source, human) has "with_filter" rows at several lambdas (a lambda
multirun), the one at the run's configured ``safety.lmbda`` stays "with_filter" (the smallest
lambda when the run's config is not found) and the others become "sweep" rows of the trade-off.
Outputs (``table2.csv``, ``table2.md``, ``tradeoff.png`` when there are sweeps) are named so that
a later gather does not read them back as inputs.
"""

from __future__ import annotations

import argparse
import csv
import logging
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from omegaconf import OmegaConf

from psp.config.checks import STAGES_FILE, SUPERSEDED
from psp.config.run_dir import unique_suffix
from psp.evaluation import atomic
from psp.evaluation.evaluator import is_run_folder
from psp.evaluation.tables import SUMMARY_COLUMNS, lambda_label, read_csv, results_markdown, row_episode_set, to_csv
from psp.training.checkpoints import checkpoint_path

RESULTS_NAME = "results.csv"
TEST = "test"  # the only episode set Table 2 reports
TABLE_NAME = "table2"
KEY_COLUMNS = ("source", "policy", "human", "role", "filter")  # what rows are told apart by (with lmbda, seed)

log = logging.getLogger("psp.evaluate")


def find_run_folders(root: str | Path) -> list[Path]:
    """Run folders under ``root`` (``root`` itself included), sorted; evaluation outputs skipped."""
    root = Path(root)
    found = [root] if is_run_folder(root) else []
    found += [p.parent for p in root.rglob("config.yaml") if is_run_folder(p.parent) and p.parent != root
              and "evaluation" not in p.parent.relative_to(root).parts
              and not (p.parent.parent / STAGES_FILE).is_file()  # a pipeline's safety stage: not a row
              and SUPERSEDED not in p.parent.relative_to(root).parts]
    return sorted(set(found))


def newest_test_evaluation(run_dir: str | Path) -> Path | None:
    """The newest ``<run>/evaluation/*/results.csv`` or ``<run>/test/results.csv`` (a pipeline's test stage, by
    modification time) with rows on the test set, or None."""
    found = [*Path(run_dir).glob(f"evaluation/*/{RESULTS_NAME}"), *Path(run_dir).glob(f"test/{RESULTS_NAME}")]
    files = sorted((f for f in found if not atomic.is_staging(f)), key=lambda p: p.stat().st_mtime)
    for f in reversed(files):
        try:
            if any(row_episode_set(r) == TEST for r in read_results(f)):
                return f
        except ValueError:  # an unreadable file is named by the gather itself
            continue
    return None


def find_results(root: str | Path) -> list[Path]:
    """Every results.csv under ``root``, oldest first (result sets still being written skipped)."""
    root = Path(root)
    return sorted((f for f in root.rglob(RESULTS_NAME) if not atomic.is_staging(f.relative_to(root))
                   and SUPERSEDED not in f.relative_to(root).parts), key=lambda p: p.stat().st_mtime)


def _key(r: Mapping) -> tuple:
    return (str(r["source"]), str(r["policy"]), str(r["human"]), int(r["filter"] or 0), lambda_label(r.get("lmbda")),
            str(r["role"]), r.get("seed"))


def _configured_lmbda(root: Path, source: str) -> float | None:
    for cfg in root.rglob("config.yaml"):
        if cfg.parent.name == source and is_run_folder(cfg.parent):
            try:
                return float(OmegaConf.load(cfg).safety.lmbda)
            except Exception:  # an unreadable config: fall back to the smallest lambda
                return None
    return None


def read_results(path: str | Path) -> list[dict]:
    """The rows of one results.csv, each with the columns ``combine`` reads; a one-line ``ValueError`` naming
    the file and what is wrong with it otherwise (not text, not CSV, other columns, unreadable values)."""
    try:
        with open(path, newline="") as f:
            header = next(csv.reader(f), [])
        missing = [k for k in KEY_COLUMNS if k not in header]
        if missing:
            raise ValueError(f"no {', '.join(missing)} column (it has {', '.join(header[:8]) or 'none'})")
        rows = read_csv(path)
        for r in rows:
            _key(r)  # the values the rows are combined by must parse (a short row's are None)
    except (UnicodeDecodeError, csv.Error, ValueError, TypeError) as err:
        reason = "not UTF-8 text" if isinstance(err, UnicodeDecodeError) else " ".join(str(err).split())
        raise ValueError(f"{path} is not a psp results.csv: {reason}") from None
    return rows


def read_all(files: list[Path]) -> tuple[dict[Path, list[dict]], list[str]]:
    """(rows of each readable file, one message per file ``read_results`` refused), in the order of ``files``."""
    rows, problems = {}, []
    for f in files:
        try:
            rows[f] = read_results(f)
        except ValueError as err:
            problems.append(str(err))
    return rows, problems


def combine(files: list[Path], root: Path | None = None) -> list[dict]:
    """De-duplicated summary rows of ``files`` (later files win), with lambda roles resolved; ``ValueError``
    naming the first file that is not a psp results.csv."""
    rows, problems = read_all(files)
    if problems:
        raise ValueError(problems[0])
    return _combine(rows, root)


def _combine(per_file: Mapping[Path, list[dict]], root: Path | None) -> list[dict]:
    rows: dict[tuple, dict] = {}
    for file_rows in per_file.values():
        for r in file_rows:
            rows[_key(r)] = r
    out = list(rows.values())
    filt: dict[tuple, list[dict]] = {}
    for r in out:
        if r["role"] == "with_filter":
            filt.setdefault((str(r["source"]), str(r["human"])), []).append(r)
    for (source, _), group in filt.items():
        if len({float(r["lmbda"]) for r in group}) < 2:
            continue
        want = _configured_lmbda(root, source) if root is not None else None
        lams = sorted(float(r["lmbda"]) for r in group)
        keep = want if want in lams else lams[0]
        for r in group:
            if float(r["lmbda"]) != keep:
                r["role"] = "sweep"
    return out


def test_rows(per_file: Mapping[Path, list[dict]], root: Path) -> tuple[dict[Path, list[dict]], str]:
    """(each file's rows on the test set, one line saying how many other rows were left out and from where;
    "" when none were); a one-line ``ValueError`` when no row is on the test set. A row from before the
    ``episode_set`` column counts as "custom"."""
    kept: dict[Path, list[dict]] = {}
    other: dict[tuple[str, str], int] = {}
    for f, rows in per_file.items():
        kept[f] = [r for r in rows if row_episode_set(r) == TEST]
        for r in rows:
            if row_episode_set(r) != TEST:
                where = str(f.relative_to(root)) if root in f.parents else str(f)
                other[(where, row_episode_set(r))] = other.get((where, row_episode_set(r)), 0) + 1
    n = sum(other.values())
    places = ", ".join(f"{k} {name} in {where}" for (where, name), k in sorted(other.items()))
    if not any(kept.values()):
        raise ValueError(f"gather={root}: no row on the test set in {len(per_file)} results file(s) ({n} rows of "
                         f"other sets: {places}): evaluate with python -m psp.evaluate run=<run> episode_set=test")
    kept = {f: rows for f, rows in kept.items() if rows}
    return kept, (f"left out {n} row(s) not on the test set: {places}" if n else "")


def gather(root: str | Path, out_dir: str | Path | None = None, evaluate_missing: bool = True,
           evaluate_run: Callable[[Path, Path], object] | None = None,
           figures: bool = True) -> tuple[list[dict], dict[str, Path]]:
    """Combine everything under ``root``; write table2.csv / table2.md (+ tradeoff.png) to ``out_dir``.

    Args:
        evaluate_missing: evaluate run folders that have no evaluation yet, with ``evaluate_run``
            (run_dir, out_dir) (default: ``psp.evaluation.evaluate_run_folder`` with the method's defaults).
    Returns:
        (summary rows, written paths).
    """
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"gather={root}: no such folder")
    out = Path(out_dir) if out_dir is not None else root / TABLE_NAME
    for run_dir in find_run_folders(root):
        if newest_test_evaluation(run_dir) is None:
            if not evaluate_missing:
                continue
            if not checkpoint_path(run_dir, "last").is_file():
                continue  # a run that has not written a checkpoint yet (still starting, or failed)
            target = run_dir / "evaluation" / f"{time.strftime('%Y%m%d-%H%M%S')}-{unique_suffix()}"
            if evaluate_run is None:
                from psp.evaluation import evaluate_run_folder

                evaluate_run_folder(run_dir, target)
            else:
                evaluate_run(run_dir, target)
    files = [f for f in find_results(root) if out not in f.parents]
    if not files:
        raise FileNotFoundError(
            f"gather={root}: no results.csv and no evaluable run folder found; train with python -m psp.train "
            f"(hydra.sweep.dir={root}) or evaluate with python -m psp.evaluate first"
        )
    per_file, problems = read_all(files)
    if not per_file:
        raise ValueError(f"gather={root}: no readable results.csv: {'; '.join(problems)}")
    notes = [f"gathered from {len(per_file)} results files under {root}"]
    if problems:  # one bad file does not hide the rest; the table says which one it left out
        log.warning("gather=%s: skipped %d unreadable results file(s): %s", root, len(problems), "; ".join(problems))
        notes += [f"skipped: {p}" for p in problems]
    per_file, left_out = test_rows(per_file, root)
    if left_out:  # Table 2 reports test episodes only (docs/evaluation.md, "Episode sets")
        log.warning("gather=%s: %s", root, left_out)
        notes.append(left_out)
    summary = _combine(per_file, root)
    paths: dict[str, Path] = {}
    try:  # the figure first: a failure leaves none of the outputs
        if figures and any(r["role"] == "sweep" for r in summary):
            from psp.evaluation.figures import plot_tradeoff

            paths["tradeoff"] = plot_tradeoff(summary, out / "tradeoff.png")
        paths["csv"] = atomic.write_text(out / f"{TABLE_NAME}.csv", to_csv(summary, SUMMARY_COLUMNS))
        paths["markdown"] = atomic.write_text(out / f"{TABLE_NAME}.md",
                                              results_markdown(summary, "Table 2 (gathered)", notes))
    except BaseException:
        for p in paths.values():
            Path(p).unlink(missing_ok=True)
        raise
    return summary, paths


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="python -m psp.evaluation.gather", description=__doc__.split("\n")[0])
    parser.add_argument("root", help="folder with run folders and / or evaluations")
    parser.add_argument("--out", default=None, help="output folder (default <root>/table2)")
    parser.add_argument("--no-evaluate", action="store_true", help="skip run folders without an evaluation")
    args = parser.parse_args(argv)
    _, paths = gather(args.root, args.out, evaluate_missing=not args.no_evaluate)
    print(Path(paths["markdown"]).read_text())
    print(f"written: {', '.join(str(p) for p in paths.values())}")


if __name__ == "__main__":
    from psp.training.cli import run_command

    run_command(main)  # a user error: one line on stderr, exit status 2
