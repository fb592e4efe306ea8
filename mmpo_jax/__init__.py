"""mmpo_jax: MMPO, MMPO+Ent, f-PPO, TRPO and PPO in JAX on vectorised MJX tasks.

Equation, table and figure numbers in the docstrings refer to the thesis "Minimax and entropic
proximal policy optimization".

`mmpo_jax.train_grid(algo, task, grid, seeds, **static)` trains a grid of hyperparameters x seeds
as one vmapped program and returns a `GridResult` (final state and parameters, per-iteration
metrics, final evaluation); see `mmpo_jax.api`.
"""

__version__ = "0.1.0"
__all__ = ["train_grid", "GridResult"]


def __getattr__(name: str):
    """`train_grid` and `GridResult` on first use, so `import mmpo_jax.config` stays light."""
    if name in __all__:
        from mmpo_jax import api

        return getattr(api, name)
    raise AttributeError(f"module 'mmpo_jax' has no attribute {name!r}")
