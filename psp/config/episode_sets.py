"""The three disjoint episode sets: training starts, validation and test, fixed in the config before any run.

    val = episode_set(cfg, "validation")        # EpisodeSet("validation", seed=100000000, episodes=400)
    check_disjoint(cfg)                         # ValueError naming the keys where two sets would share episodes
    set_name(cfg, seed, episodes)               # "validation" | "test" | "custom": the set an evaluation drew from
    resolve(cfg, "test", episodes=50)           # what an evaluation runs: EpisodeSet("test", 200000000, 50)

What a set is. An evaluation of N episodes in batches of B drills re-seeds the env before batch k with
``chunk_seeds(S, ceil(N / B))[k]``, S its base seed (``psp.evaluation.rollout``). ``SeedSequence.spawn`` numbers
its children 0, 1, ..., so the first k seeds of ``chunk_seeds(S, n)`` are ``chunk_seeds(S, k)``; an evaluation
with N <= n episodes uses ceil(N / B) <= n chunks, so whatever its batch size its random streams are among the
first n chunk seeds of S. A set (``episodes.<name>``) is therefore its base seed S and its size n (``episodes``,
plus ``safe_rate_episodes`` for the test set): the streams ``chunk_seeds(S, n)``.

When two seeds give the same episodes. The env's ``torch.Generator`` on the CPU seeds its Mersenne Twister
with the seed's low 32 bits only (``manual_seed(s)`` and ``manual_seed(s + 2**32)`` draw the same numbers; on
CUDA all 64 bits count), so a stream is its seed's ``stream_key``: the seed mod 2^32.

The rule (``check_disjoint``, run at the start of every training):
- training: every generator seed of a run is ``seed`` plus an offset the trainer adds (the pose sampler's
  ``POSE_SEED_OFFSET``, 1,000 per batch on a resume from a checkpoint without its rollout), with ``seed`` in
  [0, 2^23) and at most ``MAX_TRAINING_BATCHES`` batches, so every offset < 2^23 and every training stream key
  lies in [0, ``TRAINING_SEED_LIMIT``) = [0, 2^24);
- no chunk seed has a stream key in that range: ``chunk_seeds`` sets bit 31 of a seed whose low 32 bits fall
  below 2^24 (about one seed in 256; the others are numpy's values unchanged);
- each set's base seed lies at or above ``TRAINING_SEED_LIMIT`` (no set is seeded like a training env), the
  base seeds differ, and no two of the sets' chunk seeds share a stream key: computed, not assumed, for the
  configured seeds and sizes (1,600 seeds with the defaults: a few milliseconds).

A set that guided a choice (lambda, margin, checkpoint, stopping point) is validation from then on; the test set
is evaluated once per final artefact (docs/evaluation.md, "Episode sets").
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
from omegaconf import OmegaConf

SET_NAMES: tuple[str, ...] = ("validation", "test")
CUSTOM = "custom"  # an evaluation whose seed is no set's (or that runs more episodes than its set holds)
STREAM_MOD = 2**32  # a CPU torch.Generator reads a seed's low 32 bits
TRAINING_SEED_LIMIT = 2**24  # every training generator seed lies in [0, this)
TRAINING_SEED_MAX = 2**23  # the training config's `seed` lies in [0, this); the trainer's offsets stay below it too
#: batches of one run (ceil(algo.total_frames / algo.frames_per_batch)): the resume offset, 1,000 per batch,
#: plus the pose sampler's offset stays below 2^23 (tests/config/test_episode_sets.py checks it)
MAX_TRAINING_BATCHES = 8000
_TOP_BIT = 1 << 31


@dataclass(frozen=True)
class EpisodeSet:
    """One episode set: its name, base seed and the episodes an evaluation of it runs.

    Attributes:
        name: "validation", "test" or "custom".
        seed: base seed S of ``chunk_seeds``.
        episodes: episodes per policy and human (``episodes.<name>.episodes``).
        safe_rate_episodes: further episodes from the same seed for the safe rate (test set; 0 otherwise).
    """

    name: str
    seed: int
    episodes: int
    safe_rate_episodes: int = 0

    @property
    def size(self) -> int:
        """n: the most episodes an evaluation of the set may run (its streams are ``chunk_seeds(seed, n)``)."""
        return self.episodes + self.safe_rate_episodes


def stream_key(seed: int) -> int:
    """The part of a generator seed the env's random stream depends on: its low 32 bits."""
    return int(seed) % STREAM_MOD


@lru_cache(maxsize=64)
def _chunk_seeds(seed: int, chunks: int) -> tuple[int, ...]:
    out = []
    for child in np.random.SeedSequence(int(seed)).spawn(int(chunks)):
        s = int(child.generate_state(1, np.uint64)[0] >> np.uint64(1))  # 63 bits
        out.append(s | _TOP_BIT if stream_key(s) < TRAINING_SEED_LIMIT else s)  # never a training stream
    return tuple(out)


def chunk_seeds(seed: int, chunks: int) -> list[int]:
    """``chunks`` independent 63-bit env seeds derived from ``seed`` (numpy ``SeedSequence.spawn``), none of
    whose low 32 bits lie in the training range [0, ``TRAINING_SEED_LIMIT``); a prefix of any longer list."""
    return list(_chunk_seeds(int(seed), int(chunks)))


