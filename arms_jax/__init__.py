"""arms_jax."""
