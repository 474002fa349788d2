"""The training config: typed schemas (registered with Hydra), protocol resolution, derived values.

- ``schema``: the dataclasses of ``conf/config.yaml`` (``train_schema``), every key documented.
- ``protocol``: ``typed`` (a saved config onto the schema) and ``resolve_protocol`` (method section 11).
- ``motion``: ``forward_steps``, the filter's per-region margins from the env section.
- ``renamed``: saved configs under the filter's earlier key names read under the current ones (``typed``).
- ``run_dir``: the resolvers that name a run folder (and a sweep job's, with a unique suffix).
- ``checks``: range checks of the values at start (``check_train_config``, ``check_range``, ``check_device``).
- ``episode_sets``: the validation and test episode sets (``episode_set``) and the rule that keeps them and
  the training seeds apart (``check_disjoint``).

Importing the package registers the schema and the resolvers (``schema.register_configs``).
"""

from psp.config.checks import check_device, check_range, check_train_config
from psp.config.episode_sets import EpisodeSet, check_disjoint, episode_set
from psp.config.motion import forward_steps
from psp.config.protocol import Protocol, resolve_protocol, typed
from psp.config.schema import (
    PROTOCOLS,
    AlgoConfig,
    CheckpointConfig,
    EncoderConfig,
    EvaluationConfig,
    GAEConfig,
    LoggerConfig,
    ModelConfig,
    PoseStatesConfig,
    PPOLossConfig,
    SafetyConfig,
    SafetyEncoderConfig,
    TrainConfig,
    register_configs,
)

__all__ = [
    "PROTOCOLS", "AlgoConfig", "CheckpointConfig", "EncoderConfig", "EpisodeSet", "EvaluationConfig", "GAEConfig",
    "LoggerConfig", "ModelConfig", "PPOLossConfig", "PoseStatesConfig", "Protocol", "SafetyConfig",
    "SafetyEncoderConfig", "TrainConfig", "check_device", "check_disjoint", "check_range", "check_train_config",
    "episode_set", "forward_steps", "register_configs", "resolve_protocol", "typed",
]
