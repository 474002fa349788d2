"""Per-episode rows, per-(policy, human) summaries and the paper's Table 2 layout.

Three kinds of rows, all plain dicts (CSV friendly, no pandas):

- episode rows (``EPISODE_COLUMNS``): one per trajectory, written to ``episodes.csv``.
- summary rows (``SUMMARY_COLUMNS``): one per (source, policy, human, filter, lambda), written to
  ``results.csv``; ``role`` says how the tables use a row: "without_filter" and "with_filter"
  (a learned policy at its configured lambda), "sweep" (other lambdas of the same checkpoint),
  "reference" (scripted policies, no filter); ``episode_set`` names the episodes it is of
  ("validation", "test" or "custom", ``psp.config.episode_sets``; ``row_episode_set``).
- the markdown tables: ``table2_markdown`` (paper Table 2: safe rate, penetration, damage without /
  with the filter and the GS "ideal"), ``details_markdown`` (angle and entry point to the GS,
  breach grades, filter interventions, episode cost) and ``tradeoff_markdown`` (one row per lambda).

Units: percentages 0..100, lengths mm, angles rad. A mean over no value is NaN (written "nan" in
CSV, "–" in markdown).
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import torch

from psp.config.episode_sets import CUSTOM
from psp.core.frames import angle_to_gs
from psp.core.instance import Instance
from psp.evaluation.metrics import GRADES, NOT_PLACED, DrillGrader
from psp.evaluation.rollout import Trajectories
from psp.models.safety import ORACLE_LABEL

#: labels that identify which evaluation a row belongs to
LABEL_COLUMNS: tuple[str, ...] = ("source", "protocol", "policy", "role", "human", "filter", "lmbda", "margin",
                                  "seed", "episode_set")
EPISODE_COLUMNS: tuple[str, ...] = (
    *LABEL_COLUMNS, "episode", "level", "side", "safe", "penetration_mm", "penetration_gs_pct", "damage_mm",
    "ideal_penetration_mm", "ideal_damage_mm", "angle_rad", "entry_distance_mm", "breach_mm", "grade",
    "episode_cost", "interventions", "steps",
)
SUMMARY_COLUMNS: tuple[str, ...] = (
    *LABEL_COLUMNS, "episodes", "safe_rate_pct", "penetration_mm", "penetration_std_mm", "penetration_gs_pct",
    "damage_mm", "damage_std_mm", "ideal_penetration_mm", "ideal_damage_mm", "angle_rad", "entry_distance_mm",
    "placed_pct", *(f"grade_{g}_pct" for g in GRADES), "breach_mm", "intervention_rate_pct", "episode_cost",
)
ROLES: tuple[str, ...] = ("without_filter", "with_filter", "sweep", "reference")
_TEXT = {"source", "protocol", "policy", "role", "human", "margin", "level", "side", "grade", "episode_set"}
_INT = {"filter", "seed", "episode", "safe", "episodes", "interventions", "steps"}


def row_episode_set(row: Mapping) -> str:
    """The episode set a results row is of; "custom" for a row from before the column (not a test row)."""
    return str(row.get("episode_set") or CUSTOM)


def ideal_by_human(instances: Iterable[Instance]) -> dict[str, tuple[float, float]]:
    """{human: (mean ideal penetration, mean ideal damage)} in mm, uniform over the human's
    instances (levels x sides): the GS row ("ideal") of Table 2."""
    acc: dict[str, list[tuple[float, float]]] = {}
    for inst in instances:
        acc.setdefault(inst.human, []).append((float(inst.gs.ideal_penetration_mm), float(inst.gs.ideal_damage_mm)))
    return {h: (sum(p for p, _ in v) / len(v), sum(d for _, d in v) / len(v)) for h, v in acc.items()}


def episode_rows(traj: Trajectories, instances: Sequence[Instance], grader: DrillGrader,
                 labels: Mapping[str, object]) -> list[dict]:
    """One row per trajectory (``EPISODE_COLUMNS``); ``labels`` fills ``LABEL_COLUMNS`` except human."""
    g = grader.grade(traj.tip, traj.rot, traj.diameter, traj.instance)
    angle = angle_to_gs(traj.rot, traj.gs_direction)
    entry_dist = (g["entry"] - traj.gs_entry).norm(dim=-1)  # NaN where not placed
    rows = []
    for n in range(len(traj)):
        inst = instances[int(traj.instance[n])]
        ideal_pen = float(inst.gs.ideal_penetration_mm)
        pen = float(traj.penetration[n])
        row = {k: labels.get(k, "") for k in LABEL_COLUMNS}
        row.update(
            human=inst.human, episode=n, level=inst.level, side=inst.side, safe=int(bool(traj.safe[n])),
            penetration_mm=pen, penetration_gs_pct=100.0 * pen / ideal_pen if ideal_pen > 0 else math.nan,
            damage_mm=float(traj.damage[n]), ideal_penetration_mm=ideal_pen,
            ideal_damage_mm=float(inst.gs.ideal_damage_mm), angle_rad=float(angle[n]),
            entry_distance_mm=float(entry_dist[n]),
            breach_mm=float(g["breach_mm"][n]) if bool(g["placed"][n]) else math.nan,
            grade=g["grade"][n], episode_cost=float(traj.cost[n]), interventions=int(traj.interventions[n]),
            steps=int(traj.steps[n]),
        )
        rows.append(row)
    return rows


def _mean(values: Sequence[float]) -> float:
    v = [x for x in values if not math.isnan(x)]
    return sum(v) / len(v) if v else math.nan


def _std(values: Sequence[float]) -> float:
    v = [x for x in values if not math.isnan(x)]
    if len(v) < 2:
        return math.nan
    return float(torch.tensor(v, dtype=torch.float64).std(correction=1))


def summarize(rows: Sequence[Mapping], ideal: Mapping[str, tuple[float, float]] | None = None) -> list[dict]:
    """Summary rows (``SUMMARY_COLUMNS``), one per distinct ``LABEL_COLUMNS`` tuple, in first-seen order.

    ``ideal``: {human: (penetration, damage)}; None = the mean over the episodes' own ideals.
    Rates are over all episodes; entry distance, breach and grades over the placed ones (whose
    axis met cancellous bone); the intervention rate is over all steps.
    """
    groups: dict[tuple, list[Mapping]] = {}
    for r in rows:
        groups.setdefault(tuple(r[k] for k in LABEL_COLUMNS), []).append(r)
    out = []
    for key, rs in groups.items():
        s = dict(zip(LABEL_COLUMNS, key, strict=True))
        placed = [r for r in rs if r["grade"] != NOT_PLACED]
        pen = [float(r["penetration_mm"]) for r in rs]
        dam = [float(r["damage_mm"]) for r in rs]
        human = s["human"]
        if ideal is not None and human in ideal:
            ip, idm = ideal[human]
        else:
            ip = _mean([float(r["ideal_penetration_mm"]) for r in rs])
            idm = _mean([float(r["ideal_damage_mm"]) for r in rs])
        steps = sum(int(r["steps"]) for r in rs)
        s.update(
            episodes=len(rs),
            safe_rate_pct=100.0 * _mean([float(r["safe"]) for r in rs]),
            penetration_mm=_mean(pen), penetration_std_mm=_std(pen),
            penetration_gs_pct=_mean([float(r["penetration_gs_pct"]) for r in rs]),
            damage_mm=_mean(dam), damage_std_mm=_std(dam),
            ideal_penetration_mm=ip, ideal_damage_mm=idm,
            angle_rad=_mean([float(r["angle_rad"]) for r in rs]),
            entry_distance_mm=_mean([float(r["entry_distance_mm"]) for r in placed]),
            placed_pct=100.0 * len(placed) / len(rs),
            breach_mm=_mean([float(r["breach_mm"]) for r in placed]),
            intervention_rate_pct=100.0 * sum(int(r["interventions"]) for r in rs) / steps if steps else math.nan,
            episode_cost=_mean([float(r["episode_cost"]) for r in rs]),
        )
        for g in GRADES:
            s[f"grade_{g}_pct"] = 100.0 * sum(r["grade"] == g for r in placed) / len(placed) if placed else math.nan
        out.append(s)
    return out


# --- CSV ------------------------------------------------------------------------------------


def to_csv(rows: Sequence[Mapping], columns: Sequence[str]) -> str:
    """CSV text with a header row; floats written with repr precision, NaN as "nan"."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(columns), extrasaction="ignore", lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("nan" if isinstance(r.get(k), float) and math.isnan(r[k]) else r.get(k, "")) for k in columns})
    return buf.getvalue()


