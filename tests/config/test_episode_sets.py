"""psp.config.episode_sets: the training seeds, the validation and the test episodes never share a random stream;
a config where they would is refused at start, naming the keys."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from omegaconf import OmegaConf

from psp.config import check_train_config, typed
from psp.config.episode_sets import (
    MAX_TRAINING_BATCHES,
    STREAM_MOD,
    TRAINING_SEED_LIMIT,
    TRAINING_SEED_MAX,
    EpisodeSet,
    check_disjoint,
    chunk_seeds,
    episode_set,
    resolve,
    set_name,
    stream_key,
)
from psp.training.checkpoints import POSE_SEED_OFFSET
from tests.config.helpers import compose_train

SMOKE = ("+experiment=smoke",)
#: the smoke experiment's sets are small; these give it conf/config.yaml's default sizes
DEFAULT_SIZES = ("episodes.validation.episodes=400", "episodes.test.episodes=200",
                 "episodes.test.safe_rate_episodes=1000")


def _streams(s: EpisodeSet, batch: int) -> set[int]:
    """The stream keys an evaluation of all of ``s`` in batches of ``batch`` drills re-seeds the env with."""
    return {stream_key(x) for x in chunk_seeds(s.seed, math.ceil(s.size / batch))}


def test_a_cpu_generator_reads_only_the_low_32_bits():
    # why disjointness is judged on seed mod 2^32: these two seeds give the same episodes on the CPU
    a, b = torch.Generator().manual_seed(5), torch.Generator().manual_seed(5 + STREAM_MOD)
    assert torch.equal(torch.rand(4, generator=a), torch.rand(4, generator=b))


def test_the_default_sets():
    cfg = typed(compose_train())  # conf/config.yaml without an experiment
    assert episode_set(cfg, "validation") == EpisodeSet("validation", 100_000_000, 400)
    assert episode_set(cfg, "test") == EpisodeSet("test", 200_000_000, 200, 1000)
    assert episode_set(cfg, "test").size == 1200
    check_disjoint(cfg)
    # a config without the section (a run folder from before it) gets the same sets
    assert episode_set(None, "test") == episode_set(cfg, "test")
    with pytest.raises(ValueError, match=r"^episode_set='train' is not an episode set: use episode_set=validation"):
        episode_set(cfg, "train")


def test_chunk_seeds_are_a_prefix_and_never_a_training_stream():
    long = chunk_seeds(1000, 300)
    assert chunk_seeds(1000, 7) == long[:7] and len(set(long)) == 300
    assert all(stream_key(s) >= TRAINING_SEED_LIMIT and s < 2**63 for s in long)
    # seed 1000's chunk 201 is one numpy puts in the training range: it is moved above 2^31 (bit 31 set)
    raw = int(np.random.SeedSequence(1000).spawn(202)[201].generate_state(1, np.uint64)[0] >> np.uint64(1))
    assert stream_key(raw) < TRAINING_SEED_LIMIT and long[201] == raw | 2**31
    assert long[0] == int(np.random.SeedSequence(1000).spawn(1)[0].generate_state(1, np.uint64)[0] >> np.uint64(1))


@settings(max_examples=40, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(val_seed=st.integers(TRAINING_SEED_LIMIT, 2**40), gap=st.integers(1, 2**40),
       val_n=st.integers(1, 200), test_n=st.integers(1, 100), extra=st.integers(0, 200),
       batch=st.integers(1, 64), train_seed=st.integers(0, TRAINING_SEED_MAX - 1),
       batches=st.integers(0, MAX_TRAINING_BATCHES))
def test_validation_test_and_training_streams_never_meet(val_seed, gap, val_n, test_n, extra, batch, train_seed,
                                                         batches):
    """Any two sets check_disjoint accepts: whatever the batch size, the env seeds of an evaluation of the
    validation set, of the test set and of the training run (seed + the trainer's offsets) are disjoint."""
    cfg = OmegaConf.create({  # the keys check_disjoint reads (composing the whole config costs 0.5 s)
        "seed": train_seed, "algo": {"total_frames": batches * 512, "frames_per_batch": 512},
        "episodes": {"validation": {"seed": val_seed, "episodes": val_n},
                     "test": {"seed": val_seed + gap, "episodes": test_n, "safe_rate_episodes": extra}}})
    check_disjoint(cfg)
    val, test = episode_set(cfg, "validation"), episode_set(cfg, "test")
    v, t = _streams(val, batch), _streams(test, batch)
    assert not v & t
    # the training env's and the pose sampler's seeds, with the resume re-seed, at the most batches allowed
    training = {stream_key(train_seed + off + 1000 * b) for off in (0, POSE_SEED_OFFSET) for b in (0, batches)}
    assert max(training) < TRAINING_SEED_LIMIT
    assert not (v | t) & training and min(v | t) >= TRAINING_SEED_LIMIT


def test_the_trainer_offsets_fit_below_the_limit():
    """The rule's premise: seed < 2^23 plus the trainer's largest offset (the pose sampler's, plus 1,000 per batch
    on a resume without the rollout state, psp.training.checkpoints) stays below 2^24."""
    assert TRAINING_SEED_MAX - 1 + POSE_SEED_OFFSET + 1000 * MAX_TRAINING_BATCHES < TRAINING_SEED_LIMIT


@pytest.mark.parametrize("overrides, message", [
    (("episodes.test.seed=100000000",), r"^episodes.validation.seed=100000000 and episodes.test.seed=100000000 are "
                                        r"the same seed: .* choose another episodes.test.seed$"),
    (("episodes.validation.seed=1000",), r"^episodes.validation.seed=1000 is out of range: allowed "
                                         r"episodes.validation.seed >= 16777216, a whole number$"),
    (("episodes.test.episodes=0",), r"^episodes.test.episodes=0 is out of range"),
    (("episodes.test.safe_rate_episodes=-1",), r"^episodes.test.safe_rate_episodes=-1 is out of range"),
    (("seed=8388608",), r"^seed=8388608 is out of range: allowed 0 <= seed < 8388608, a whole number$"),
    (("algo.total_frames=5000000", "algo.frames_per_batch=512"),
     r"^algo.total_frames=5000000 in batches of algo.frames_per_batch=512 is 9766 batches: at most 8000"),
    (("evaluation.episodes=401",), r"^evaluation.episodes=401 is more than the validation set holds "
                                   r"\(episodes.validation.episodes=400\)"),
])
def test_an_overlapping_or_bad_config_is_refused_with_the_key(overrides, message):
    cfg = typed(compose_train(*SMOKE, *DEFAULT_SIZES, *overrides))
    with pytest.raises(ValueError, match=message):
        check_train_config(cfg)


def test_sets_that_share_a_stream_are_refused_naming_both_keys():
    """Two base seeds whose first chunk seeds share their low 32 bits (found by a birthday search over
    300,000,000 + i): one episode of each is the same episode on the CPU, so the config is refused."""
    a, b = 300_026_429, 300_027_096
    assert stream_key(chunk_seeds(a, 1)[0]) == stream_key(chunk_seeds(b, 1)[0]) and a != b
    cfg = typed(compose_train(*SMOKE, f"episodes.validation.seed={a}", f"episodes.test.seed={b}"))
    with pytest.raises(ValueError, match=rf"^episodes.validation.seed={a} \(chunk 0\) and episodes.test.seed={b} "
                                         rf"\(chunk 0\) give the same episodes: choose another episodes.test.seed$"):
        check_disjoint(cfg)
    cfg.episodes.test.seed = b + 1
    check_disjoint(cfg)


def test_an_evaluation_is_named_after_the_set_it_draws_from():
    cfg = typed(compose_train(*SMOKE, *DEFAULT_SIZES))
    assert set_name(cfg, 200_000_000, 1200) == "test" and set_name(cfg, 200_000_000, 1201) == "custom"
    assert set_name(cfg, 100_000_000, 50) == "validation" and set_name(cfg, 1000, 50) == "custom"
    assert resolve(cfg) == EpisodeSet("validation", 100_000_000, 400)
    assert resolve(cfg, "test") == EpisodeSet("test", 200_000_000, 200)
    assert resolve(cfg, "test", episodes=1200) == EpisodeSet("test", 200_000_000, 1200)
    assert resolve(cfg, seed=7, episodes=5) == EpisodeSet("custom", 7, 5)
    with pytest.raises(ValueError, match=r"^episodes=1201 is more than the test set holds \(1200: episodes.test\)"):
        resolve(cfg, "test", episodes=1201)
    with pytest.raises(ValueError, match=r"^episode_set=test fixes the seed \(episodes.test.seed=200000000\): "
                                         r"drop seed=5"):
        resolve(cfg, "test", seed=5)
