"""Re-evaluate the aligned-start run's last checkpoint with the forward-step filter margin.

    python experiments/individual_duke_cpu/reevaluate_aligned.py runs/<aligned run folder> [lambda ...]

Writes eval_forward_step.json in the run folder: without the filter and with the
forward-step margin at each lambda, on aligned starts, 200 episodes each (same seeds).
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from omegaconf import OmegaConf  # noqa: E402
from tensordict.nn import TensorDictSequential  # noqa: E402

import psp.train as T  # noqa: E402
from psp import runs  # noqa: E402
from psp.models import SafetyFilter  # noqa: E402
from tests.test_train import _aligned_start_env  # noqa: E402


def main(run_dir: Path, lmbdas: list[float]) -> None:
    cfg = T.typed(OmegaConf.load(run_dir / "config.yaml"))
    runs.setup_process(cfg.num_threads)
    plain = T.make_env
    T.make_env = _aligned_start_env(plain)
    trainer = T.Trainer(cfg, run_dir)
    trainer.load(runs.checkpoint_path(run_dir, "last"))
    env = T.make_env(cfg, trainer.instances, num_envs=int(cfg.evaluation.num_envs), seed=int(cfg.seed) + 12345)
    gs = trainer._gs_table(env.instances)
    n, seed = int(cfg.evaluation.episodes), int(cfg.seed) + 12345
    out = {"without_filter": T.evaluate(env, trainer.agent.policy(False), n, True, gs, seed=seed)}
    for lmbda in lmbdas:
        filt = SafetyFilter(lmbda=lmbda, margin_by_region=T.forward_steps(cfg))
        pol = TensorDictSequential(trainer.agent.actor, trainer.agent.safety, filt)
        out[f"with_filter_forward_step_lambda_{lmbda:g}"] = T.evaluate(env, pol, n, True, gs, seed=seed)
        print(lmbda, out[f"with_filter_forward_step_lambda_{lmbda:g}"], flush=True)
    runs.atomic_write_json(run_dir / "eval_forward_step.json", out)
    print(out)


if __name__ == "__main__":
    main(Path(sys.argv[1]), [float(v) for v in sys.argv[2:]] or [1.0])
