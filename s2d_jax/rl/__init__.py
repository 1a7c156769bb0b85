"""s2d_jax.rl"""
