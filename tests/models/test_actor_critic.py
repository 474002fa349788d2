"""Actor, critic and value network: keys, shapes, shared encoder."""

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from psp.config import ModelConfig, SafetyConfig
from psp.models import NUM_ACTIONS, make_agent

GRID = (32, 32, 16)


def _td(n=6, seed=0):
    g = torch.Generator().manual_seed(seed)
    return TensorDict(observation=torch.randint(0, 3, (n, *GRID), generator=g, dtype=torch.uint8), batch_size=[n])


def _cpu_model(**kw):
    m = ModelConfig(**kw)
    m.encoder.channels, m.encoder.kernel_sizes, m.encoder.strides, m.encoder.paddings = [8, 16], [4, 2], [4, 2], [0, 0]
    m.encoder.feature_dim = 32
    return m


def test_actor_outputs():
    agent = make_agent(GRID, _cpu_model(), SafetyConfig())
    td = agent.actor(_td())
    assert td["logits"].shape == (6, NUM_ACTIONS)
    assert td["action"].shape == (6,) and td["action"].dtype == torch.int64
    assert td["action"].min() >= 0 and td["action"].max() < NUM_ACTIONS
    logp = torch.log_softmax(td["logits"], -1).gather(-1, td["action"][:, None]).squeeze(-1)
    assert torch.allclose(td["action_log_prob"], logp, atol=1e-6)


def test_initial_policy_is_near_uniform():
    agent = make_agent(GRID, _cpu_model(), SafetyConfig())
    probs = torch.softmax(agent.actor(_td())["logits"], -1)
    # last layer gain 0.01 -> logits ~ 1e-2 -> probabilities within a few % of 1/11
    assert torch.allclose(probs, torch.full_like(probs, 1 / NUM_ACTIONS), atol=0.01)


def test_deterministic_mode_is_argmax():
    agent = make_agent(GRID, _cpu_model(), SafetyConfig())
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        td = agent.actor(_td())
    assert torch.equal(td["action"], td["logits"].argmax(-1))


def test_value_shapes_shared_and_unshared():
    for share in (True, False):
        agent = make_agent(GRID, _cpu_model(share_encoder=share), SafetyConfig())
        assert agent.value(_td())["state_value"].shape == (6, 1)
        actor_params = {id(p) for p in agent.actor.parameters()}
        value_params = {id(p) for p in agent.value.parameters()}
        assert bool(actor_params & value_params) == share


def test_shared_critic_reads_the_actor_pass_features():
    """With a shared encoder the loss-time critic is only a head on "features"; running the
    actor then the critic on one tensordict equals the stand-alone value network."""
    agent = make_agent(GRID, _cpu_model(share_encoder=True), SafetyConfig())
    td = _td()
    expected = agent.value(td.clone())["state_value"]
    td2 = td.clone()
    agent.actor.get_dist(td2)  # what ClipPPOLoss does first
    assert torch.allclose(agent.critic(td2)["state_value"], expected)


def test_action_prior_sets_initial_probabilities():
    prior = [5.0] + [1.0] * 10  # forward 5/15 = 1/3, every other action 1/15
    agent = make_agent(GRID, _cpu_model(action_prior=prior), SafetyConfig())
    probs = torch.softmax(agent.actor(_td())["logits"], -1)
    expected = torch.tensor(prior) / sum(prior)
    assert torch.allclose(probs, expected.expand_as(probs), atol=0.01)
    import pytest

    with pytest.raises(ValueError, match="action_prior needs 11 positive values"):
        make_agent(GRID, _cpu_model(action_prior=[1.0, 2.0]), SafetyConfig())
