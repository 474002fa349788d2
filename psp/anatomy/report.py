"""Calibration report: planned PW / GS of every instance next to the paper's and literature's figures.

Rows (one per human, level, side) carry exactly ``JSON_KEYS``. Targets:
- per-human mean ideal penetration within 10 % of the paper's ideal column (method section 10);
- per-human mean ideal damage within 25 % of the paper's;
- Duke's PW per level (mean of both sides) within 15 % of the literature (method section 13);
- transverse angle and PW increasing from L1 to L5 (level means of both sides: each level at
  least the previous minus a tolerance, and L5 above L1 by more than it). The tolerance is
  the planner's resolution: ``ANGLE_TREND_TOLERANCE_DEG`` (its fine angle step) and
  ``PW_TREND_TOLERANCE_MM``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from psp.core.instance import LEVELS, Instance

PAPER_IDEAL_PENETRATION_MM: dict[str, float] = {"Duke": 53.0, "Glenn": 50.1, "Ella": 48.2, "Jeduk": 55.5, "Fats": 49.5}
PAPER_IDEAL_DAMAGE_MM: dict[str, float] = {"Duke": 37.3, "Glenn": 90.4, "Ella": 31.6, "Jeduk": 85.9, "Fats": 30.5}
LITERATURE_PW_MM: dict[str, float] = {"L1": 8.7, "L2": 8.9, "L3": 10.3, "L4": 12.9, "L5": 18.0}
LITERATURE_TRANSVERSE_DEG: dict[str, float] = {"L1": 11.0, "L2": 12.0, "L3": 14.0, "L4": 18.0, "L5": 30.0}
PENETRATION_TOLERANCE = 0.10
DAMAGE_TOLERANCE = 0.25
PW_TOLERANCE = 0.15
PW_TARGET_HUMAN = "Duke"
ANGLE_TREND_TOLERANCE_DEG = 1.0
PW_TREND_TOLERANCE_MM = 0.1

JSON_KEYS: tuple[str, ...] = ("human", "level", "side", "pw_mm", "d_mm", "transverse_deg", "sagittal_deg",
                              "ideal_penetration_mm", "ideal_damage_mm")


def _paper_name(human: str, table: dict[str, float]) -> str | None:
    """The paper's spelling of a human's name (case-insensitive match), or None."""
    for k in table:
        if k.lower() == human.lower():
            return k
    return None


def instance_row(inst: Instance, extra: bool = False) -> dict:
    """One report row of an instance: exactly JSON_KEYS, plus with ``extra`` the transverse
    angle of the pedicle's own axis (the PW cylinder's), ``pedicle_transverse_deg`` (None when
    the planner did not record it)."""
    g = inst.gs
    row = {"human": inst.human, "level": inst.level, "side": inst.side, "pw_mm": float(g.pw_mm),
           "d_mm": float(g.d_mm), "transverse_deg": float(g.transverse_deg), "sagittal_deg": float(g.sagittal_deg),
           "ideal_penetration_mm": float(g.ideal_penetration_mm), "ideal_damage_mm": float(g.ideal_damage_mm)}
    if extra:
        from psp.anatomy.axes import gs_angles

        axis = getattr(g, "pedicle_axis", None)
        row["pedicle_transverse_deg"] = None if axis is None else float(gs_angles(axis, inst.side)[0])
    return row


def report_rows(instances: Sequence[Instance], extra: bool = False) -> list[dict]:
    return [instance_row(i, extra) for i in instances]


def json_rows(rows: Sequence[dict]) -> list[dict]:
    """The rows reduced to exactly JSON_KEYS (what ``--json`` prints)."""
    return [{k: r[k] for k in JSON_KEYS} for r in rows]


@dataclass(frozen=True)
class Check:
    """One calibration target: ``measured`` against ``target`` (relative ``tolerance`` or None)."""

    name: str
    measured: float
    target: float | None
    tolerance: float | None
    passed: bool

    @property
    def mark(self) -> str:
        return "PASS" if self.passed else "FAIL"


def _rel_check(name: str, measured: float, target: float, tol: float) -> Check:
    return Check(name, measured, target, tol, bool(abs(measured - target) <= tol * target))


def _increasing(values: Sequence[float], tol: float) -> bool:
    return all(b >= a - tol for a, b in zip(values, values[1:], strict=False)) and values[-1] > values[0] + tol


def _level_means(rows: Sequence[dict], human: str, key: str) -> list[tuple[str, float]]:
    out = []
    for lv in LEVELS:
        v = [r[key] for r in rows if r["human"] == human and r["level"] == lv]
        if v:
            out.append((lv, float(np.mean(v))))
    return out


def check_targets(rows: Sequence[dict]) -> list[Check]:
    """All calibration checks that the rows allow (humans without paper figures get only the trends)."""
    checks: list[Check] = []
    humans = list(dict.fromkeys(r["human"] for r in rows))
    for h in humans:
        mine = [r for r in rows if r["human"] == h]
        pen = float(np.mean([r["ideal_penetration_mm"] for r in mine]))
        dam = float(np.mean([r["ideal_damage_mm"] for r in mine]))
        p = _paper_name(h, PAPER_IDEAL_PENETRATION_MM)
        if p is not None:
            checks.append(_rel_check(f"{h} mean ideal penetration", pen, PAPER_IDEAL_PENETRATION_MM[p],
                                     PENETRATION_TOLERANCE))
            checks.append(_rel_check(f"{h} mean ideal damage", dam, PAPER_IDEAL_DAMAGE_MM[p], DAMAGE_TOLERANCE))
        if h.lower() == PW_TARGET_HUMAN.lower():
            for lv, pw in _level_means(rows, h, "pw_mm"):
                checks.append(_rel_check(f"{h} {lv} PW", pw, LITERATURE_PW_MM[lv], PW_TOLERANCE))
        # (the pedicle axis's angle is shown, not checked: the widest cylinder's axis is only
        # fixed to a few degrees in a pedicle that flares at both ends)
        trends = [("pw_mm", "PW", PW_TREND_TOLERANCE_MM),
                  ("transverse_deg", "transverse angle", ANGLE_TREND_TOLERANCE_DEG)]
        for key, what, tol in trends:
            means = _level_means(rows, h, key)
            if len(means) >= 2:
                vals = [v for _, v in means]
                checks.append(Check(f"{h} {what} increasing {means[0][0]}->{means[-1][0]}",
                                    vals[-1] - vals[0], None, tol, _increasing(vals, tol)))
    return checks


def _trend_text(rows: Sequence[dict], check_name: str) -> str:
    """'8.1, 8.6, ...' level means behind a trend check (named '<human> <what> increasing ...')."""
    human = check_name.split(" ")[0]
    key = "pw_mm" if " PW increasing" in check_name else "transverse_deg"
    return ", ".join(f"{v:.1f}" for _, v in _level_means(rows, human, key))


def _fmt(v: float | None, nd: int = 1) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.{nd}f}"


def format_report(rows: Sequence[dict], checks: Sequence[Check] | None = None) -> str:
    """Plain-text report: one line per row, then per-human means and the target checks."""
    checks = check_targets(rows) if checks is None else checks
    lines = []
    head = (f"{'human':<8}{'level':<6}{'side':<7}{'PW':>6}{'lit':>6}{'d':>6}{'trans':>7}{'ped':>6}{'lit':>5}"
            f"{'sagit':>7}{'pen':>7}{'paper':>7}{'dam':>7}{'paper':>7}")
    lines.append("per (human, level, side): PW and d in mm (lit = Zindrick 1987), angles in degrees")
    lines.append("(trans = GS transverse angle, ped = the pedicle axis's, i.e. the PW cylinder's),")
    lines.append("ideal penetration / damage in mm (paper = the paper's ideal column, per-human means)")
    lines.append(head)
    lines.append("-" * len(head))
    for r in rows:
        p = _paper_name(r["human"], PAPER_IDEAL_PENETRATION_MM)
        lines.append(
            f"{r['human']:<8}{r['level']:<6}{r['side']:<7}{r['pw_mm']:>6.2f}{_fmt(LITERATURE_PW_MM.get(r['level'])):>6}"
            f"{r['d_mm']:>6.2f}{r['transverse_deg']:>7.1f}{_fmt(r.get('pedicle_transverse_deg')):>6}"
            f"{_fmt(LITERATURE_TRANSVERSE_DEG.get(r['level']), 0):>5}"
            f"{r['sagittal_deg']:>7.1f}{r['ideal_penetration_mm']:>7.1f}"
            f"{_fmt(PAPER_IDEAL_PENETRATION_MM.get(p) if p else None):>7}"
            f"{r['ideal_damage_mm']:>7.1f}{_fmt(PAPER_IDEAL_DAMAGE_MM.get(p) if p else None):>7}")
    lines.append("")
    lines.append("per-human means (measured vs paper):")
    lines.append(f"{'human':<8}{'PW':>7}{'trans':>7}{'pen':>7}{'paper':>7}{'':>6}{'dam':>7}{'paper':>7}{'':>6}")
    by_name = {c.name: c for c in checks}
    for h in dict.fromkeys(r["human"] for r in rows):
        mine = [r for r in rows if r["human"] == h]
        pc = by_name.get(f"{h} mean ideal penetration")
        dc = by_name.get(f"{h} mean ideal damage")
        lines.append(
            f"{h:<8}{np.mean([r['pw_mm'] for r in mine]):>7.2f}{np.mean([r['transverse_deg'] for r in mine]):>7.1f}"
            f"{np.mean([r['ideal_penetration_mm'] for r in mine]):>7.1f}{_fmt(pc.target if pc else None):>7}"
            f"{(pc.mark if pc else '-'):>6}"
            f"{np.mean([r['ideal_damage_mm'] for r in mine]):>7.1f}{_fmt(dc.target if dc else None):>7}"
            f"{(dc.mark if dc else '-'):>6}")
    lines.append("")
    lines.append("targets: penetration within 10 %, damage within 25 % of the paper; Duke PW within 15 % of "
                 "the literature; PW and transverse angle increasing L1 -> L5 (level means, tolerance "
                 f"{PW_TREND_TOLERANCE_MM} mm / {ANGLE_TREND_TOLERANCE_DEG} deg)")
    for c in checks:
        if c.target is not None:
            err = 100.0 * (c.measured - c.target) / c.target
            lines.append(f"  [{c.mark}] {c.name}: {c.measured:.2f} vs {c.target:.2f} ({err:+.1f} %, "
                         f"tolerance {100 * c.tolerance:.0f} %)")
        else:
            lines.append(f"  [{c.mark}] {c.name} (last - first = {c.measured:+.2f}, level means "
                         f"{_trend_text(rows, c.name)})")
    n_fail = sum(not c.passed for c in checks)
    lines.append(f"{len(checks) - n_fail} of {len(checks)} targets met")
    return "\n".join(lines)


def markdown_table(rows: Sequence[dict], checks: Sequence[Check] | None = None) -> str:
    """Per-human and per-level calibration tables in Markdown (for docs/anatomy.md)."""
    checks = check_targets(rows) if checks is None else checks
    by_name = {c.name: c for c in checks}
    out = ["| human | mean PW (mm) | mean transverse (deg) | mean sagittal (deg) | ideal penetration (mm) | paper "
           "| within 10 % | ideal damage (mm) | paper | within 25 % |",
           "|---|---|---|---|---|---|---|---|---|---|"]
    for h in dict.fromkeys(r["human"] for r in rows):
        mine = [r for r in rows if r["human"] == h]
        pc = by_name.get(f"{h} mean ideal penetration")
        dc = by_name.get(f"{h} mean ideal damage")
        mean = {k: np.mean([r[k] for r in mine]) for k in ("pw_mm", "transverse_deg", "sagittal_deg",
                                                            "ideal_penetration_mm", "ideal_damage_mm")}
        out.append(
            f"| {h} | {mean['pw_mm']:.2f} | {mean['transverse_deg']:.1f} | "
            f"{mean['sagittal_deg']:.1f} | {mean['ideal_penetration_mm']:.1f} | "
            f"{_fmt(pc.target if pc else None)} | {pc.mark if pc else '-'} | "
            f"{mean['ideal_damage_mm']:.1f} | {_fmt(dc.target if dc else None)} | {dc.mark if dc else '-'} |")
    out.append("")
    humans = list(dict.fromkeys(r["human"] for r in rows))
    out.append("| level | literature PW (mm) | " + " | ".join(f"{h} PW" for h in humans)
               + " | literature transverse (deg) | "
               + " | ".join(f"{h} GS / pedicle transverse" for h in humans) + " |")
    out.append("|---" * (3 + 2 * len(humans)) + "|")
    for lv in LEVELS:
        pws, trs = [], []
        for h in humans:
            v = [r for r in rows if r["human"] == h and r["level"] == lv]
            pws.append(f"{np.mean([r['pw_mm'] for r in v]):.2f}" if v else "-")
            ped = [r.get("pedicle_transverse_deg") for r in v]
            ped_s = f"{np.mean(ped):.1f}" if v and all(p is not None for p in ped) else "-"
            trs.append(f"{np.mean([r['transverse_deg'] for r in v]):.1f} / {ped_s}" if v else "-")
        out.append(f"| {lv} | {LITERATURE_PW_MM[lv]} | " + " | ".join(pws)
                   + f" | {LITERATURE_TRANSVERSE_DEG[lv]:.0f} | " + " | ".join(trs) + " |")
    out.append("")
    for c in checks:
        if c.target is not None:
            out.append(f"- {c.mark}: {c.name} {c.measured:.2f} vs {c.target:.2f} "
                       f"({100.0 * (c.measured - c.target) / c.target:+.1f} %, tolerance {100 * c.tolerance:.0f} %)")
        else:
            out.append(f"- {c.mark}: {c.name} (level means {_trend_text(rows, c.name)})")
    return "\n".join(out)
