"""ADAPT model modules, one file per architectural concept."""
from adapt_jax.model.adapt import ADAPT, ModelConfig, ModelOutput

__all__ = ["ADAPT", "ModelConfig", "ModelOutput"]
