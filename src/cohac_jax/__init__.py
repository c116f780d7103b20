"""cohac-jax: Contextual Hierarchical Actor-Critic (CoHAC) and its baselines, in JAX."""

__version__ = "0.1.0"