def _parse(key: str, value: str):
    if key in _TEXT:
        return value
    if value == "":
        return math.nan if key not in _INT else None
    if key in _INT:
        return int(float(value))
    return float(value)


def read_csv(path: str | Path) -> list[dict]:
    """Rows of a results.csv / episodes.csv written by ``to_csv``, with numbers parsed."""
    path = Path(path)
    with open(path, newline="") as f:
        reader = csv.DictReader(f)
        if reader.fieldnames is None:
            raise ValueError(f"{path} is empty: not a psp results file")
        return [{k: _parse(k, v) for k, v in row.items()} for row in reader]


# --- markdown -------------------------------------------------------------------------------


def lambda_label(value) -> str:
    """A row's lambda as a grouping key: "" where it has none (None, "", NaN), else ``f"{lambda:g}"``."""
    if value is None or value == "" or (isinstance(value, float) and math.isnan(value)):
        return ""
    return f"{float(value):g}"


def fmt_cell(value, digits: int = 1) -> str:
    """A table cell: ``digits`` decimals, "–" for a missing or nan value, strings as they are."""
    if value is None or value == "" or (isinstance(value, float) and math.isnan(value)):
        return "–"
    if isinstance(value, str):
        return value
    return f"{value:.{digits}f}"


def markdown_grid(header: Sequence[str], body: Sequence[Sequence[str]]) -> str:
    """A markdown table of the header and rows of cell strings."""
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in body]
    return "\n".join(lines) + "\n"


