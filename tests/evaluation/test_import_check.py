"""The gate before training on imported anatomy (psp.evaluation.import_check), on synthetic anatomy.

Duke L3 at 1 mm, both sides, a short horizon-200 rollout of 4 episodes per pedicle: the GS
follower reaches 96-98 % of the GS there (docs/real_anatomy.md, "The import gate").
"""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from psp.anatomy.library import build_instances
from psp.evaluation.import_check import ImportCheckError, check_instances, require_import_check

EPISODES = 4
ENV = {"observation": False}


@pytest.fixture(scope="module")
def duke_l3():
    return build_instances(["Duke"], ["L3"], spacing=1.0)


@pytest.fixture(scope="module")
def passing(duke_l3):
    return check_instances(duke_l3, ENV, episodes=EPISODES, seed=0)


def test_gs_follower_passes_on_synthetic_pedicles(passing):
    assert passing.passed and not passing.failures
    assert [p.name for p in passing.pedicles] == ["Duke/L3/left", "Duke/L3/right"]
    for p in passing.pedicles:
        assert p.episodes == EPISODES
        assert 95.0 <= p.penetration_gs_pct <= 100.5 and p.safe_pct == 100.0
        assert p.min_gs_pct <= p.penetration_gs_pct and p.reasons == []
    assert "2/2 pedicles reach >= 95 % of the GS" in passing.summary_line()
    data = json.loads(passing.to_json())
    assert data["passed"] is True and len(data["pedicles"]) == 2


def test_a_pedicle_below_the_threshold_fails_with_its_numbers(duke_l3, passing):
    # the follower's share is about 97 %: a 99.9 % gate fails both sides, each with the mean shortfall
    strict = check_instances(duke_l3, ENV, episodes=EPISODES, seed=0, threshold_pct=99.9)
    assert not strict.passed and len(strict.failures) == 2
    for p, ok in zip(strict.failures, passing.pedicles, strict=True):
        assert p.penetration_gs_pct == pytest.approx(ok.penetration_gs_pct)  # same episodes, same numbers
        assert any("mm short of the GS on average" in r for r in p.reasons)
    assert "failing: Duke/L3/left" in strict.summary_line()
    assert "| NO |" in strict.markdown()


def test_a_gs_too_long_to_reach_and_a_short_gs_are_reported(duke_l3):
    # doubling one pedicle's ideal penetration halves the follower's share: episodes "stopped short";
    # the other GS is then under 0.7 x the median (the mean of the two: 1.5 x its own): a short GS
    left, right = duke_l3
    longer = dataclasses.replace(left.gs, ideal_penetration_mm=2 * left.gs.ideal_penetration_mm)
    far = dataclasses.replace(left, gs=longer)
    report = check_instances([far, right], ENV, episodes=EPISODES, seed=0, min_gs_share=0.7)
    bad = {p.side: p for p in report.failures}
    assert set(bad) == {"left", "right"}
    assert bad["left"].penetration_gs_pct < 50.0
    assert any(f"{EPISODES}/{EPISODES} episodes under 50 % of the GS" in r for r in bad["left"].reasons)
    assert bad["right"].penetration_gs_pct >= 95.0  # followed well, but its GS is short
    assert any("the GS is" in r and "fits no converging path" in r for r in bad["right"].reasons)


def test_require_import_check_skips_synthetic_and_refuses_bad_input(duke_l3):
    assert require_import_check({"humans": ["Duke"], "levels": ["L3"], "spacing": 1.0}) is None
    assert require_import_check({"source": "synthetic", "humans": ["Duke"]}) is None
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        check_instances(duke_l3, ENV, episodes=0)
    with pytest.raises(ValueError, match="threshold_pct must be in"):
        check_instances(duke_l3, ENV, threshold_pct=120)
    assert issubclass(ImportCheckError, ValueError)


# --- the real example and its variants ($PSP_EXAMPLE_DATA; docs/real_anatomy.md, "The import gate")

def _gate(seg, levels, episodes=6):
    from psp.evaluation.import_check import check_anatomy

    node = {"_target_": "psp.anatomy.library.imported_instances", "source": "nifti", "humans": ["patient"],
            "path": str(seg), "label_map": "totalsegmentator_v1", "levels": levels, "spacing": 1.0,
            "cache": False}
    return check_anatomy(node, ENV, episodes=episodes, seed=0)


@pytest.mark.data
def test_stripped_reoriented_l3_passes_the_gate(example_data, tmp_path):
    """Vertebra labels only, no CT, PIR voxel order: the same GS as the source and >= 95 % of it."""
    from tests.anatomy import variants as V

    lab, aff = V.crop_levels(*V.source(example_data), ["L3"])
    lab, aff = V.reorient(V.strip(lab), aff, (1, 2, 0), (0, 1))
    report = _gate(V.save(lab, aff, tmp_path / "l3_pir.nii.gz"), ["L3"])
    assert report.passed, report.summary_line()
    ideal = {p.side: p.ideal_penetration_mm for p in report.pedicles}
    assert ideal["left"] == pytest.approx(62.5, abs=1.0) and ideal["right"] == pytest.approx(60.8, abs=1.0)


@pytest.mark.data
def test_anisotropic_l5_short_gs_is_caught(example_data, tmp_path):
    """1 x 1 x 2 mm voxels, PIR, vertebra labels only: L5's widest cylinder (PW 8.0 mm, d 5.6 mm) is
    a straight axis, the converging path fits only d <= 5.0 mm, so the planned GS is 27-33 mm
    (55 / 52 mm on the 3 mm source): the follower reaches 95 % of it and the gate still fails it."""
    from tests.anatomy import variants as V

    lab, aff = V.crop_levels(*V.source(example_data), ["L5"])
    lab, aff = V.resample_labels(V.strip(lab), aff, (1.0, 1.0, 2.0))
    lab, aff = V.reorient(lab, aff, (1, 2, 0), (0, 1))
    gated = _gate(V.save(lab, aff, tmp_path / "l5.nii.gz"), ["L5"], episodes=4)
    assert not gated.passed and len(gated.failures) == 2
    for p in gated.failures:
        assert p.ideal_penetration_mm < 35.0 and p.penetration_gs_pct > 90.0  # followed, but a short GS
        assert any("fits no converging path" in r for r in p.reasons)



@pytest.mark.data
def test_vertebra_cut_by_the_image_border_is_left_out_with_the_reason(example_data, tmp_path):
    from tests.anatomy import variants as V

    lab, aff = V.source(example_data)
    z = np.nonzero((lab == V.V1["L1"]).any((0, 1)))[0]
    lab = lab[:, :, : (z.min() + z.max()) // 2 + 1]  # the image ends half-way up L1
    lab, aff = V.crop_levels(lab, aff, ["L1", "L2"])
    with pytest.warns(UserWarning, match="L1 .*touches the image border"):
        report = _gate(V.save(lab, aff, tmp_path / "cut.nii.gz"), ["L1", "L2"], episodes=4)
    assert [p.level for p in report.pedicles] == ["L2", "L2"] and report.passed
    assert len(report.excluded) == 1 and "field of view" in report.excluded[0]
    assert "left out by the import" in report.markdown()
