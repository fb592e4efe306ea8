"""mmpo_jax: MMPO, MMPO+Ent, f-PPO, TRPO and PPO in JAX on vectorised MJX tasks.

Equation, table and figure numbers refer to the thesis "Minimax and entropic proximal policy
optimization" (see SPEC.md conventions copied into the module docstrings).
"""

__version__ = "0.1.0"
