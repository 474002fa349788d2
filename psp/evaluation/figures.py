"""Figures of an evaluation (matplotlib, Agg backend, PNG) and a PLY export of a trajectory.

- ``plot_trajectories``: tip paths and final drill axes over the anatomy, forward (coronal, x-z),
  side (sagittal, y-z) and top (axial, x-y) views through the GS entry (paper Figure 3).
- ``plot_grades``: the breach grades of every summary row as stacked bars, labelled in words.
- ``safe_distance_map``: the ensemble's predicted safe distance (and the simulator's true l_safe)
  for drill tips on a plane through the pedicle, drill along the GS, with the vertebra outline
  (paper Figure 4c).
- ``plot_tradeoff``: penetration against safe rate, one point per filter lambda.
- ``export_trajectory_mesh``: PLY meshes (open3d, imported lazily) of the anatomy's surfaces, the
  GS drill, the final drill and the tip path of one trajectory.

Every file is written atomically (temp file in the target folder + os.replace). Learning curves (paper
Figure 4a, b) are ``psp.training.curves``.
"""

from __future__ import annotations

import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch

from psp.core.labels import CANCELLOUS, CORTICAL, LABEL_COLORS, LABEL_NAMES, NOGO
from psp.evaluation.metrics import GRADES
from psp.evaluation.tables import lambda_label
from psp.training.curves import pyplot as _plt
from psp.training.curves import save_figure

_VIEWS = {  # name: (axis held fixed, (horizontal axis, vertical axis))
    "forward (x-z)": (1, (0, 2)),
    "side (y-z)": (0, (1, 2)),
    "top (x-y)": (2, (0, 1)),
}
_AXIS = "xyz"


def _label_rgb(plane: np.ndarray) -> np.ndarray:
    lut = np.array([LABEL_COLORS[k] for k in sorted(LABEL_COLORS)], dtype=np.float32)
    return lut[np.clip(plane, 0, len(lut) - 1)]


def _legend_handles():
    from matplotlib.patches import Patch

    return [Patch(color=LABEL_COLORS[k], label=LABEL_NAMES[k]) for k in sorted(LABEL_NAMES) if k]


# --- trajectories (Figure 3) ------------------------------------------------------------------


def anatomy_box(grid, gs_list: Sequence, margin_mm: float = 15.0, approach_mm: float = 40.0) -> np.ndarray:
    """float64[2, 3] world box (mm, lower and upper corner) that frames the anatomy of a trajectory figure.

    The box of the bone voxels (cortical and cancellous; the whole grid when it has none) joined with each
    GS's approach start (``approach_mm`` before the entry), entry and exit, widened by ``margin_mm`` on every
    side. It never depends on where a policy drove its drill, so a runaway drill cannot shrink the anatomy.
    """
    bone = (grid.labels == CORTICAL) | (grid.labels == CANCELLOUS)
    if bone.any():
        idx = [np.flatnonzero(bone.any(axis=tuple(b for b in range(3) if b != a))) for a in range(3)]
        lo = grid.index_to_world(np.array([i[0] for i in idx])) - 0.5 * grid.spacing
        hi = grid.index_to_world(np.array([i[-1] for i in idx])) + 0.5 * grid.spacing
    else:
        lo, hi = grid.lower_mm, grid.lower_mm + grid.extent_mm
    points = [lo, hi]
    for gs in gs_list:
        e, u = np.asarray(gs.entry, dtype=np.float64), np.asarray(gs.direction, dtype=np.float64)
        points += [e - approach_mm * u, e, np.asarray(gs.exit, dtype=np.float64)]
    pts = np.stack(points)
    return np.stack([pts.min(0) - margin_mm, pts.max(0) + margin_mm])


