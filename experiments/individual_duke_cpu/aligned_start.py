"""Diagnostic: the individual protocol on Duke with every start on the GS axis, aligned with it.

The SPEC's start pose (tip above the GS entry's dorsal projection, axis tilted from straight
anterior) needs ~30 mm of lateral translation and 20-33 degrees of medial rotation in air
before any forward motion reaches cancellous bone; this run removes that approach to show what
the learner does once the approach is feasible. Same config as the main run otherwise.

    python experiments/individual_duke_cpu/aligned_start.py <run folder> [overrides...]

Writes the usual run folder (eval.json on aligned starts) plus eval_default_start.json
(the same checkpoint on the SPEC's start distribution).
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from hydra import compose, initialize_config_dir  # noqa: E402

import psp.train as T  # noqa: E402
from psp import runs  # noqa: E402
from tests.test_train import _aligned_start_env  # noqa: E402


def main(run_dir: Path, overrides: list[str]) -> None:
    with initialize_config_dir(config_dir=str(ROOT / "conf"), version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=individual", "human=Duke", *overrides])
    cfg = T.prepare_run(cfg, run_dir)
    runs.setup_process(cfg.num_threads)
    plain = T.make_env
    T.make_env = _aligned_start_env(plain)
    trainer = T.Trainer(cfg, run_dir)
    result = trainer.run()
    T.make_env = plain
    env = plain(cfg, T.build_instances(cfg.anatomy, trainer.protocol.eval_humans),
                num_envs=int(cfg.evaluation.num_envs), seed=int(cfg.seed) + 12345, augment=False)
    gs = trainer._gs_table(env.instances)
    default = {"without_filter": T.evaluate(env, trainer.agent.policy(False), int(cfg.evaluation.episodes), True, gs),
               "with_filter": T.evaluate(env, trainer.agent.policy(True), int(cfg.evaluation.episodes), True, gs)}
    runs.atomic_write_json(run_dir / "eval_default_start.json", default)
    print({"aligned": {k: result[k] for k in ("without_filter", "with_filter")}, "default_start": default})


if __name__ == "__main__":
    main(Path(sys.argv[1]), sys.argv[2:])
