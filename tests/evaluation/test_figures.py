"""psp.evaluation.figures: every figure is a real PNG; trajectory views frame the anatomy whatever the policy
did; labels read as words; the PLY export holds the trajectory."""

import dataclasses
import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch

from psp.core.grid import LabelGrid
from psp.core.labels import CANCELLOUS, CORTICAL
from psp.envs import DrillEnv
from psp.evaluation import figures
from psp.evaluation.figures import (
    anatomy_box,
    export_trajectory_mesh,
    pedicle_plane,
    plot_grades,
    plot_tradeoff,
    plot_trajectories,
    row_label,
    safe_distance_map,
)
from psp.evaluation.rollout import rollout
from psp.policies import make_policy
from tests.envs.anatomy import tilted_pedicle
from tests.evaluation.helpers import train_config
from tests.training.test_curves import capture_axes

PNG = b"\x89PNG\r\n\x1a\n"


@pytest.fixture(autouse=True, scope="module")
def one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="module")
def traj():
    inst = tilted_pedicle()
    env = DrillEnv(inst, num_envs=3, seed=0, horizon=60, observation=False)
    return rollout(env, make_policy("gs_follower", env), episodes=3, seed=0), inst


def test_trajectory_figure(traj, tmp_path):
    tr, inst = traj
    p = plot_trajectories(tr, inst, path=tmp_path / "t.png")
    assert p.read_bytes()[:8] == PNG and p.stat().st_size > 10_000


def _view(ax) -> dict:
    legend = ax.get_legend()
    return {"xlim": ax.get_xlim(), "ylim": ax.get_ylim(), "title": ax.get_title(),
            "yticks": [t.get_text() for t in ax.get_yticklabels()],
            "legend": [t.get_text() for t in legend.get_texts()] if legend else [],
            "legend_box": legend.get_window_extent() if legend else None, "box": ax.get_window_extent()}


@pytest.fixture
def drawn(monkeypatch):
    """The figures' axes (limits, titles, tick labels, legend texts and boxes) as save_figure receives them."""
    return capture_axes(monkeypatch, figures, _view)


def test_anatomy_box_is_bone_and_gs_plus_margin():
    labels = np.zeros((20, 20, 20), dtype=np.uint8)
    labels[5:10, 5:10, 5:10] = CORTICAL
    labels[6:9, 6:9, 6:9] = CANCELLOUS
    grid = LabelGrid(labels, spacing=1.0)  # voxel centres at integer mm: bone spans [4.5, 9.5] mm on each axis
    gs = SimpleNamespace(entry=np.array([7.0, 7.0, 7.0]), exit=np.array([7.0, 9.0, 7.0]),
                         direction=np.array([0.0, 1.0, 0.0]))
    box = anatomy_box(grid, [gs], margin_mm=15.0, approach_mm=40.0)
    # the approach start (7, 7 - 40, 7) widens y below the bone; every other side is the bone's face +- 15
    assert np.allclose(box, [[4.5 - 15, -33.0 - 15, 4.5 - 15], [9.5 + 15, 9.5 + 15, 9.5 + 15]])


def test_a_runaway_drill_keeps_the_anatomy_in_frame(traj, tmp_path, drawn):
    tr, inst = traj
    far = tr.tip_path.clone()
    far[0, -1] += torch.tensor([600.0, -600.0, 600.0])  # episode 0 ends 600 mm away on every axis
    runaway = dataclasses.replace(tr, tip_path=far, tip=far[:, -1].clone())
    p = plot_trajectories(runaway, inst, path=tmp_path / "t.png")
    assert p.read_bytes()[:8] == PNG
    box = anatomy_box(inst[0].grid, [inst[0].gs])
    views = drawn[0][:3]  # forward (x-z), side (y-z), top (x-y)
    for view, (h, v) in zip(views, [(0, 2), (1, 2), (0, 1)], strict=True):
        assert np.allclose(view["xlim"], box[:, h]) and np.allclose(view["ylim"], box[:, v])
        assert "1 of 3 final tips outside the frame" in view["title"]
    assert max(box[1] - box[0]) < 200.0  # the anatomy, not the 600 mm excursion, sets the scale


