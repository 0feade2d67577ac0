"""The latent world model of Popov et al. 2024: encoder, history, posterior, prior, policy."""

from wmgen.model.world_model import LatentState, Rollout, WorldModel, WorldModelConfig

__all__ = ["LatentState", "Rollout", "WorldModel", "WorldModelConfig"]
