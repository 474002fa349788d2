"""The Duke episodes of ``psp.evaluate seed=S episodes=N``, stepped with a checkpoint's filtered
policy and every per-step key kept (for the diagnosis scripts next to this file).

psp.evaluation.rollout seeds the env with the first of ``chunk_seeds(seed, chunks)`` and resets
it; with one batch of N drills (psp.evaluate's default num_envs) this is the same episode set,
so episode i here is episode i of its episodes.csv.
"""
from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psp.evaluation.evaluator import LoadedAgent, build_human_instances, load_agent, make_eval_env
from psp.evaluation.rollout import chunk_seeds


def evaluate_episodes(checkpoint: str, episodes: int, seed: int, safety: dict | None = None,
                      human: str = "Duke") -> tuple[LoadedAgent, list, TensorDictBase]:
    """(the loaded agent, the human's instances, the rollout td [N, T] of actor -> ensemble -> filter)."""
    torch.set_num_threads(1)
    loaded = load_agent(checkpoint, safety=safety)
    instances = build_human_instances(loaded.config.anatomy, human)
    env = make_eval_env(loaded.config.env, instances, episodes, episodes, seed, "cpu", observation=True)
    env.set_seed(chunk_seeds(seed, 1)[0])
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        ro = env.rollout(int(env.config.horizon), loaded.agent.policy(with_filter=True), break_when_any_done=False,
                         tensordict=env.reset(), auto_reset=False)
    return loaded, instances, ro


def unsafe_per_episode(ro: TensorDictBase) -> torch.Tensor:
    """bool[N]: the episode was ever unsafe, its start pose included (as psp.evaluation.rollout counts)."""
    return (ro["next", "cost"][..., 0].amax(1) > 0) | (ro["cost"][:, 0, 0] > 0)


def first_unsafe_steps(ro: TensorDictBase) -> list[tuple[int, int | None]]:
    """(episode, t) of each unsafe episode's first unsafe step; t None where only the start pose was unsafe."""
    cost = ro["next", "cost"][..., 0]
    return [(i, int(torch.nonzero(cost[i] > 0)[0]) if (cost[i] > 0).any() else None)
            for i in torch.nonzero(unsafe_per_episode(ro)).flatten().tolist()]
