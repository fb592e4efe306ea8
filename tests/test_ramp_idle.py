"""`ramp_idle`: what MMPO's ramp Adams do on a minibatch where their ramp is inactive. "step" (0,
the default) runs Adam on the zero gradient, so an earlier active step's momentum keeps moving the
parameters; "skip" (1) leaves the parameters and the ramp's Adam state as they were. Each level
changes only the ramp steps, and both run in one compiled program."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import sweep
from experiments.spec import hp_to_json
from mmpo_jax import config
from mmpo_jax.algorithms import base, mmpo
from mmpo_jax.networks import make_networks

from tests.test_thesis_choices import _toy_batch
from tests.toy import toy_static


def _tree_equal(a, b):
    return all(np.array_equal(x, y) for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b)))


def test_ramp_step_is_adams_step_unless_skipping_an_inactive_ramp():
    params = {"w": jnp.array([0.5, -1.0, 2.0])}
    opt = base.adam().init(params)
    # one active step first, so the idle steps have momentum to apply
    params, opt = base.adam_step(params, {"w": jnp.array([1e-2, -1e-3, 1e-4])}, opt, 3e-4)
    zero = {"w": jnp.zeros(3)}
    adam = base.adam_step(params, zero, opt, 3e-4)
    assert not _tree_equal(adam[0], params)  # Adam on a zero gradient still moves (momentum)
    for active, idle, expect in ((False, 0.0, adam), (True, 0.0, adam), (True, 1.0, adam),
                                 (False, 1.0, (params, opt))):
        got = mmpo.ramp_step(params, zero, opt, 3e-4, jnp.bool_(active), jnp.float32(idle))
        assert _tree_equal(got, expect), (active, idle)


def test_an_active_steps_momentum_carries_on_only_with_step():
    """Late in training (Adam's bias correction near 1) one active step followed by idle minibatches
    moves a parameter by about ten times that step with "step", by that one step with "skip"."""
    params, opt = {"w": jnp.zeros(1)}, base.adam().init({"w": jnp.zeros(1)})
    adam_step, ramp_step = jax.jit(base.adam_step), jax.jit(mmpo.ramp_step)
    for _ in range(2000):  # idle minibatches before: the count grows, the moments stay 0
        params, opt = adam_step(params, {"w": jnp.zeros(1)}, opt, 1.0)
    moved = {}
    for idle in (0.0, 1.0):
        p, o = ramp_step(params, {"w": jnp.ones(1)}, opt, 1.0, jnp.bool_(True), jnp.float32(idle))
        first = float(params["w"][0] - p["w"][0])
        for _ in range(200):
            p, o = ramp_step(p, {"w": jnp.zeros(1)}, o, 1.0, jnp.bool_(False), jnp.float32(idle))
        moved[idle] = (first, float(params["w"][0] - p["w"][0]))
    assert moved[0.0][0] == moved[1.0][0] > 0  # the active step itself is the same
    assert moved[1.0][1] == pytest.approx(moved[1.0][0])
    assert moved[0.0][1] > 8 * moved[0.0][0]


def test_selector_parses_by_name_and_earlier_run_directories_keep_their_identity():
    spec = sweep.parse(["env=point_mass", "ramp_idle=step,skip", "out=/tmp/unused-dir"])
    g = spec.groups[0]
    assert [p["ramp_idle"] for p in g.points] == [0.0, 1.0] and "ramp_idle=skip" in g.labels[1]
    assert config.default_hparams("mmpo").ramp_idle == 0.0 and "ramp_idle" in config.ALGO_HPARAMS["mmpo"]
    # a point at the level every earlier run had is written without the key, so their directories
    # and checkpoints still match the command that made them
    assert "ramp_idle" not in hp_to_json(g.points[0]) and hp_to_json(g.points[1])["ramp_idle"] == 1.0
    with pytest.raises(sweep.UsageError, match="valid choices: step, skip"):
        sweep.parse(["ramp_idle=sometimes"])


@pytest.mark.slow
def test_ramp_idle_changes_only_idle_ramp_steps_in_one_compiled_program():
    """One compiled update for both levels (traced). Ramp never active (eps huge) or active in every
    minibatch (eps tiny): both levels give the same update. Active in some minibatches only: they differ."""
    static = toy_static(minibatch_size=16, epochs=2)
    algo = mmpo.make(static, make_networks(3, 2))
    batch = _toy_batch(jax.random.PRNGKey(6))
    hp = lambda eps, beta, idle: config.default_hparams("mmpo", eps=eps, beta=beta, ramp_idle=idle,  # noqa: E731
                                                        lr=1e-2).as_arrays()
    state = algo.init(jax.random.PRNGKey(7), hp(1.0, math.inf, 0.0))
    key, traces = jax.random.PRNGKey(8), []

    def update(h):
        traces.append(1)
        new, info = algo.update(state, batch, h, key, jnp.float32(0.0))
        return (new.policy, new.value), (info["kl_ramp_active"], info["ent_ramp_active"])

    upd = jax.jit(update)
    # both ramps never active (eps huge, no entropy term), then both active in every minibatch
    for eps, beta, share in ((1e3, math.inf, 0.0), (1e-9, -1e3, 1.0)):
        (a, shares_a), (b, shares_b) = upd(hp(eps, beta, 0.0)), upd(hp(eps, beta, 1.0))
        assert [float(x) for x in shares_a] == [float(x) for x in shares_b] == [share, share]
        assert _tree_equal(a, b), eps
    (a, (share_a, _)), (b, _) = upd(hp(3e-2, math.inf, 0.0)), upd(hp(3e-2, math.inf, 1.0))
    assert 0.0 < float(share_a) < 1.0  # the KL ramp is active in some minibatches only
    assert not _tree_equal(a[0], b[0])  # the policy differs ...
    assert _tree_equal(a[1], b[1])      # ... the value function (its own Adam, no ramp) does not
    assert len(traces) == 1
