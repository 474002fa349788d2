"""psp.config.schema: the training config composes, is typed, and names a bad key or type."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.errors import ConfigCompositionException

from psp.config import typed
from psp.models import make_agent
from tests.config.helpers import CONF, compose_train


def test_default_config_composes_and_is_typed():
    cfg = typed(compose_train("+experiment=individual", "human=Duke"))
    assert cfg.protocol == "individual" and cfg.human == "Duke"
    assert cfg.safety.num_heads == 5 and cfg.safety.filter_during_training is False
    assert cfg.env is not None and cfg.anatomy.humans
    # the individual recipe (experiments/individual_duke_cpu/README.md, "What we tried and what it taught")
    assert cfg.algo.gae.gamma == 0.995 and list(cfg.env.approach_shaping) == [0.2, 30.0]


def test_safety_encoder_keys_override_the_models_one_by_one():
    """safety.encoder is a node of nulls (each = model.encoder's value), so one key can be set on
    the command line; an old checkpoint's null node means model.encoder's CNN."""
    cfg = typed(compose_train("+experiment=smoke", "safety.encoder.channels=[32,64]"))
    agent = make_agent((32, 32, 16), cfg.model, cfg.safety)
    convs = [m for m in agent.ensemble.encoder.modules() if isinstance(m, torch.nn.Conv3d)]
    assert [c.out_channels for c in convs] == [32, 64]
    assert [c.kernel_size[0] for c in convs] == list(cfg.model.encoder.kernel_sizes)  # the rest: model.encoder's
    actor = [m for m in agent.actor.modules() if isinstance(m, torch.nn.Conv3d)]
    assert [c.out_channels for c in actor] == list(cfg.model.encoder.channels)
    cfg.safety.encoder = None
    plain = make_agent((32, 32, 16), cfg.model, cfg.safety)
    assert [m.out_channels for m in plain.ensemble.encoder.modules() if isinstance(m, torch.nn.Conv3d)] == \
        list(cfg.model.encoder.channels)


@pytest.mark.parametrize(
    ("override", "key"),
    [("algo.lrr=1", "lrr"), ("safety.num_head=3", "num_head"), ("model.encoder.chanels=[1]", "chanels"),
     ("safety.encoder.chanels=[1]", "chanels")],
)
def test_typo_fails_naming_the_key(override, key):
    with pytest.raises(ConfigCompositionException) as err:
        compose_train(override)
    assert key in str(err.value) or key in str(err.value.__cause__)


def test_wrong_type_fails_naming_the_key():
    with pytest.raises(ConfigCompositionException) as err:
        compose_train("algo.total_frames=many")
    text = f"{err.value} {err.value.__cause__}"
    assert "algo.total_frames" in text and "many" in text


def test_run_folder_pattern():
    from hydra.core.global_hydra import GlobalHydra

    with initialize_config_dir(config_dir=CONF, version_base="1.3"):
        cfg = compose("config", overrides=["+experiment=crossval", "holdout=Fats", "seed=3"], return_hydra_config=True)
        run_dir = cfg.hydra.run.dir
    GlobalHydra.instance().clear()
    name = Path(run_dir).name
    protocol, human, seed, stamp = name.split("__")
    assert (protocol, human, seed) == ("crossval", "Fats", "3") and len(stamp) == len("20250101-120000-a1b2")
