"""Simulator benchmark: ``python -m psp.bench sim [--quick | --full] [--json]``.

Default (a few minutes on 2 CPU cores): batches 1, 64 and 1024 (+ 4096 and 8192 on CUDA) with the observation
off and the CPU preset's. ``--full``: also batch 4096 and the paper preset's observation (the old full sweep);
``--quick``: batches 1 and 64 on Duke L3. The header prints first and each row as it finishes; a row whose
estimated memory (``row_bytes``) exceeds the free memory is refused in one line before anything runs.

Rows: the batched simulator at each batch size with the observation off, the CPU preset's and the paper preset's
(``--obs``; also
``cpu_counts`` / ``cpu_counts_dense``: the CPU preset plus the safety ensemble's counting view
at the actor's point stride / at every surface column), and the numpy reference
(one drill) in the same run, each batched row once per kernel (``--kernels``: the
fused C kernel and the torch one, side by side). Columns: impl, kernel, device, batch, obs,
steps_per_s (drill-steps per second of wall time; steps_per_cpu_s per second of the process's
CPU time), bytes_per_env (simulator state per drill, observation excluded: pose, scalars, the
bit-packed damage record, the episode's noisy surface points), plus obs_bytes (one
observation) and ms_per_step.

Workload: the synthetic humans at the CPU preset's 1 mm spacing (default Duke, all levels,
both sides: drill diameters 5.5 to 11.5 mm), every drill reset once, then steps with a
forward-biased random policy (forward with probability 1/2, else uniform over the 11 actions)
so that drills travel from the air through muscle into bone as in training; the first steps
(warm-up) are not timed. Torch runs single-threaded by default (the machine is shared;
``--threads`` to change).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from psp.sim import SimConfig, Simulator
from psp.sim.reference import ReferenceSim

CONF = Path(__file__).resolve().parents[2] / "conf" / "env"
OBS_PRESETS = ("off", "cpu", "paper")
#: the CPU preset plus a second, counting view over the actor's box for the safety ensemble
#: (docs/simulator.md "Fine view"), at the actor's point stride and at every column (4x the points)
FINE_VARIANTS = {
    "cpu_counts": dict(fine_obs_shape=(32, 32, 16), fine_obs_cell=4.0, fine_obs_center=(48.0, 0.0, 0.0),
                       fine_obs_counts=True),
}
FINE_VARIANTS["cpu_counts_dense"] = dict(FINE_VARIANTS["cpu_counts"], fine_surface_stride=1)


def preset_config(obs: str, **overrides) -> SimConfig:
    """SimConfig of conf/env/cpu.yaml with the observation of the named preset (or off)."""
    import yaml

    base = yaml.safe_load((CONF / "cpu.yaml").read_text())
    if obs == "paper":
        base.update(yaml.safe_load((CONF / "paper.yaml").read_text()))
    base.pop("_target_", None)
    base["observation"] = obs != "off"
    base.update(FINE_VARIANTS.get(obs, {}))
    base.update(overrides)
    return SimConfig(**base)


def policy(n: int, g: torch.Generator, device) -> torch.Tensor:
    """Forward with probability 1/2, else uniform over the 11 actions."""
    fwd = torch.rand(n, generator=g, device=device) < 0.5
    a = torch.randint(0, 11, (n,), generator=g, device=device)
    return torch.where(fwd, torch.zeros_like(a), a)


def bench_batched(instances, obs: str, batch: int, device: str, steps: int, warmup: int, kernel: str = "auto") -> dict:
    sim = Simulator(instances, preset_config(obs, horizon=10_000, kernel=kernel), device=device)
    g = torch.Generator(device=device).manual_seed(0)
    state, out = sim.initial_state(batch, g)
    for _ in range(warmup):
        state, out = sim.step(state, policy(batch, g, device), g)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        state, out = sim.step(state, policy(batch, g, device), g)
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    dt = (time.perf_counter() - t0) / steps
    cpu = (time.process_time() - c0) / steps
    obs_bytes = int(np.prod(sim.obs_shape)) if sim.obs_shape else 0
    return {"impl": "batched", "kernel": sim.kernel, "device": device, "batch": batch,
            "obs": obs, "steps_per_s": batch / dt,
            "bytes_per_env": sim.state_bytes_per_drill(), "obs_bytes": obs_bytes, "ms_per_step": dt * 1e3,
            "steps_per_cpu_s": batch / cpu if device == "cpu" else None}


def bench_reference(instances, obs: str, steps: int) -> dict:
    """One drill through the same forward-biased policy; l_safe marched, every voxel centre tested."""
    cfg = preset_config(obs, horizon=10_000)
    sim = Simulator(instances, cfg)
    ref = ReferenceSim(instances, cfg)
    g = torch.Generator().manual_seed(0)
    state, _ = sim.initial_state(1, g)
    surf = state.surface[0, : sim.world.view_points].double().numpy()  # the actor view's points
    d = ref.start(int(state.instance[0]), state.tip[0].double().numpy(), state.rot[0].double().numpy(),
                  scale=state.scale[0].double().numpy(), surface=surf[surf[:, 0] < 1e5])
    rng = np.random.default_rng(0)
    t0, c0 = time.perf_counter(), time.process_time()
    for _ in range(steps):
        a = 0 if rng.random() < 0.5 else int(rng.integers(0, 11))
        ref.step(d, a, rng.normal(size=5) + rng.uniform(-1, 1, 5))
        if obs != "off":
            ref.observe(d)
    dt = (time.perf_counter() - t0) / steps
    cpu = (time.process_time() - c0) / steps
    return {"impl": "reference", "kernel": "-", "device": "cpu", "batch": 1, "obs": obs, "steps_per_s": 1.0 / dt,
            "bytes_per_env": None, "obs_bytes": int(np.prod(cfg.obs_shape)) if obs != "off" else 0,
            "ms_per_step": dt * 1e3, "steps_per_cpu_s": 1.0 / cpu}


HEADER = (f"{'impl':10s} {'kernel':7s} {'device':7s} {'batch':>6s} {'obs':16s} {'steps/s':>11s} {'steps/cpu-s':>12s} "
          f"{'ms/step':>9s} {'bytes/env':>10s}")


def row_line(r: dict) -> str:
    b = "-" if r["bytes_per_env"] is None else f"{r['bytes_per_env']:,}"
    c = "-" if r.get("steps_per_cpu_s") is None else f"{r['steps_per_cpu_s']:,.0f}"
    return (f"{r['impl']:10s} {r['kernel']:7s} {r['device']:7s} {r['batch']:6d} {r['obs']:16s} "
            f"{r['steps_per_s']:11,.0f} {c:>12s} {r['ms_per_step']:9.1f} {b:>10s}")


#: per drill, beside the observation: pose, scalars, damage record and the episode's surface points (about 0.1 MB
#: at 1 mm, ``Simulator.state_bytes_per_drill``), with room for the step's temporaries
STATE_BYTES = 1e6


def row_bytes(obs: str, batch: int) -> float:
    """Estimated memory of one batched row: per drill ``STATE_BYTES`` plus its observation (uint8 cells) and the
    binning's int64 cell index per cell (9 bytes per cell; the fine view's cells included)."""
    cfg = preset_config(obs)
    cells = int(np.prod(cfg.obs_shape)) if cfg.observation else 0
    if cfg.observation and cfg.fine_obs_shape is not None:
        cells += int(np.prod(cfg.fine_obs_shape))
    return batch * (STATE_BYTES + 9.0 * cells)


def ratios(rows: list[dict], kernels: list[str]) -> list[str]:
    """The closing lines: each kernel against the reference, and native against torch, at batch 1024 with the CPU
    preset's observation, all measured in this run."""
    cpu = {(r["kernel"], r["batch"], r["obs"]): r["steps_per_s"] for r in rows if r["device"] == "cpu"}
    ref = cpu.get(("-", 1, "cpu")) or cpu.get(("-", 1, "off"))
    out = []
    for kern in kernels:
        best = cpu.get((kern, 1024, "cpu"))
        if ref and best:
            out.append(f"batch 1024, cpu preset, {kern} kernel: {best:,.0f} drill-steps/s = {best / ref:,.0f} x the "
                       "reference")
    nat, tor = cpu.get(("native", 1024, "cpu")), cpu.get(("torch", 1024, "cpu"))
    if nat and tor:
        out.append(f"native / torch kernel, batch 1024, cpu preset: {nat / tor:.2f} x")
    return out


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m psp.bench sim", description=__doc__.split("\n\n")[0])
    size = ap.add_mutually_exclusive_group()
    size.add_argument("--quick", action="store_true", help="batches 1 and 64, Duke L3 only, few steps")
    size.add_argument("--full", action="store_true", help="the full sweep: + batch 4096 and the paper observation")
    ap.add_argument("--json", action="store_true", help="print the rows as a JSON list instead of the table")
    ap.add_argument("--device", default="auto", help="cpu, cuda or auto (cpu, plus cuda when present)")
    ap.add_argument("--humans", nargs="+", default=["Duke"])
    ap.add_argument("--levels", nargs="+", default=None)
    ap.add_argument("--spacing", type=float, default=1.0, help="simulation grid spacing, mm")
    ap.add_argument("--batches", nargs="+", type=int, default=None)
    ap.add_argument("--obs", nargs="+", default=None, choices=[*OBS_PRESETS, *FINE_VARIANTS],
                    help="observation presets (default off cpu; --full adds paper); cpu_counts / cpu_counts_dense "
                         "add the ensemble's counting view (actor's stride / every column)")
    ap.add_argument("--steps", type=int, default=None, help="timed steps per row")
    ap.add_argument("--warmup", type=int, default=None, help="untimed steps first")
    ap.add_argument("--reference-steps", type=int, default=None)
    ap.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    ap.add_argument("--kernels", nargs="+", default=["native", "torch"], choices=["native", "torch"],
                    help="kernels to compare, cylinder pass and observation (SimConfig.kernel; "
                         "native runs on the CPU only)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    devices = ["cpu"] if args.device in ("auto", "cpu") else [args.device]
    if args.device == "auto" and torch.cuda.is_available():
        devices.append("cuda")
    obs_list = args.obs or (list(OBS_PRESETS) if args.full else ["off", "cpu"])

    def batches_of(dev: str) -> list[int]:
        if args.batches:
            return args.batches
        if args.quick:
            return [1, 64]
        return [1, 64, 1024] + ([4096] if args.full or dev == "cuda" else []) + ([8192] if dev == "cuda" else [])

    from psp.bench.memory import available_bytes

    for dev in devices:  # every row's memory, before anything runs
        free = available_bytes(torch.device(dev))
        need = max(row_bytes(o, b) for o in obs_list for b in batches_of(dev))
        if need > free:
            print(f"psp.bench sim: the largest row ({dev}) needs about {need / 1e9:.1f} GB, {free / 1e9:.1f} GB are "
                  "free: pass smaller --batches or fewer --obs", file=sys.stderr)
            return 2
    if not args.json:
        print(HEADER, flush=True)
    from psp.anatomy.library import build_instances

    levels = args.levels or (["L3"] if args.quick else ["L1", "L2", "L3", "L4", "L5"])
    instances = build_instances(args.humans, levels=levels, spacing=args.spacing)
    steps = args.steps or (3 if args.quick else 5)
    warmup = args.warmup if args.warmup is not None else (3 if args.quick else 15)
    rows = []

    def add(row: dict) -> None:
        rows.append(row)
        if not args.json:
            print(row_line(row), flush=True)

    for dev in devices:
        for obs in obs_list:
            for b in batches_of(dev):
                for kern in [k for k in args.kernels if dev == "cpu" or k == "torch"]:
                    add(bench_batched(instances, obs, b, dev, steps, warmup, kern))
    for obs in [o for o in obs_list if o in ("off", "cpu")]:  # the reference has the actor's view only
        add(bench_reference(instances, obs, args.reference_steps or (1 if args.quick else 3)))
    if args.json:
        print(json.dumps(rows, indent=1))
    else:
        print("\n".join(["", *ratios(rows, args.kernels),
                         "steps/s: wall clock; steps/cpu-s: per second of this process's CPU time (what an idle core "
                         "gives when the machine is shared)"]))
    return 0
