"""Training throughput benchmark: ``python -m psp.bench train [--presets cpu paper | --full] [--json]``.

By default the presets that fit the machine: ``cpu`` on a CPU, ``cpu`` and ``paper`` on a GPU whose free memory
holds the paper preset. ``--presets`` names them (the paper preset on a CPU only when asked); ``--full`` runs every
preset that fits and says which it leaves out. Each preset's memory (``psp.bench.memory.train_bytes``) is checked
against the free memory before anything runs: a preset asked for that does not fit is refused in one line.
The header prints first and each row as its preset finishes.

End-to-end frames per second of the training loop (``psp.training.trainer``) (collect with the Collector over the
batched env, then PPO epochs + the safety ensemble's pass) for each env/model preset pair,
after one warm-up batch. Rows: preset, device, frames_per_s, collect_s, update_s (wall
seconds per batch), frames_per_cpu_s, collect_cpu_s, update_cpu_s (the same in this process's
CPU time: what an otherwise idle core gives on a shared machine), frames_per_batch, num_envs,
batches, mem_estimate_gb (the estimate checked first) and peak_rss_gb (this process's peak resident memory after
the preset: the measured figure beside the estimate; it only grows, so a later preset's is an upper bound).
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

import torch

CONF = Path(__file__).resolve().parents[2] / "conf"
PRESETS = ("cpu", "paper")  # env + model preset pairs (conf/env/<name>.yaml, conf/model/<name>.yaml)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def preset_config(preset: str, device: str, overrides: Sequence[str] = ()):
    """The typed training config of the bench: the individual protocol on Duke with the ``preset`` env + model."""
    from hydra import compose, initialize_config_dir

    from psp.config import typed

    with initialize_config_dir(config_dir=str(CONF), version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=individual", "human=Duke", f"env={preset}",
                                           f"model={preset}", f"device={device}", "logger.mode=disabled",
                                           "logger.progress_bar=false", *overrides])
    return typed(cfg)


def bench_train(preset: str, device: str = "cpu", batches: int = 3, overrides: Sequence[str] = (),
                num_threads: int = 1) -> dict:
    """Time ``batches`` training iterations of the ``preset`` env + model (after one warm-up)."""
    from torchrl.collectors import Collector

    from psp.bench.memory import peak_rss_bytes, train_bytes
    from psp.training.process import setup_process
    from psp.training.trainer import Trainer

    cfg = preset_config(preset, device, overrides)
    setup_process(num_threads)
    with tempfile.TemporaryDirectory() as tmp:
        trainer = Trainer(cfg, Path(tmp))
        dev = trainer.device
        collector = Collector(trainer.env, trainer.agent.policy(False), frames_per_batch=int(cfg.algo.frames_per_batch),
                              total_frames=-1, device=dev, auto_register_policy_transforms=False)
        it = iter(collector)
        trainer.update(next(it))  # warm-up: allocator, kernels, caches
        collect, update, collect_cpu, update_cpu = [], [], [], []
        for _ in range(batches):
            _sync(dev)
            t0, c0 = time.perf_counter(), time.process_time()
            data = next(it)
            _sync(dev)
            t1, c1 = time.perf_counter(), time.process_time()
            trainer.update(data)
            _sync(dev)
            t2, c2 = time.perf_counter(), time.process_time()
            collect.append(t1 - t0)
            update.append(t2 - t1)
            collect_cpu.append(c1 - c0)
            update_cpu.append(c2 - c1)
        collector.shutdown()
        frames = int(cfg.algo.frames_per_batch)
        c, u = sum(collect) / batches, sum(update) / batches
        cc, uc = sum(collect_cpu) / batches, sum(update_cpu) / batches
        return {
            "preset": preset,
            "device": str(dev) if dev.type == "cpu" else torch.cuda.get_device_name(dev),
            "frames_per_s": frames / (c + u),
            "collect_s": c,
            "update_s": u,
            "frames_per_cpu_s": frames / max(cc + uc, 1e-9),
            "collect_cpu_s": cc,
            "update_cpu_s": uc,
            "frames_per_batch": frames,
            "num_envs": int(trainer.env.batch_size[0]),
            "batches": batches,
            "mem_estimate_gb": train_bytes(cfg)["total"] / 1e9,
            "peak_rss_gb": peak_rss_bytes() / 1e9,
        }


HEADER = (f"{'preset':8} {'device':24} {'frames/s':>9} {'collect s':>10} {'update s':>9} {'frames/cpu-s':>12} "
          f"{'collect cpu-s':>13} {'update cpu-s':>12} {'batch':>6} {'envs':>5} {'est. GB':>8} {'peak GB':>8}")


def row_line(r: dict) -> str:
    return (f"{r['preset']:8} {r['device']:24} {r['frames_per_s']:9.0f} {r['collect_s']:10.2f} {r['update_s']:9.2f} "
            f"{r['frames_per_cpu_s']:12.0f} {r['collect_cpu_s']:13.2f} {r['update_cpu_s']:12.2f} "
            f"{r['frames_per_batch']:6d} {r['num_envs']:5d} {r['mem_estimate_gb']:8.1f} {r['peak_rss_gb']:8.1f}")


def plan(presets: Sequence[str] | None, full: bool, device: str, overrides: Sequence[str]) -> tuple[list, list]:
    """(presets to run, one-line notes): the asked ones, or those that fit (default: cpu, plus paper on a GPU;
    ``full``: every preset). A preset asked for by name that does not fit raises ``MemoryError`` with the line."""
    from psp.bench.memory import available_bytes, train_bytes

    free = available_bytes(torch.device(device))
    asked = list(presets) if presets else list(PRESETS if full or device.startswith("cuda") else ("cpu",))
    run, notes = [], []
    for pr in asked:
        need = train_bytes(preset_config(pr, device, overrides))["total"]
        if need <= free:
            run.append(pr)
            continue
        fix = "lower algo.frames_per_batch and algo.minibatch_size"
        line = (f"preset {pr} needs about {need / 1e9:.0f} GB ({device}; psp.bench.memory), {free / 1e9:.0f} GB are "
                f"free: {f'run it on a GPU, or {fix}' if device == 'cpu' else fix}")
        if presets:
            raise MemoryError(line)
        notes.append(f"left out: {line}")
    return run, notes


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m psp.bench train", description=__doc__.splitlines()[0])
    p.add_argument("--presets", nargs="+", default=None, choices=PRESETS,
                   help="env/model presets (default: those that fit: cpu, plus paper on a GPU)")
    p.add_argument("--full", action="store_true", help="every preset that fits this machine's free memory")
    p.add_argument("--device", default=None, help="torch device (default: cuda when available, else cpu)")
    p.add_argument("--batches", type=int, default=3, help="timed batches per preset (after one warm-up)")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    p.add_argument("--json", action="store_true", help="print the rows as a JSON list instead of the table")
    p.add_argument("overrides", nargs="*", help="extra config overrides, e.g. algo.frames_per_batch=2048")
    args = p.parse_args(argv)
    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    try:
        presets, notes = plan(args.presets, args.full, device, args.overrides)
    except MemoryError as err:
        print(f"psp.bench train: {err}", file=sys.stderr)
        return 2
    for note in notes:
        print(note, file=sys.stderr, flush=True)
    if not args.json:
        print(HEADER, flush=True)
    rows = []
    for pr in presets:
        rows.append(bench_train(pr, device, args.batches, args.overrides, args.threads))
        if not args.json:
            print(row_line(rows[-1]), flush=True)
    if args.json:
        print(json.dumps(rows, indent=1))
    return 0