def plot_trajectories(traj, instances: Sequence, indices: Sequence[int] | None = None, path: str | Path = "traj.png",
                      title: str = "", max_episodes: int = 6, axis_length: float = 60.0,
                      margin_mm: float = 15.0) -> Path:
    """Tip paths over one vertebra in forward, side and top views, framed on the anatomy.

    Args:
        traj: ``psp.evaluation.rollout.Trajectories``.
        instances: the env's instances (``traj.instance`` indexes them).
        indices: episodes to draw; None = up to ``max_episodes`` on the vertebra with most episodes.
            Only episodes on the vertebra of the first drawn episode are drawn.
        path: PNG to write.
        axis_length: mm of the final drill axis drawn behind the tip.
        margin_mm: air around the anatomy's box (``anatomy_box``) in each view.
    The background of each view is the label slice through the GS entry of that episode's
    instance; green = safe episode, red = unsafe; the GS is the dashed black line, o = start. The axes
    show the anatomy whatever the policy did: paths are clipped at the frame, and a drill whose final tip
    lies outside it is marked by a triangle on the frame's edge (counted in the view's title).
    """
    plt = _plt()
    if indices is None:
        # the vertebra with the most episodes (both sides share its grid)
        grid_ids = [id(instances[int(i)].grid) for i in traj.instance]
        best = max(set(grid_ids), key=lambda g: (grid_ids.count(g), -grid_ids.index(g)))
        indices = [n for n, g in enumerate(grid_ids) if g == best][:max_episodes]
    indices = list(indices)
    if not indices:
        raise ValueError("plot_trajectories: no episode to draw")
    inst0 = instances[int(traj.instance[indices[0]])]
    grid = inst0.grid
    indices = [n for n in indices if instances[int(traj.instance[n])].grid is grid]
    drawn = list({id(i): i for i in (instances[int(traj.instance[n])] for n in indices)}.values())
    box = anatomy_box(grid, [i.gs for i in drawn], margin_mm)
    gs = inst0.gs
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2))
    lo, hi = grid.lower_mm, grid.lower_mm + grid.extent_mm
    for ax, (name, (fixed, (h, v))) in zip(axes, _VIEWS.items(), strict=True):
        idx = int(np.clip(grid.world_to_index(np.asarray(gs.entry))[fixed], 0, grid.shape[fixed] - 1))
        plane = np.take(grid.labels, idx, axis=fixed)  # dims (h, v) in axis order
        ax.imshow(_label_rgb(plane).transpose(1, 0, 2), origin="lower", extent=(lo[h], hi[h], lo[v], hi[v]),
                  interpolation="nearest")
        outside = 0
        for n in indices:
            p = traj.tip_path[n].numpy()
            colour = "limegreen" if bool(traj.safe[n]) else "red"
            ax.plot(p[:, h], p[:, v], "-", color=colour, lw=1.0, alpha=0.9)
            ax.plot(p[0, h], p[0, v], "o", color=colour, ms=3)
            tip, ex = traj.tip[n].numpy(), traj.rot[n, :, 0].numpy()
            back = tip - axis_length * ex
            ax.plot([tip[h], back[h]], [tip[v], back[v]], "-", color=colour, lw=2.5, alpha=0.5)
            at = np.array([tip[h], tip[v]])
            edge = np.clip(at, box[0, [h, v]], box[1, [h, v]])
            if not np.allclose(at, edge):  # the final tip left the frame: mark where it went out
                outside += 1
                ax.plot(*edge, marker="^", color=colour, ms=9, mec="black", clip_on=False, zorder=5)
        for inst in drawn:
            e, x, u = np.asarray(inst.gs.entry), np.asarray(inst.gs.exit), np.asarray(inst.gs.direction)
            a = e - 40.0 * u
            ax.plot([a[h], x[h]], [a[v], x[v]], "--", color="black", lw=1.2)
            ax.plot(e[h], e[v], "k+", ms=8)
        ax.set_xlim(box[0, h], box[1, h])
        ax.set_ylim(box[0, v], box[1, v])
        ax.set_xlabel(f"{_AXIS[h]} (mm)")
        ax.set_ylabel(f"{_AXIS[v]} (mm)")
        out_note = f"\n{outside} of {len(indices)} final tips outside the frame (triangles)" if outside else ""
        ax.set_title(f"{name}, slice {_AXIS[fixed]} = {grid.origin[fixed] + idx * grid.spacing:.0f} mm{out_note}",
                     fontsize=10)
        ax.set_aspect("equal")
    fig.legend(handles=_legend_handles(), loc="upper center", bbox_to_anchor=(0.5, 0.02),
               ncol=len(_legend_handles()), fontsize=8, frameon=False)
    fig.suptitle(title or f"{inst0.human} {inst0.level}: {len(indices)} trajectories (green safe, red unsafe, "
                          "dashed GS)")
    return save_figure(fig, path)


# --- breach grades --------------------------------------------------------------------------


GRADE_COLOURS = ("#2ca02c", "#bcbd22", "#ff7f0e", "#d62728", "#7f0000")  # A green ... E dark red


def row_label(r: Mapping) -> str:
    """A summary row in words: "<policy> on <human>, with filter, lambda = 1" or "..., without filter"."""
    filt = bool(int(r.get("filter") or 0))
    lm = lambda_label(r.get("lmbda"))
    which = (f"with filter, lambda = {lm}" if lm else "with filter") if filt else "without filter"
    return f"{r['policy']} on {r['human']}, {which}"


