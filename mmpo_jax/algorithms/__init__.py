"""Algorithm registry lives in mmpo_jax.algorithms.registry."""
