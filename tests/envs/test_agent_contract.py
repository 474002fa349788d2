"""The env meets the agent's contract: psp.models' actor-critic, safety ensemble and filter run in a
Collector over a DrillEnv, and the PPO and safety losses take the collected batch."""

import torch
from omegaconf import OmegaConf
from torchrl.collectors import Collector

from psp.config import TrainConfig
from psp.envs import make_env
from psp.models import make_agent
from psp.objectives import SafetyEnsembleLoss, make_ppo_loss
from psp.sim.config import MOTION_SCALE
from tests.envs.anatomy import tilted_pedicle


def test_agent_collector_and_losses_on_the_env():
    cfg = OmegaConf.structured(TrainConfig)
    cfg.safety.margin_mode = "true_region"  # the ablation's filter reads the root's "tip_region"
    env = make_env({"obs_shape": [16, 16, 8], "obs_cell": 6.0, "horizon": 4, "num_envs": 2}, tilted_pedicle(),
                   seed=0, augment=True)
    grid = tuple(env.observation_spec["observation"].shape[-3:])
    agent = make_agent(grid, cfg.model, cfg.safety, margin_by_region=[row[0] for row in MOTION_SCALE])
    collector = Collector(env, agent.policy(True), frames_per_batch=8, total_frames=8,
                          auto_register_policy_transforms=False)
    data = next(iter(collector))
    collector.shutdown()
    assert data.batch_size == (2, 4) and data["filter_intervened"].shape == (2, 4)
    loss, gae = make_ppo_loss(agent.actor, agent.critic, agent.value, **OmegaConf.to_container(cfg.algo.loss),
                              **OmegaConf.to_container(cfg.algo.gae))
    with torch.no_grad():
        gae(data)
    out = loss(data.reshape(-1))
    assert torch.isfinite(out["loss_objective"]) and torch.isfinite(out["loss_critic"])
    # the safety loss regresses the root's safe_distance [B, 1] from the root's observation
    safety = SafetyEnsembleLoss(agent.ensemble)(data.reshape(-1))
    assert torch.isfinite(safety["loss_safety"]) and safety["mean_mm"].shape == (8,)
