"""make_ppo_loss: ClipPPOLoss + GAE on the psp actor-critic."""

import pytest
import torch
from tensordict import TensorDict

from psp.config import ModelConfig, SafetyConfig
from psp.models import make_agent
from psp.objectives import PPO_LOSS_TERMS, make_ppo_loss

GRID = (8, 8, 4)


def _agent(share=True):
    m = ModelConfig(share_encoder=share)
    m.encoder.channels, m.encoder.kernel_sizes, m.encoder.strides, m.encoder.paddings = [4], [4], [4], [0]
    m.encoder.feature_dim = 16
    return make_agent(GRID, m, SafetyConfig())


def _batch(agent, n_env=3, t=5, seed=0):
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 3, (n_env, t, *GRID), generator=g, dtype=torch.uint8)
    nxt = torch.randint(0, 3, (n_env, t, *GRID), generator=g, dtype=torch.uint8)
    td = TensorDict(observation=obs, batch_size=[n_env, t])
    with torch.no_grad():
        agent.actor(td)
    done = torch.zeros(n_env, t, 1, dtype=torch.bool)
    done[:, -1] = True
    td["next"] = TensorDict(observation=nxt, reward=torch.randn(n_env, t, 1, generator=g), done=done,
                            terminated=torch.zeros_like(done), truncated=done.clone(), batch_size=[n_env, t])
    return td


def test_gae_and_loss_terms():
    agent = _agent()
    loss, gae = make_ppo_loss(agent.actor, agent.critic, agent.value, gamma=0.9, lmbda=0.8)
    td = _batch(agent)
    with torch.no_grad():
        gae(td)
    assert td["advantage"].shape == (3, 5, 1) and td["value_target"].shape == (3, 5, 1)
    # value_target = advantage + V(s): GAE's definition
    assert torch.allclose(td["value_target"], td["advantage"] + td["state_value"], atol=1e-5)
    out = loss(td.reshape(-1).exclude("features", "next"))
    for k in (*PPO_LOSS_TERMS, "clip_fraction", "kl_approx", "explained_variance", "entropy"):
        assert k in out.keys(), k
    # first pass on fresh data: the ratio is 1, nothing is clipped
    assert out["clip_fraction"].item() == 0.0
    assert abs(out["kl_approx"].item()) < 1e-5


def test_shared_encoder_gets_actor_and_critic_gradients_and_updates_in_place():
    agent = _agent(share=True)
    loss, gae = make_ppo_loss(agent.actor, agent.critic, agent.value, entropy_coeff=0.0)
    td = _batch(agent)
    with torch.no_grad():
        gae(td)
    flat = td.reshape(-1).exclude("features", "next")
    enc = agent.actor.module[0].module[0].module.conv[0]
    out = loss(flat)
    out["loss_critic"].backward()
    g_critic = enc.weight.grad.clone()
    assert g_critic.abs().sum() > 0  # the critic loss reaches the shared encoder
    enc.weight.grad = None
    out = loss(flat)
    out["loss_objective"].backward()
    assert enc.weight.grad.abs().sum() > 0
    # optimising the loss's parameters moves the very modules the collector runs
    before = enc.weight.detach().clone()
    opt = torch.optim.SGD(loss.parameters(), lr=1.0)
    opt.zero_grad()
    out = loss(flat)
    sum(out[k] for k in PPO_LOSS_TERMS).backward()
    opt.step()
    assert not torch.equal(before, enc.weight.detach())


def test_loss_without_features_key_fails_loudly_if_actor_not_run_first():
    agent = _agent(share=True)
    td = _batch(agent).reshape(-1).exclude("features", "next")
    with pytest.raises(KeyError):  # the shared critic head never runs on stale or missing features
        agent.critic(td)
