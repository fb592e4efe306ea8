"""mmpo_jax.train_grid: a grid x seeds for one task and algorithm from Python, with the results of
the sweep for the same settings."""

import json
import math
import os

import jax
import numpy as np
import pytest

import mmpo_jax
from mmpo_jax import api, config
from mmpo_jax.config import ConfigError

from tests import toy

STATIC = toy.API_STATIC  # the shared tiny sweep's settings: its 2 x 2 MMPO programs are in the cache


def test_grid_points():
    pts = api.grid_points("mmpo", {"eps": [0.01, 0.02], "beta": [None, -0.003]})
    assert [(p["eps"], p["beta"]) for p in pts] == [(0.01, math.inf), (0.01, -0.003), (0.02, math.inf), (0.02, -0.003)]
    assert pts[0]["lr"] == config.default_hparams("mmpo").lr
    assert api.grid_points("ppo", [{"clip": 0.1}, {"clip": 0.3, "lr": 1e-3}])[1]["lr"] == 1e-3
    assert api.grid_points("trpo") == [config.default_hparams("trpo").to_dict()]
    assert api.grid_points("fppo", {"alpha": 2.0})[0]["alpha"] == 2.0  # a scalar is a one-value list
    with pytest.raises(ConfigError, match="clip is not a hyperparameter of mmpo; valid: eps"):
        api.grid_points("mmpo", {"clip": [0.2]})
    with pytest.raises(ConfigError, match="unknown algo 'mmp'"):
        api.grid_points("mmp")
    with pytest.raises(ConfigError, match="eps=-1.0 is out of range"):
        api.grid_points("mmpo", {"eps": [-1]})


def test_bad_arguments_name_the_value():
    with pytest.raises(ConfigError, match="unknown task 'pointmass'"):
        mmpo_jax.train_grid("mmpo", "pointmass")
    with pytest.raises(ConfigError, match="repeats"):
        mmpo_jax.train_grid("mmpo", "point_mass", seeds=[1, 1], **STATIC)
    with pytest.raises(ConfigError, match="minibatch_size=100 does not divide"):
        mmpo_jax.train_grid("mmpo", "point_mass", **{**STATIC, "minibatch_size": 100})


def test_package_names():
    import mmpo_jax.train as train_module

    assert mmpo_jax.train_grid is api.train_grid and mmpo_jax.GridResult is api.GridResult
    assert hasattr(train_module, "make_trainer")  # the module is not shadowed
    with pytest.raises(AttributeError):
        mmpo_jax.no_such_name  # noqa: B018


@pytest.mark.slow
def test_train_grid_shapes_callbacks_and_the_sweeps_results(tmp_path):
    seen = []
    res = mmpo_jax.train_grid("mmpo", "point_mass", grid={"eps": [0.01, 0.02]}, seeds=[0, 1], chunk=2,
                              on_chunk=lambda c: seen.append((c.done, c.total, c.metrics["kl"].shape)), **STATIC)
    assert seen == [(2, 4, (4, 2)), (4, 4, (4, 2))]
    assert res.static.num_iterations == 4 and res.seeds == [0, 1] and [p["eps"] for p in res.points] == [0.01, 0.02]
    assert res.metrics["episode_return"].shape == (2, 2, 4)
    np.testing.assert_array_equal(res.metrics["env_steps"][1, 1], [128, 256, 384, 512])
    assert set(res.evaluation) >= {"sampled_return", "mean_action_return"}
    assert res.evaluation["sampled_return"].shape == (2, 2) and np.isfinite(res.evaluation["sampled_return"]).all()
    assert all(x.shape[:2] == (2, 2) for x in jax.tree.leaves(res.params))
    assert set(res.params) == {"policy", "value", "obs_rms"}
    assert res.timing["compile_s"] > 0 and res.timing["run_iters"] == 4

    # the sweep trains the same runs (one call, other chunks): the same curves and scores
    from experiments import sweep
    from experiments.files import load_npz

    out = str(tmp_path / "run")
    assert sweep.main(["env=point_mass", "seeds=2", "eps=0.01,0.02", "progress=off", "tensorboard=off",
                       "checkpoint_every=1", f"out={out}"] + [f"{k}={v}" for k, v in STATIC.items()]) == 0
    m = load_npz(os.path.join(out, "metrics.npz"))
    for k, v in res.metrics.items():
        np.testing.assert_array_equal(m[f"point_mass/mmpo/{k}"], v, err_msg=k)
    (g,) = json.load(open(os.path.join(out, "results.json")))["groups"]
    np.testing.assert_array_equal(np.array(g["sampled"], np.float32), res.evaluation["sampled_return"])


def test_first_chunk_compiled_from_the_abstract_state_trains_the_same():
    """`api.run` compiles its first chunk against `abstract_state` while `init_state` builds the state:
    the shapes, dtypes and sharding are init_state's, and that program trains the runs bit for bit as
    the one compiled against the concrete state."""
    static = config.default_static("mmpo", "point_mass", **STATIC)
    program = api.plan(static, [config.default_hparams("mmpo").to_dict()], [0, 1])
    abstract, state = api.abstract_state(program), api.init_state(program)
    desc = lambda t: jax.tree.map(lambda x: (x.shape, x.dtype, x.weak_type, x.sharding), t)  # noqa: E731
    assert desc(abstract) == desc(api._abstract(state))
    got = api._compile_chunk(program, 2, abstract)(state, program.hparams)
    want = api._compile_chunk(program, 2, state)(state, program.hparams)
    for g, w in zip(jax.tree.leaves(got), jax.tree.leaves(want)):
        np.testing.assert_array_equal(np.asarray(g), np.asarray(w))


def test_background_compile_thread_lowers_only_its_own_priority():
    """The evaluation compiles ahead at `LOW_PRIORITY_NICE` (the training compiles of other workers
    go first; per-thread priorities are Linux's, elsewhere nothing changes); the caller's priority
    stays; an error in the work is raised by `result`."""
    import sys
    import threading

    here = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    job = api._Background(lambda: os.getpriority(os.PRIO_PROCESS, threading.get_native_id()), "t",
                          nice=api.LOW_PRIORITY_NICE)
    nice, seconds = job.result()
    assert nice == (max(here, api.LOW_PRIORITY_NICE) if sys.platform.startswith("linux") else here) and seconds >= 0
    assert os.getpriority(os.PRIO_PROCESS, threading.get_native_id()) == here

    def fail():
        raise ValueError("bad")

    with pytest.raises(ValueError, match="bad"):
        api._Background(fail, "t").result()


def test_evaluation_compiled_on_a_background_thread_scores_the_same():
    """`api.run` compiles the evaluation on a thread while an accelerator trains (`_AheadCompile`):
    forced on here, that program scores the runs exactly as the one compiled in place, from the
    abstract (shape, dtype, sharding) state alone; a CPU program compiles it in place."""
    static = config.default_static("mmpo", "point_mass", **STATIC)
    program = api.plan(static, [config.default_hparams("mmpo").to_dict()], [0, 1])
    state = api.init_state(program)
    ahead = api._AheadCompile(program, state, background=True)
    ahead.start()
    assert ahead.thread is not None
    got = api.evaluate_state(program, state, ahead.result())
    want = api.evaluate_state(program, state)
    assert sorted(got) == sorted(want) and "sampled_return" in got
    for k in want:
        np.testing.assert_array_equal(got[k], want[k], err_msg=k)
    assert api._AheadCompile(program, state).background is False  # this process computes on the CPU
