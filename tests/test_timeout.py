"""`timeout`: what GAE does at an episode's time limit. "bootstrap" (0, the default) bootstraps V of
the true final state; "terminal" (1) bootstraps 0, as OpenAI baselines' ppo1 and trpo_mpi did with
gym's time limit. The selector moves the advantages and value targets of the steps whose episode
ends at a time limit and nothing else, and both levels run in one compiled program. Its CLI parsing:
tests/test_env_start.py (the selectors every algorithm reads)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from mmpo_jax import config
from mmpo_jax.train import make_trainer

from tests.toy import toy_static


@pytest.fixture(scope="module")
def batches():
    """One toy iteration's collect (staggered starts: time limits inside its 32 steps per env) under
    timeout 0 and 1 from the same state and key, both through one vmapped program."""
    trainer = make_trainer(toy_static("mmpo"))
    hp = lambda t: config.default_hparams("mmpo", env_start=1.0, timeout=t).as_arrays()  # noqa: E731
    state = trainer.init(hp(0.0), jax.random.PRNGKey(0))
    both = jax.tree.map(lambda *x: jnp.stack(x), hp(0.0), hp(1.0))
    _, traj, batch = jax.jit(jax.vmap(trainer.collect, (None, 0, None)))(state, both, jax.random.PRNGKey(1))
    return jax.tree.map(lambda x: np.asarray(x[0]), traj), [jax.tree.map(lambda x: np.asarray(x[c]), batch)
                                                           for c in (0, 1)]


def test_terminal_moves_only_the_advantages_of_fragments_ending_at_a_time_limit(batches):
    traj, (boot, term) = batches
    assert traj.truncated.any() and not traj.terminated.any()  # point_mass ends at its limit only
    for name in ("obs", "action", "log_prob_old", "value_old", "mean_old", "log_std_old"):
        np.testing.assert_array_equal(getattr(boot, name), getattr(term, name), err_msg=name)
    t_len, n = traj.truncated.shape
    ends_in_limit = np.zeros((t_len, n), bool)  # flat index t * n + j, as the batch is flattened
    for j in range(n):
        ends = np.flatnonzero(traj.truncated[:, j])
        for t in range(t_len):
            ends_in_limit[t, j] = bool((ends >= t).any())
    moved = ~np.isclose(boot.advantage, term.advantage, rtol=0, atol=1e-6)
    np.testing.assert_array_equal(moved, ends_in_limit.reshape(-1))
    np.testing.assert_allclose(term.returns - term.advantage, boot.returns - boot.advantage, atol=1e-5)