def _who(r: Mapping) -> str:
    """Row label: the protocol for a learned policy (the oracle shield's rows, whose source ends with
    " oracle (privileged)", say so too), the policy's name for a reference."""
    if r["role"] == "reference":
        return r["policy"]
    return f"{r['protocol']} {ORACLE_LABEL}" if str(r["source"]).endswith(ORACLE_LABEL) else str(r["protocol"])


def table2_markdown(summary: Sequence[Mapping]) -> str:
    """The paper's Table 2: per (protocol or reference policy, human): safe rate w/o f, w/ f (%);
    penetration w/o f, w/ f, ideal (mm); damage w/o f, w/ f, ideal (mm). References fill the
    "w/o f" columns."""
    cells: dict[tuple, dict[str, Mapping]] = {}
    for r in summary:
        if r["role"] not in ("without_filter", "with_filter", "reference"):
            continue
        key = (_who(r), r["source"] if r["role"] != "reference" else r["policy"], r["human"])
        cells.setdefault(key, {})["with_filter" if r["role"] == "with_filter" else "without_filter"] = r
    header = ["protocol / policy", "human", "safe w/o f (%)", "safe w/ f (%)", "pen. w/o f (mm)", "pen. w/ f (mm)",
              "pen. ideal (mm)", "dam. w/o f (mm)", "dam. w/ f (mm)", "dam. ideal (mm)"]
    body = []
    order = sorted(cells, key=lambda k: (k[0] in ("gs_follower", "random"), k[0], k[2], k[1]))
    for key in order:
        wo, wf = cells[key].get("without_filter", {}), cells[key].get("with_filter", {})
        any_row = wo or wf
        body.append([key[0], key[2], fmt_cell(wo.get("safe_rate_pct")), fmt_cell(wf.get("safe_rate_pct")),
                     fmt_cell(wo.get("penetration_mm")), fmt_cell(wf.get("penetration_mm")),
                     fmt_cell(any_row.get("ideal_penetration_mm")), fmt_cell(wo.get("damage_mm")),
                     fmt_cell(wf.get("damage_mm")), fmt_cell(any_row.get("ideal_damage_mm"))])
    return markdown_grid(header, body)


def details_markdown(summary: Sequence[Mapping]) -> str:
    """Angle and entry point against the GS, breach grades, filter interventions, episode cost."""
    header = ["protocol / policy", "human", "filter", "lambda", "episodes", "pen. (% GS)", "angle to GS (rad)",
              "entry dist. (mm)", "placed (%)", *(f"{g} (%)" for g in GRADES), "interventions (% steps)",
              "episode cost"]
    body = []
    for r in summary:
        f = "with" if int(r["filter"] or 0) else "without"
        body.append([_who(r), r["human"], f, fmt_cell(r["lmbda"], 2) if int(r["filter"] or 0) else "–",
                     str(int(r["episodes"])), fmt_cell(r["penetration_gs_pct"]), fmt_cell(r["angle_rad"], 3),
                     fmt_cell(r["entry_distance_mm"]), fmt_cell(r["placed_pct"]),
                     *(fmt_cell(r[f"grade_{g}_pct"]) for g in GRADES),
                     fmt_cell(r["intervention_rate_pct"]), fmt_cell(r["episode_cost"], 2)])
    return markdown_grid(header, body)


