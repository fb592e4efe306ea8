"""matmul_precision: every float32 matrix product of the training, evaluation and baseline programs
(physics, networks, losses) at HIGHEST under "highest", JAX's DEFAULT otherwise; on a CPU the two
train alike; the default leaves the checkpoint identity of earlier runs as it was."""

import re

import jax
import numpy as np
import pytest

from mmpo_jax import config, envs
from mmpo_jax.config import ConfigError
from mmpo_jax.evaluate import make_evaluate, make_random_baseline
from mmpo_jax.train import make_trainer

from tests import toy

DOT = re.compile(r"dot_general .*precision = \[(\w+), (\w+)\]")


def _precisions(lowered) -> set[str]:
    found = {p for pair in DOT.findall(lowered.as_text()) for p in pair}
    assert found, "no dot_general in the program"
    return found


@pytest.mark.parametrize("choice,expected", [("default", {"DEFAULT"}), ("highest", {"HIGHEST"})])
def test_every_matrix_product_of_the_programs_takes_the_choice(choice, expected):
    static = toy.toy_static("mmpo", matmul_precision=choice)
    t = make_trainer(static)
    hp = config.default_hparams("mmpo")
    key = jax.random.key(0)
    assert _precisions(jax.jit(lambda k: t.run(t.init(hp, k), hp, 1)).lower(key)) == expected
    state = jax.eval_shape(t.init, hp, key)
    evaluate = make_evaluate(static, t.env, t.nets)
    assert _precisions(jax.jit(evaluate).lower(state, key)) == expected


@pytest.mark.slow
def test_the_physics_and_the_random_baseline_take_the_choice():
    """MJX's own matrix products (Hopper: mass matrix, constraint Jacobians) under the wrapper, and
    the random-action baseline's program (physics only)."""
    env = envs.make("hopper")
    key = jax.random.key(0)
    state = jax.eval_shape(env.reset, key)
    action = jax.ShapeDtypeStruct((env.action_size,), np.float32)
    for choice, expected in (("default", {"DEFAULT"}), ("highest", {"HIGHEST"})):
        static = config.default_static("mmpo", "hopper", matmul_precision=choice, eval_episodes=1)
        assert _precisions(jax.jit(static.traced_with_precision(env.step)).lower(state, action)) == expected
        assert _precisions(jax.jit(make_random_baseline(static, env)).lower(key)) == expected


@pytest.mark.slow
def test_on_a_cpu_highest_trains_as_the_default():
    """XLA's CPU computes float32 products in float32 at either setting: the same numbers."""
    hp = config.default_hparams("mmpo")
    keys = jax.random.split(jax.random.key(3), 2)
    out = [jax.device_get(toy.seeds_fn(toy.toy_static("mmpo", matmul_precision=c))(hp, keys)[1])
           for c in config.MATMUL_PRECISIONS]
    assert sorted(out[0]) == sorted(out[1])
    for k in out[0]:
        np.testing.assert_array_equal(out[0][k], out[1][k], err_msg=k)


def test_the_key_parses_validates_and_keeps_old_identities():
    from experiments import sweep
    from experiments.spec import UsageError

    spec = sweep.parse(["env=point_mass", "matmul_precision=highest", "out=/tmp/unused-dir"])
    assert spec.static_config(spec.groups[0], "point_mass").matmul_precision == "highest"
    with pytest.raises(UsageError, match="matmul_precision='tf32' is not valid; valid choices: default, highest"):
        sweep.parse(["env=point_mass", "matmul_precision=tf32", "out=/tmp/unused-dir"])
    assert "matmul_precision" not in config.default_static("mmpo", "hopper").identity()
    assert config.default_static("mmpo", "hopper", matmul_precision="highest").identity()["matmul_precision"] \
        == "highest"
    with pytest.raises(ConfigError, match="matmul_precision='tf32'.*default, highest"):
        config.validate_static(config.default_static("mmpo", "hopper", matmul_precision="tf32"))
