"""`algo=` names -> algorithm constructors. MMPO+Ent is `mmpo` with `beta` set."""

from __future__ import annotations

from mmpo_jax.algorithms import base, fppo, mmpo, ppo, trpo
from mmpo_jax.config import ALGOS, ConfigError
from mmpo_jax.networks import Networks

_MAKERS = {
    "mmpo": mmpo.make,
    "fppo": fppo.make,
    "trpo": trpo.make,
    "ppo": ppo.make,
    "ppo_kl": lambda static, nets: ppo.make(static, nets, adaptive_kl=True),
}
assert tuple(_MAKERS) == ALGOS


def get_algorithm(static, nets: Networks) -> base.Algorithm:
    """The `Algorithm(init, learner)` named by `static.algo`."""
    if static.algo not in _MAKERS:
        raise ConfigError(f"unknown algo {static.algo!r}; valid choices: {', '.join(ALGOS)}")
    return _MAKERS[static.algo](static, nets)