def plot_grades(rows: Sequence[Mapping], path: str | Path, title: str = "") -> Path:
    """Breach grades (Gertzbein-Robbins A..E, % of placed drills) of each summary row as stacked bars.

    Args:
        rows: summary rows (``results.csv``, ``psp.results.load_results``) with ``grade_<G>_pct``; a missing or
            NaN share counts as 0.
    Each bar is labelled in words (``row_label``); the legend sits beside the bars, never over them.
    """
    plt = _plt()
    fig, ax = plt.subplots(figsize=(8.5, 0.9 + 0.42 * len(rows)))
    labels = [row_label(r) for r in rows]
    left = np.zeros(len(rows))
    for g, colour in zip(GRADES, GRADE_COLOURS, strict=True):
        vals = np.array([float(r.get(f"grade_{g}_pct") or 0.0) for r in rows])
        vals = np.nan_to_num(vals, nan=0.0)
        ax.barh(range(len(rows)), vals, left=left, color=colour, label=f"grade {g}")
        left += vals
    ax.set_yticks(range(len(rows)), labels)
    ax.invert_yaxis()  # first row on top, as in the tables
    ax.set_xlim(0.0, 100.0)
    ax.set_xlabel("share of placed drills (%)")
    ax.legend(loc="center left", bbox_to_anchor=(1.01, 0.5), fontsize=8, frameon=False, title="breach grade")
    ax.set_title(title or "breach grades (A: no breach ... E: 6 mm or more)")
    return save_figure(fig, path)


# --- trade-off ------------------------------------------------------------------------------


def plot_tradeoff(summary: Sequence[Mapping], path: str | Path, title: str = "") -> Path:
    """Penetration (mm) against safe rate (%), one point per filter lambda (labelled), per human;
    the unfiltered policy as a cross."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    by_human: dict[str, list[Mapping]] = {}
    for r in summary:
        if r["role"] in ("with_filter", "sweep"):
            by_human.setdefault(str(r["human"]), []).append(r)
    for _k, (human, rows) in enumerate(sorted(by_human.items())):
        rows = sorted(rows, key=lambda r: float(r["lmbda"]))
        x = [float(r["penetration_mm"]) for r in rows]
        y = [float(r["safe_rate_pct"]) for r in rows]
        line, = ax.plot(x, y, "o-", label=f"{human} (filter)")
        for r, xi, yi in zip(rows, x, y, strict=True):
            ax.annotate(f"λ={float(r['lmbda']):g}", (xi, yi), textcoords="offset points", xytext=(4, 4), fontsize=7)
        for r in summary:
            if r["role"] == "without_filter" and str(r["human"]) == human:
                ax.plot(float(r["penetration_mm"]), float(r["safe_rate_pct"]), "x", ms=9, color=line.get_color(),
                        label=f"{human} (no filter)")
    ax.set_xlabel("final penetration (mm)")
    ax.set_ylabel("safe rate (%)")
    ax.set_ylim(-3, 103)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(title or "filter lambda: safety against penetration")
    return save_figure(fig, path)


# --- safe-distance map (Figure 4c) ----------------------------------------------------------


def pedicle_plane(gs, lateral_mm: float = 25.0, back_mm: float = 30.0, depth_mm: float | None = None,
                  step_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Points of the plane through the GS axis spanned by u = GS direction and w = the unit
    vector perpendicular to u in the axial plane (w = u x e_z, normalised).

    Returns (points float64[A, Bw, 3] world mm, a float64[A] mm along u from the GS entry,
    b float64[Bw] mm along w, (u, w) float64[2, 3]). ``depth_mm`` None = 10 mm past the GS exit.
    """
    if depth_mm is None:
        depth_mm = float(np.linalg.norm(np.asarray(gs.exit) - np.asarray(gs.entry))) + 10.0
    u = np.asarray(gs.direction, dtype=np.float64)
    u = u / np.linalg.norm(u)
    w = np.cross(u, np.array([0.0, 0.0, 1.0]))
    w = w / max(np.linalg.norm(w), 1e-9)
    a = np.arange(-back_mm, depth_mm + 1e-9, step_mm)
    b = np.arange(-lateral_mm, lateral_mm + 1e-9, step_mm)
    pts = np.asarray(gs.entry)[None, None, :] + a[:, None, None] * u + b[None, :, None] * w
    return pts, a, b, np.stack([u, w])