def test_grades_labels_read_as_words_and_the_legend_clears_the_bars(tmp_path, drawn):
    grades = {"grade_A_pct": 50.0, "grade_B_pct": 25.0, "grade_C_pct": 25.0, "grade_D_pct": 0.0,
              "grade_E_pct": float("nan")}
    rows = [{"policy": "ppo", "human": "Duke", "filter": 0, "lmbda": math.nan, **grades},
            {"policy": "ppo", "human": "Duke", "filter": 1, "lmbda": 1.0, **grades},
            {"policy": "gs_follower", "human": "Ella", "filter": 1, "lmbda": 0.5, **grades}]
    assert row_label(rows[0]) == "ppo on Duke, without filter"
    assert row_label(rows[1]) == "ppo on Duke, with filter, lambda = 1"
    assert plot_grades(rows, tmp_path / "g.png").read_bytes()[:8] == PNG
    (ax,) = drawn[0]
    assert ax["yticks"] == [row_label(r) for r in rows]  # first row on top
    assert ax["legend"] == ["grade A", "grade B", "grade C", "grade D", "grade E"]
    assert ax["legend_box"].x0 >= ax["box"].x1  # the legend sits right of the plotting area
    assert ax["xlim"] == (0.0, 100.0)


def test_tradeoff(tmp_path):
    rows = [{"role": "without_filter", "human": "Duke", "lmbda": float("nan"), "penetration_mm": 40.0,
             "safe_rate_pct": 80.0}] + [
        {"role": "sweep" if lm else "with_filter", "human": "Duke", "lmbda": lm, "penetration_mm": 40.0 - 5 * lm,
         "safe_rate_pct": 85.0 + 5 * lm} for lm in (0.0, 1.0, 2.0)]
    assert plot_tradeoff(rows, tmp_path / "x.png").read_bytes()[:8] == PNG


def test_pedicle_plane_spans_the_gs():
    gs = tilted_pedicle()[0].gs
    pts, a, b, (u, w) = pedicle_plane(gs, lateral_mm=5.0, back_mm=2.0, step_mm=1.0)
    # depth: 2 mm behind the entry to 10 mm past the exit (GS length 40 mm) -> 53 rows; 11 columns
    assert pts.shape == (53, 11, 3) and a[0] == -2.0 and b[0] == -5.0
    assert abs(np.dot(u, w)) < 1e-12 and abs(w[2]) < 1e-12  # w is horizontal and normal to the GS
    assert np.allclose(pts[2, 5], gs.entry)  # a = 0, b = 0 is the GS entry


def test_safe_distance_map(tmp_path):
    from psp.models import make_agent

    cfg = train_config()
    agent = make_agent(list(cfg.env.obs_shape), cfg.model, cfg.safety)
    p = safe_distance_map(agent, {"obs_shape": [16, 16, 8], "obs_cell": 8.0}, tilted_pedicle(), 0,
                          tmp_path / "s.png", step_mm=3.0, chunk=64)
    assert p.read_bytes()[:8] == PNG


def test_mesh_export(traj, tmp_path):
    import open3d as o3d

    tr, inst = traj
    files = export_trajectory_mesh(tr, inst, 0, tmp_path, step_mm=2.0)
    names = sorted(f.name.split("_ep0_")[1] for f in files)
    assert names == ["bone.ply", "drill.ply", "gs.ply", "nogo.ply", "path.ply", "preserve.ply"]
    ls = o3d.io.read_line_set(str(next(f for f in files if f.name.endswith("path.ply"))))
    assert np.allclose(np.asarray(ls.points), tr.tip_path[0].numpy(), atol=1e-4)  # the tip path itself
    drill = o3d.io.read_triangle_mesh(str(next(f for f in files if f.name.endswith("drill.ply"))))
    # the drill mesh ends at the tip: its vertex farthest along e_x lies in the tip's plane
    ex = tr.rot[0, :, 0].numpy()
    assert abs(np.asarray(drill.vertices) @ ex).max() > 0
    assert np.isclose((np.asarray(drill.vertices) @ ex).max(), tr.tip[0].numpy() @ ex, atol=1e-3)