def _sets_node(cfg: Any):
    """The ``episodes`` section of a training config; the schema's defaults for None or a config without one
    (a run folder from before the section)."""
    from psp.config.schema import EpisodesConfig

    node = cfg.get("episodes") if cfg is not None else None
    return node if node is not None else OmegaConf.structured(EpisodesConfig)


def episode_set(cfg: Any, name: str) -> EpisodeSet:
    """The set ``name`` ("validation" or "test") of a training config (``cfg`` None: the defaults)."""
    if name not in SET_NAMES:
        raise ValueError(f"episode_set={name!r} is not an episode set: use episode_set=validation or episode_set=test")
    node = _sets_node(cfg)[name]
    return EpisodeSet(name, int(node.seed), int(node.episodes), int(node.get("safe_rate_episodes", 0) or 0))


def set_name(cfg: Any, seed: int, episodes: int) -> str:
    """The set an evaluation of ``episodes`` episodes from base seed ``seed`` drew from: the set with that base
    seed when the episodes fit in it, else "custom"."""
    for name in SET_NAMES:
        s = episode_set(cfg, name)
        if int(seed) == s.seed and int(episodes) <= s.size:
            return name
    return CUSTOM


def resolve(cfg: Any, name: str | None = None, seed: int | None = None, episodes: int | None = None) -> EpisodeSet:
    """The episodes an evaluation runs, as an ``EpisodeSet`` named after the set they are of.

    ``name`` ("validation" | "test"): that set of ``cfg`` (a training config; None: the defaults), its first
    ``episodes`` (default: the set's ``episodes``; at most its size); a ``seed`` with it is refused (the set
    fixes it). No ``name``: ``seed`` (default: the validation set's) and ``episodes`` (default: the validation
    set's), named by ``set_name`` ("custom" for a seed that is no set's). A ``ValueError`` names the key.
    """
    if name is not None:
        s = episode_set(cfg, name)
        if seed is not None:
            raise ValueError(f"episode_set={name} fixes the seed (episodes.{name}.seed={s.seed}): drop seed={seed}, "
                             "or drop episode_set for a custom evaluation")
        n = s.episodes if episodes is None else int(episodes)
        if n > s.size:
            raise ValueError(f"episodes={n} is more than the {name} set holds ({s.size}: episodes.{name}): "
                             f"use episodes<={s.size}")
        return EpisodeSet(name, s.seed, n)
    val = episode_set(cfg, "validation")
    seed = val.seed if seed is None else int(seed)
    n = val.episodes if episodes is None else int(episodes)
    return EpisodeSet(set_name(cfg, seed, n), seed, n)


def _whole(key: str, value: Any, low: int, high: int | None = None) -> None:
    """A ``ValueError`` naming ``key`` unless ``value`` is a whole number in [low, high) (no upper bound for None)."""
    allowed = f"{low} <= {key} < {high}" if high is not None else f"{key} >= {low}"
    ok = isinstance(value, int) and not isinstance(value, bool) and value >= low and (high is None or value < high)
    if not ok:
        raise ValueError(f"{key}={value!r} is out of range: allowed {allowed}, a whole number")


def _training_batches(cfg: Any) -> int:
    algo = cfg.get("algo")
    if algo is None:
        return 0
    return -(-int(algo.total_frames) // max(1, int(algo.frames_per_batch)))


def check_disjoint(cfg: Any) -> None:
    """Refuse a training config whose training seeds, validation and test episodes could share episodes (the
    rule of the module docstring): a one-line ``ValueError`` naming the keys."""
    _whole("seed", cfg.seed, 0, TRAINING_SEED_MAX)
    batches = _training_batches(cfg)
    if batches > MAX_TRAINING_BATCHES:
        raise ValueError(f"algo.total_frames={cfg.algo.total_frames} in batches of algo.frames_per_batch="
                         f"{cfg.algo.frames_per_batch} is {batches} batches: at most {MAX_TRAINING_BATCHES}, so "
                         "that the training seeds stay below the episode sets' (use larger batches)")
    sets = [episode_set(cfg, name) for name in SET_NAMES]
    for s in sets:
        _whole(f"episodes.{s.name}.seed", s.seed, TRAINING_SEED_LIMIT)
        _whole(f"episodes.{s.name}.episodes", s.episodes, 1)
        if s.name == "test":
            _whole("episodes.test.safe_rate_episodes", s.safe_rate_episodes, 0)
    val, test = sets
    if val.seed == test.seed:
        raise ValueError(f"episodes.validation.seed={val.seed} and episodes.test.seed={test.seed} are the same seed: "
                         "the sets would be the same episodes; choose another episodes.test.seed")
    owner: dict[int, tuple[str, int]] = {}
    for s in sets:
        for k, seed in enumerate(chunk_seeds(s.seed, s.size)):
            key = stream_key(seed)
            if key in owner:
                other, j = owner[key]
                raise ValueError(f"episodes.{other}.seed={episode_set(cfg, other).seed} (chunk {j}) and episodes."
                                 f"{s.name}.seed={s.seed} (chunk {k}) give the same episodes: choose another "
                                 f"episodes.{s.name}.seed")
            owner[key] = (s.name, k)
