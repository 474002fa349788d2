"""psp.evaluation.figures: every figure is a real PNG; the PLY export holds the trajectory."""

import numpy as np
import pytest
import torch

from psp.envs import DrillEnv
from psp.evaluation.figures import (
    export_trajectory_mesh,
    pedicle_plane,
    plot_learning_curves,
    plot_tradeoff,
    plot_trajectories,
    safe_distance_map,
)
from psp.evaluation.rollout import rollout
from psp.policies import make_policy
from tests.envs.anatomy import tilted_pedicle
from tests.evaluation.helpers import train_config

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


def test_curves_and_tradeoff(tmp_path):
    curves = {"individual:Duke": {"train/return": ([0, 10, 20], [0.0, 1.0, 2.0])},
              "individual:Ella": {"train/return": ([0, 10], [0.5, 0.7]), "train/safe_rate": ([0, 10], [1.0, 1.0])}}
    p = plot_learning_curves(curves, tmp_path / "c.png", metrics=["train/return", "train/safe_rate"])
    assert p.read_bytes()[:8] == PNG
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
