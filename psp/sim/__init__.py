"""Pure batched torch simulator. Imports neither torchrl, hydra, wandb nor open3d."""
