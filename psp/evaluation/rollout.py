"""N evaluation trajectories through the batched env, all drills at once (method section 10).

    env = make_env(env_cfg, instances, num_envs=200, seed=0)
    traj = rollout(env, policy, episodes=200, seed=1000)        # Trajectories, tensors [N, ...]

An episode is exactly ``horizon`` steps (the env truncates, nothing terminates), so a batch of B
drills is one loop over the horizon: no Python loop over environments. More episodes than the
env's batch run as consecutive batches ("chunks"); chunk k re-seeds the env with the k-th seed
spawned from ``seed`` (numpy SeedSequence; ``psp.config.episode_sets.chunk_seeds``, which keeps
every chunk seed off the training seeds), so the set of start poses, instances, surface noise
and motion noise depends only on (seed, episodes, batch size) and not on the policy: the
policies of one evaluation (without / with the filter, every lambda, scripted references) see the
same episodes. The simulator draws the same number of random values every step whatever the
actions, so even the motion noise of step t is shared. Which seeds belong to the validation and
test episodes, and why they never meet each other or training: ``psp.config.episode_sets``.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, fields

import torch
from tensordict.nn import TensorDictModuleBase
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psp.config.episode_sets import chunk_seeds

INTERVENED_KEY = "filter_intervened"


@dataclass
class Trajectories:
    """N finished episodes (tensors on CPU).

    Attributes:
        instance: int64[N] index into the env's instances.
        tip_path: float[N, T + 1, 3] tip positions (world mm) from the start pose to the final one.
        tip: float[N, 3] final tip, world mm.
        rot: float[N, 3, 3] final drill frame (columns e_x, e_y, e_z).
        diameter: float[N] drill diameter d, mm.
        gs_entry, gs_direction: float[N, 3] the episode's GS entry (mm) and unit direction.
        safe: bool[N] never unsafe (cost 0 at the start pose and after every step).
        cost: float[N] episode cost: sum over the episode of c_t (number of unsafe states).
        penetration: float[N] final penetration b_T, mm.
        damage: float[N] final damage m_T, mm.
        interventions: int64[N] steps at which the safety filter replaced the actor's action.
        steps: int64[N] steps taken (the horizon).
    """

    instance: torch.Tensor
    tip_path: torch.Tensor
    tip: torch.Tensor
    rot: torch.Tensor
    diameter: torch.Tensor
    gs_entry: torch.Tensor
    gs_direction: torch.Tensor
    safe: torch.Tensor
    cost: torch.Tensor
    penetration: torch.Tensor
    damage: torch.Tensor
    interventions: torch.Tensor
    steps: torch.Tensor

    def __len__(self) -> int:
        return int(self.instance.shape[0])

    @staticmethod
    def cat(parts: list[Trajectories]) -> Trajectories:
        return Trajectories(**{f.name: torch.cat([getattr(p, f.name) for p in parts]) for f in fields(Trajectories)})

    def __getitem__(self, index) -> Trajectories:
        return Trajectories(**{f.name: getattr(self, f.name)[index] for f in fields(self)})


@torch.no_grad()
def rollout(env, policy: TensorDictModuleBase, episodes: int, seed: int = 0, deterministic: bool = True,
            record_path: bool = True, seed_chunks: bool = True) -> Trajectories:
    """Run ``episodes`` episodes of ``policy`` in ``env`` (a ``psp.envs.DrillEnv``, privileged).

    Args:
        env: the batched env; its batch size B is the chunk size.
        policy: TensorDict module writing "action" (and "filter_intervened" when it has a filter).
        episodes: N, trajectories to return (the last chunk's surplus drills are dropped).
        seed: evaluation seed (see the module docstring).
        deterministic: actions in ``ExplorationType.DETERMINISTIC`` (argmax) mode, else sampled.
        record_path: keep every tip position (float[N, T + 1, 3]); else only start and end.
        seed_chunks: re-seed the env before each chunk (see the module docstring); False seeds it
            once with ``seed`` and lets the chunks follow each other in its random stream (episodes
            outside the validation and test sets: ``seed`` itself seeds the env).
    Returns:
        ``Trajectories`` of N episodes, in chunk order.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    if not getattr(env, "privileged", False):
        raise ValueError("the evaluation env must expose the true pose and GS: build it with privileged=True")
    B = int(env.batch_size[0])
    T = int(env.config.horizon)
    chunks = math.ceil(episodes / B)
    mode = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    parts = []
    with set_exploration_type(mode):
        if not seed_chunks:
            env.set_seed(int(seed))
        for k, s in enumerate(chunk_seeds(seed, chunks)):
            if seed_chunks:
                env.set_seed(s)
            td = env.reset()
            # tip positions stay on the env's device until the chunk ends: no host copy (sync) per step
            path = [td.get(("privileged", "tip")).clone()]
            unsafe = td.get("cost").reshape(B) > 0
            cost = td.get("cost").reshape(B).float().clone()
            interventions = torch.zeros(B, dtype=torch.int64, device=cost.device)
            for _ in range(T):
                td = policy(td)
                flag = td.get(INTERVENED_KEY, None)
                if flag is not None:
                    interventions += flag.reshape(B).long()
                td = env.step(td).get("next")
                c = td.get("cost").reshape(B).float()
                unsafe |= c > 0
                cost += c
                if record_path:
                    path.append(td.get(("privileged", "tip")).clone())
            if not record_path:
                path.append(td.get(("privileged", "tip")).clone())
            state = env.state
            take = min(B, episodes - k * B)
            part = Trajectories(
                instance=state.instance.cpu(),
                tip_path=torch.stack(path, 1).cpu(),
                tip=state.tip.cpu(),
                rot=state.rot.cpu(),
                diameter=state.diameter.cpu(),
                gs_entry=td.get(("privileged", "gs_entry")).cpu(),
                gs_direction=td.get(("privileged", "gs_direction")).cpu(),
                safe=(~unsafe).cpu(),
                cost=cost.cpu(),
                penetration=td.get("penetration_mm").reshape(B).float().cpu(),
                damage=td.get("damage_mm").reshape(B).float().cpu(),
                interventions=interventions.cpu(),
                steps=state.step.cpu(),
            )
            parts.append(part[:take])
    return Trajectories.cat(parts)


def lambda_sweep(env, agent, lambdas: Sequence[float], episodes: int, seed: int = 0,
                 **rollout_kw) -> Iterator[tuple[float, Trajectories]]:
    """Roll out ``agent`` (a ``psp.models.Agent``) with its filter at its own lambda, then at each
    of ``lambdas`` that differs from it, on the same episodes (``rollout``'s seeding): yields
    (lambda, Trajectories). Each other lambda's filter is a new one (``Agent.with_filter``): the
    agent's own filter is never changed."""
    own = float(agent.filter.lmbda)
    for lmbda in [own] + [float(x) for x in lambdas if float(x) != own]:
        variant = agent if lmbda == own else agent.with_filter(lmbda=lmbda)
        yield lmbda, rollout(env, variant.policy(True), episodes, seed=seed, **rollout_kw)
