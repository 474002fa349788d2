"""CNN encoders, actor, critic, safety ensemble and safety filter (method section 9)."""

from psp.models.actor_critic import FEATURES_KEY, NUM_ACTIONS, ActorCritic, make_actor_critic
from psp.models.encoder import GridEncoder, mlp
from psp.models.factory import Agent, make_agent
from psp.models.safety import (
    BACKWARD_ACTION,
    MARGIN_MODES,
    SOURCES,
    EnsembleLinear,
    FilterSettings,
    OracleSafety,
    PooledSafety,
    SafetyEnsemble,
    SafetyFilter,
    bootstrap_weights,
    make_safety_module,
)

__all__ = [
    "BACKWARD_ACTION",
    "MARGIN_MODES",
    "NUM_ACTIONS",
    "FEATURES_KEY",
    "SOURCES",
    "ActorCritic",
    "Agent",
    "EnsembleLinear",
    "FilterSettings",
    "GridEncoder",
    "OracleSafety",
    "PooledSafety",
    "SafetyEnsemble",
    "SafetyFilter",
    "bootstrap_weights",
    "make_actor_critic",
    "make_agent",
    "make_safety_module",
    "mlp",
]