@torch.no_grad()
def safe_distance_map(agent, env_cfg: Mapping | None, instances: Sequence, index: int = 0,
                      path: str | Path = "safe_distance.png", step_mm: float = 1.5, lmbda: float | None = None,
                      chunk: int = 256, device: str = "cpu") -> Path:
    """Predicted and true safe distance for tips on the pedicle plane of ``instances[index]``.

    Every plane point becomes one drill (tip there, e_x = GS direction) through the env's reset
    with given poses (batched, ``chunk`` drills at a time); the observation goes through the
    safety ensemble. Panels: the simulator's l_safe, the ensemble mean, and mean - lambda * std
    (lambda = the filter's). Contours: bone (white) and no-go (blue) on the plane.
    """
    from psp.core.frames import frame_from_direction
    from psp.envs import make_env

    plt = _plt()
    inst = instances[index]
    pts, a, b, (u, w) = pedicle_plane(inst.gs, step_mm=step_mm)
    flat = torch.as_tensor(pts.reshape(-1, 3), dtype=torch.float32)
    P = flat.shape[0]
    lmbda = float(agent.filter.lmbda if lmbda is None else lmbda)
    n = min(chunk, P)
    env = make_env(env_cfg, [inst], num_envs=n, seed=0, device=device, augment=False, privileged=True,
                   observation=True)
    rot = frame_from_direction(torch.as_tensor(u, dtype=torch.float32)[None].expand(n, 3)).contiguous()
    true, mean, std = [], [], []
    for s in range(0, P, n):
        tip = flat[s:s + n]
        k = tip.shape[0]
        if k < n:
            tip = torch.cat([tip, tip[-1:].expand(n - k, 3)])
        td = env.reset(tip=tip.to(device), rot=rot.to(device), instance=torch.zeros(n, dtype=torch.long))
        td = agent.safety(td)
        true.append(td.get("safe_distance").reshape(n)[:k].cpu())
        mean.append(td.get("safety_mean").reshape(n)[:k].cpu())
        std.append(td.get("safety_std").reshape(n)[:k].cpu())
    env.close()
    shape = pts.shape[:2]
    true_m = torch.cat(true).reshape(shape).numpy()
    mean_m = torch.cat(mean).reshape(shape).numpy()
    low_m = mean_m - lmbda * torch.cat(std).reshape(shape).numpy()
    labels = inst.grid.label_at(pts)
    bone = ((labels == CORTICAL) | (labels == CANCELLOUS)).astype(float)
    nogo = (labels == NOGO).astype(float)
    vmax = float(max(true_m.max(), mean_m.max(), 1.0))
    fig, axes = plt.subplots(1, 3, figsize=(15, 4.8))
    ext = (b[0], b[-1], a[0], a[-1])
    panels = [("simulator l_safe (mm)", true_m), ("ensemble mean m (mm)", mean_m),
              (f"m - {lmbda:g} s (mm), filter acts where < margin", low_m)]
    for ax, (name, img) in zip(axes, panels, strict=True):
        im = ax.imshow(img, origin="lower", extent=ext, cmap="viridis", vmin=min(0.0, float(img.min())), vmax=vmax,
                       aspect="equal")
        ax.contour(b, a, bone, levels=[0.5], colors="white", linewidths=1.0)
        if nogo.any():
            ax.contour(b, a, nogo, levels=[0.5], colors="deepskyblue", linewidths=1.0)
        ax.plot([0, 0], [0, float(np.dot(np.asarray(inst.gs.exit) - np.asarray(inst.gs.entry), u))], "r--", lw=1)
        ax.set_xlabel("lateral offset w (mm)")
        ax.set_ylabel("depth along the GS from its entry (mm)")
        ax.set_title(name)
        fig.colorbar(im, ax=ax, shrink=0.8)
    fig.suptitle(f"{inst.name}: safe distance for a drill along the GS, tip on the pedicle plane "
                 "(white bone, blue no-go, red GS)")
    return save_figure(fig, path)


# --- mesh export ----------------------------------------------------------------------------


def _cylinder_mesh(o3d, tip: np.ndarray, direction: np.ndarray, radius: float, length: float):
    """open3d cylinder from ``tip`` back along ``-direction`` over ``length`` mm."""
    cyl = o3d.geometry.TriangleMesh.create_cylinder(radius=radius, height=length, resolution=32)
    z = np.array([0.0, 0.0, 1.0])
    u = direction / np.linalg.norm(direction)
    v = np.cross(z, u)
    c = float(np.dot(z, u))
    if np.linalg.norm(v) < 1e-9:
        rot = np.eye(3) if c > 0 else np.diag([1.0, -1.0, -1.0])
    else:
        k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
        rot = np.eye(3) + k + k @ k * (1.0 / (1.0 + c))  # Rodrigues: rotates +z onto u
    cyl.rotate(rot, center=np.zeros(3))
    cyl.translate(tip - 0.5 * length * u)
    cyl.compute_vertex_normals()
    return cyl


