"""The training config: typed schemas (registered with Hydra), protocol resolution, derived values.

- ``schema``: the dataclasses of ``conf/config.yaml`` (``train_schema``), every key documented.
- ``protocol``: ``typed`` (a saved config onto the schema) and ``resolve_protocol`` (method section 11).
- ``motion``: ``forward_steps``, the filter's per-region margins from the env section.
- ``run_dir``: the resolvers that name a run folder (and a sweep job's, with a unique suffix).
- ``checks``: range checks of the values at start (``check_train_config``, ``check_range``, ``check_device``).

Importing the package registers the schema and the resolvers (``schema.register_configs``).
"""

from psp.config.checks import check_device, check_range, check_train_config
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
    "PROTOCOLS", "AlgoConfig", "CheckpointConfig", "EncoderConfig", "EvaluationConfig", "GAEConfig",
    "LoggerConfig", "ModelConfig", "PPOLossConfig", "PoseStatesConfig", "Protocol", "SafetyConfig",
    "SafetyEncoderConfig", "TrainConfig", "check_device", "check_range", "check_train_config", "forward_steps",
    "register_configs", "resolve_protocol", "typed",
]
