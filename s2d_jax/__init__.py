"""s2d_jax: semantic-to-decision UAV vision-language navigation in JAX."""

__version__ = "0.1.0"
