"""s2d_jax.data"""