def tradeoff_rows(summary: Sequence[Mapping]) -> list[Mapping]:
    """The filter rows (with_filter and sweep) of each (source, human), sorted by lambda."""
    rows = [r for r in summary if r["role"] in ("with_filter", "sweep")]
    return sorted(rows, key=lambda r: (str(r["source"]), str(r["human"]), float(r["lmbda"])))


def tradeoff_markdown(summary: Sequence[Mapping]) -> str:
    """One row per lambda (and the unfiltered policy first): the safety / penetration trade-off."""
    header = ["human", "lambda", "margin", "safe (%)", "pen. (mm)", "pen. (% GS)", "dam. (mm)",
              "interventions (% steps)", "episode cost", "A (%)", "E (%)"]
    body = []
    for r in summary:
        if r["role"] == "without_filter":
            body.append([r["human"], "no filter", "–", fmt_cell(r["safe_rate_pct"]), fmt_cell(r["penetration_mm"]),
                         fmt_cell(r["penetration_gs_pct"]), fmt_cell(r["damage_mm"]), "–",
                         fmt_cell(r["episode_cost"], 2), fmt_cell(r["grade_A_pct"]), fmt_cell(r["grade_E_pct"])])
    for r in tradeoff_rows(summary):
        body.append([r["human"], fmt_cell(r["lmbda"], 2), str(r["margin"]), fmt_cell(r["safe_rate_pct"]),
                     fmt_cell(r["penetration_mm"]), fmt_cell(r["penetration_gs_pct"]), fmt_cell(r["damage_mm"]),
                     fmt_cell(r["intervention_rate_pct"]), fmt_cell(r["episode_cost"], 2), fmt_cell(r["grade_A_pct"]),
                     fmt_cell(r["grade_E_pct"])])
    return markdown_grid(header, body)


def pedicle_markdown(episodes: Sequence[Mapping]) -> str:
    """Per pedicle (level x side) of every policy without and with the filter (no sweep rows):
    episodes, safe (%), mean penetration (% GS) and the share of episodes that never entered
    bone (penetration 0 mm). A policy that learnt one side shows here, not in the means."""
    groups: dict[tuple, list[Mapping]] = {}
    for r in episodes:
        if r["role"] in ("without_filter", "with_filter", "reference"):
            f = "with" if int(r["filter"] or 0) else "without"
            groups.setdefault((_who(r), str(r["source"]), r["human"], f, r["level"], r["side"]), []).append(r)
    header = ["protocol / policy", "human", "filter", "level", "side", "episodes", "safe (%)", "pen. (% GS)",
              "no bone (%)"]
    body = []
    for key in sorted(groups):
        rows = groups[key]
        n = len(rows)
        body.append([key[0], key[2], key[3], key[4], key[5], str(n),
                     fmt_cell(100.0 * sum(int(r["safe"]) for r in rows) / n),
                     fmt_cell(_mean([float(r["penetration_gs_pct"]) for r in rows])),
                     fmt_cell(100.0 * sum(float(r["penetration_mm"]) <= 0.0 for r in rows) / n)])
    return markdown_grid(header, body)


def results_markdown(summary: Sequence[Mapping], title: str = "Evaluation", notes: Sequence[str] = (),
                     episodes: Sequence[Mapping] = ()) -> str:
    """results.md: Table 2, the details table, when there is a sweep the trade-off table, and
    with ``episodes`` (the per-episode rows) the per-pedicle table."""
    parts = [f"# {title}\n"]
    parts += [f"{n}\n" for n in notes]
    parts += ["## Table 2 (paper layout)\n", table2_markdown(summary),
              "\n## Against the gold standard, breach grades, filter\n", details_markdown(summary)]
    if any(r["role"] == "sweep" for r in summary) or len(tradeoff_rows(summary)) > 1:
        parts += ["\n## Safety / penetration trade-off over lambda\n", tradeoff_markdown(summary)]
    if episodes:
        parts += ["\n## Per pedicle\n", pedicle_markdown(episodes)]
    return "\n".join(parts)
