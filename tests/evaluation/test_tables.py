"""psp.evaluation.tables: summaries worked by hand, CSV round trip, the Table 2 layout."""

import math

from psp.evaluation.metrics import GRADES
from psp.evaluation.tables import (
    EPISODE_COLUMNS,
    SUMMARY_COLUMNS,
    pedicle_markdown,
    read_csv,
    results_markdown,
    summarize,
    table2_markdown,
    to_csv,
)


def _ep(**kw):
    row = {k: "" for k in EPISODE_COLUMNS}
    row.update(source="run1", protocol="individual", policy="agent", role="without_filter", human="Duke",
               filter=0, lmbda=math.nan, margin="", seed=0, level="L3", side="left", ideal_penetration_mm=50.0,
               ideal_damage_mm=40.0, steps=200, interventions=0, angle_rad=0.1)
    row.update(kw)
    return row


def _rows():
    # 4 episodes without the filter: safe 1,1,0,1; penetration 40, 50, 10, 0; damage 30, 30, 60, 0;
    # grades A, B, E and not placed; entry distances 1, 3, 5 (placed), breach 0, 1, 7
    wo = [_ep(safe=1, penetration_mm=40.0, penetration_gs_pct=80.0, damage_mm=30.0, grade="A",
              entry_distance_mm=1.0, breach_mm=0.0, episode_cost=0.0),
          _ep(safe=1, penetration_mm=50.0, penetration_gs_pct=100.0, damage_mm=30.0, grade="B",
              entry_distance_mm=3.0, breach_mm=1.0, episode_cost=0.0),
          _ep(safe=0, penetration_mm=10.0, penetration_gs_pct=20.0, damage_mm=60.0, grade="E",
              entry_distance_mm=5.0, breach_mm=7.0, episode_cost=12.0),
          _ep(safe=1, penetration_mm=0.0, penetration_gs_pct=0.0, damage_mm=0.0, grade="-",
              entry_distance_mm=math.nan, breach_mm=math.nan, episode_cost=0.0)]
    # 2 episodes with the filter (lambda 1): 50 interventions out of 400 steps
    wf = [_ep(role="with_filter", filter=1, lmbda=1.0, margin="0", safe=1, penetration_mm=30.0,
              penetration_gs_pct=60.0, damage_mm=20.0, grade="A", entry_distance_mm=2.0, breach_mm=0.0,
              episode_cost=0.0, interventions=20),
          _ep(role="with_filter", filter=1, lmbda=1.0, margin="0", safe=1, penetration_mm=34.0,
              penetration_gs_pct=68.0, damage_mm=22.0, grade="A", entry_distance_mm=4.0, breach_mm=0.0,
              episode_cost=0.0, interventions=30)]
    return wo + wf


def test_summary_by_hand():
    s = summarize(_rows(), {"Duke": (53.0, 37.3)})
    assert len(s) == 2
    wo, wf = s
    assert wo["episodes"] == 4 and wo["safe_rate_pct"] == 75.0
    assert wo["penetration_mm"] == 25.0  # (40 + 50 + 10 + 0) / 4
    assert wo["damage_mm"] == 30.0  # (30 + 30 + 60 + 0) / 4
    assert wo["penetration_gs_pct"] == 50.0  # (80 + 100 + 20 + 0) / 4
    assert wo["ideal_penetration_mm"] == 53.0 and wo["ideal_damage_mm"] == 37.3
    assert wo["placed_pct"] == 75.0  # 3 of 4 met cancellous bone
    assert wo["entry_distance_mm"] == 3.0 and wo["breach_mm"] == (0 + 1 + 7) / 3
    # grades over the 3 placed: A, B, E = 33.3 % each
    assert math.isclose(wo["grade_A_pct"], 100 / 3) and wo["grade_C_pct"] == 0.0
    assert math.isclose(wo["grade_E_pct"], 100 / 3)
    assert wo["episode_cost"] == 3.0  # 12 / 4
    # std of (40, 50, 10, 0) with n - 1: sqrt(((15)^2 + 25^2 + 15^2 + 25^2) / 3) = sqrt(1700 / 3)
    assert math.isclose(wo["penetration_std_mm"], math.sqrt(1700 / 3))
    assert wf["intervention_rate_pct"] == 12.5  # 50 / 400 steps
    assert wf["safe_rate_pct"] == 100.0 and wf["penetration_mm"] == 32.0


def test_csv_round_trip(tmp_path):
    s = summarize(_rows())
    path = tmp_path / "results.csv"
    path.write_text(to_csv(s, SUMMARY_COLUMNS))
    back = read_csv(path)
    assert list(back[0]) == list(SUMMARY_COLUMNS)
    for a, b in zip(s, back, strict=True):
        for k in SUMMARY_COLUMNS:
            if isinstance(a[k], float) and math.isnan(a[k]):
                assert math.isnan(b[k]), k
            else:
                assert a[k] == b[k], k
    ep = tmp_path / "episodes.csv"
    ep.write_text(to_csv(_rows(), EPISODE_COLUMNS))
    assert [r["grade"] for r in read_csv(ep)] == ["A", "B", "E", "-", "A", "A"]


def test_table_columns():
    # the columns: Table 2 + angle, entry point, grades, interventions, episode cost
    for c in ("safe_rate_pct", "penetration_mm", "damage_mm", "ideal_penetration_mm", "ideal_damage_mm",
              "angle_rad", "entry_distance_mm", "intervention_rate_pct", "episode_cost",
              *(f"grade_{g}_pct" for g in GRADES)):
        assert c in SUMMARY_COLUMNS
    md = table2_markdown(summarize(_rows(), {"Duke": (53.0, 37.3)}))
    header = md.splitlines()[0]
    for c in ("safe w/o f", "safe w/ f", "pen. w/o f", "pen. w/ f", "pen. ideal", "dam. w/o f", "dam. w/ f",
              "dam. ideal"):
        assert c in header
    # one row for Duke with w/o and w/ f side by side: safe 75.0 / 100.0, penetration 25.0 / 32.0
    row = md.splitlines()[2]
    assert row.startswith("| individual | Duke | 75.0 | 100.0 | 25.0 | 32.0 | 53.0 | 30.0 | 21.0 | 37.3 |")
    full = results_markdown(summarize(_rows()))
    assert "Table 2" in full and "angle to GS (rad)" in full and "E (%)" in full


def test_per_pedicle_table_by_hand():
    # _rows(): all at L3/left. Move the last two unfiltered episodes (safe 0 and 1; 20 and 0 % of the
    # GS, penetration 10 and 0 mm) to L3/right, and add a sweep row, which the table leaves out.
    rows = _rows()
    rows[2]["side"] = rows[3]["side"] = "right"
    rows.append(_ep(role="sweep", filter=1, lmbda=4.0, margin="0", safe=1, penetration_mm=1.0, penetration_gs_pct=2.0,
                    damage_mm=0.0, grade="A", entry_distance_mm=1.0, breach_mm=0.0, episode_cost=0.0))
    body = pedicle_markdown(rows).splitlines()[2:]
    assert body == [
        "| individual | Duke | with | L3 | left | 2 | 100.0 | 64.0 | 0.0 |",  # (60 + 68) / 2
        "| individual | Duke | without | L3 | left | 2 | 100.0 | 90.0 | 0.0 |",  # (80 + 100) / 2
        "| individual | Duke | without | L3 | right | 2 | 50.0 | 10.0 | 50.0 |",  # one of two never entered bone
    ]
    assert "## Per pedicle" in results_markdown(summarize(rows), episodes=rows)
    assert "Per pedicle" not in results_markdown(summarize(rows))
