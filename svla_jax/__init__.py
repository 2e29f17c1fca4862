"""svla-jax: SemanticVLA in JAX/Flax."""
__version__ = "0.1.0"
