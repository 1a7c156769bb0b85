"""s2d_jax.models"""
