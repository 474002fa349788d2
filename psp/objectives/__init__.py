"""PPO and safety-ensemble objectives."""

from psp.objectives.ppo import PPO_LOSS_TERMS, make_ppo_loss
from psp.objectives.safety import WEIGHTS_KEY, SafetyEnsembleLoss

__all__ = ["PPO_LOSS_TERMS", "WEIGHTS_KEY", "SafetyEnsembleLoss", "make_ppo_loss"]