def _write_ply(o3d, geometry, path: Path, lines: bool = False) -> Path:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".ply")
    os.close(fd)
    ok = o3d.io.write_line_set(tmp, geometry) if lines else o3d.io.write_triangle_mesh(tmp, geometry)
    if not ok:
        os.unlink(tmp)
        raise OSError(f"open3d could not write {path}")
    os.chmod(tmp, 0o644)
    os.replace(tmp, path)
    return path


def export_trajectory_mesh(traj, instances: Sequence, episode: int, out_dir: str | Path,
                           step_mm: float = 1.0, drill_length: float = 80.0) -> list[Path]:
    """PLY files of one trajectory inside its anatomy: ``bone``, ``nogo`` and ``preserve``
    surfaces (``psp.anatomy.preview.label_surface``), ``gs`` (the GS drill), ``drill`` (the final
    drill, ``drill_length`` mm behind the tip) and ``path`` (the tip path as a line set)."""
    import open3d as o3d

    from psp.anatomy.preview import gs_cylinder, label_surface
    from psp.core.labels import PRESERVE

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    inst = instances[int(traj.instance[episode])]
    stem = f"{inst.human}_{inst.level}_{inst.side}_ep{episode}"
    written = []
    for name, labs in (("bone", (CORTICAL, CANCELLOUS)), ("nogo", (NOGO,)), ("preserve", (PRESERVE,))):
        mesh = label_surface(inst.grid, labs, step_mm)
        if mesh is None:
            continue
        mesh.paint_uniform_color(list(LABEL_COLORS[labs[0]]))
        written.append(_write_ply(o3d, mesh, out / f"{stem}_{name}.ply"))
    g = gs_cylinder(inst)
    g.paint_uniform_color([0.1, 0.8, 0.2])
    written.append(_write_ply(o3d, g, out / f"{stem}_gs.ply"))
    tip = traj.tip[episode].double().numpy()
    ex = traj.rot[episode, :, 0].double().numpy()
    drill = _cylinder_mesh(o3d, tip, ex, 0.5 * float(traj.diameter[episode]), drill_length)
    drill.paint_uniform_color([0.2, 0.9, 0.2] if bool(traj.safe[episode]) else [0.95, 0.1, 0.1])
    written.append(_write_ply(o3d, drill, out / f"{stem}_drill.ply"))
    p = traj.tip_path[episode].double().numpy()
    ls = o3d.geometry.LineSet(o3d.utility.Vector3dVector(p),
                              o3d.utility.Vector2iVector(np.stack([np.arange(len(p) - 1), np.arange(1, len(p))], 1)))
    ls.paint_uniform_color([1.0, 0.8, 0.0])
    written.append(_write_ply(o3d, ls, out / f"{stem}_path.ply", lines=True))
    return written


# --- one call for an evaluation -------------------------------------------------------------


def evaluation_figures(result, out_dir: str | Path, episodes: int = 6) -> dict[str, Path]:
    """Trajectory figures of the first human (one per policy variant, sweeps left out) and the
    trade-off plot when there is more than one filter lambda."""
    out = Path(out_dir)
    paths: dict[str, Path] = {}
    first_human = None
    for (policy, human, filt, lmbda), (traj, instances) in result.trajectories.items():
        first_human = first_human or human
        if human != first_human:
            continue
        roles = {r["role"] for r in result.summary if r["policy"] == policy and r["human"] == human
                 and r["filter"] == filt and (r["lmbda"] == lmbda or (math.isnan(float(r["lmbda"]))
                                                                     and math.isnan(float(lmbda))))}
        if roles == {"sweep"}:
            continue
        tag = f"{policy}_{'filter' if filt else 'nofilter'}"
        paths[f"trajectories_{tag}"] = plot_trajectories(
            traj, instances, path=out / f"trajectories_{human}_{tag}.png", max_episodes=episodes,
            title=f"{policy} {'with' if filt else 'without'} filter on {human}")
    if len([r for r in result.summary if r["role"] in ("with_filter", "sweep")]) > 1:
        paths["tradeoff"] = plot_tradeoff(result.summary, out / "tradeoff.png")
    return paths
