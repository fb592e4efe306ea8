"""The `integrator` option (envs.make / StaticConfig / sweep key): MuJoCo's semi-implicit Euler of
brax's models, or RK4 as gym's -v2 XMLs set it; RK4 by default on InvertedPendulum and
InvertedDoublePendulum (envs.DEFAULT_INTEGRATOR), Euler elsewhere."""

import warnings

import pytest

from experiments import sweep
from mmpo_jax import config, envs


def test_bad_integrators_are_refused_before_any_model_is_built():
    with pytest.raises(ValueError, match="unknown integrator='implicit'; valid choices: euler, rk4"):
        envs.make("hopper", integrator="implicit")
    with pytest.raises(ValueError, match="point_mass has no physics solver options"):
        envs.make("point_mass", integrator="rk4")
    with pytest.raises(config.ConfigError, match="integrator='rk4' is not valid for task 'point_mass'"):
        config.validate_static(config.StaticConfig(task="point_mass", integrator="rk4"))
    with pytest.raises(config.ConfigError, match="integrator='midpoint'; valid choices: euler, rk4"):
        config.validate_static(config.StaticConfig(integrator="midpoint"))


def test_per_task_defaults_and_what_run_directories_mean():
    """RK4 on IP and IDP, Euler elsewhere, in envs.make's resolution and in default_static (what sweeps
    build); a key given wins; a run directory that records its resolved static configuration reads as
    it ran, one that does not (written before per-task defaults) reads as Euler."""
    from experiments import rundir

    assert envs.DEFAULT_INTEGRATOR == {"inverted_pendulum": "rk4", "inverted_double_pendulum": "rk4"}
    for task in envs.NAMES + envs.TOY_NAMES:
        want = envs.DEFAULT_INTEGRATOR.get(task, "euler")
        assert envs.resolve_integrator(task) == want == config.default_static("mmpo", task).integrator, task
        assert config.default_static("trpo", task, integrator="euler").integrator == "euler"
    assert config.default_static("mmpo", "hopper", integrator="rk4").integrator == "rk4"
    assert config.StaticConfig(task="inverted_pendulum").integrator == "euler"  # the field's own default
    spec = sweep.parse(["env=inverted_pendulum,hopper", "out=x"])
    assert "integrator" not in spec.groups[0].static  # resolved per task, not recorded as given
    assert [spec.static_config(spec.groups[0], t).integrator for t in spec.tasks] == ["rk4", "euler"]
    assert "    integrator: inverted_pendulum rk4, hopper euler" in sweep.describe(spec)  # said before it runs
    assert "integrator" not in sweep.describe(sweep.parse(["env=point_mass", "out=x"]))
    old = {"algo": "mmpo", "task": "inverted_pendulum", "static": {"total_steps": 1000000}}
    assert rundir.effective_static(old)["integrator"] == "euler"
    new = dict(old, static_resolved=config.default_static("mmpo", "inverted_pendulum").to_dict())
    assert rundir.effective_static(new)["integrator"] == "rk4"


def test_sweep_key_and_checkpoint_identity():
    spec = sweep.parse(["env=hopper", "integrator=rk4", "out=x"])
    assert spec.groups[0].static["integrator"] == "rk4"
    # a different default run directory
    assert sweep.default_name(sweep.parse(["env=hopper"])) != sweep.default_name(sweep.parse(["env=hopper", "integrator=rk4"]))
    # runs checkpointed before the option existed (Euler) keep their identity; RK4 is told apart
    assert "integrator" not in config.StaticConfig().identity()
    assert config.StaticConfig(integrator="rk4").identity()["integrator"] == "rk4"


@pytest.mark.slow
def test_rk4_changes_the_integrator_and_nothing_else():
    from mujoco import mjx

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        euler = envs.make("inverted_pendulum", integrator="euler")
        rk4 = envs.make("inverted_pendulum")  # the task's default
        trained = envs.for_static(config.StaticConfig(task="inverted_pendulum", integrator="rk4"))
    assert euler.sys.opt.integrator == mjx.IntegratorType.EULER
    assert rk4.sys.opt.integrator == trained.sys.opt.integrator == mjx.IntegratorType.RK4
    a, b = euler.sys.opt, rk4.sys.opt
    for field in ("timestep", "iterations", "ls_iterations", "tolerance", "solver", "cone"):
        assert getattr(a, field) == getattr(b, field), field
    assert rk4.episode_length == euler.episode_length and rk4.cholesky == euler.cholesky


def test_bench_integrator_mode_table_and_toy_refusal():
    from experiments.bench import solver

    rows = [{"task": "hopper", "integrator": "euler", "perturb": 0.0, "step_latency_ms": 1.0, "mean_return": 2.0,
             "max_abs_dq": 0.0, "max_abs_dreturn": 0.0, "default": "euler"},
            {"task": "hopper", "integrator": "rk4", "perturb": 0.0, "step_latency_ms": 3.5, "mean_return": 1.5,
             "max_abs_dq": 0.7, "max_abs_dreturn": 9.0, "max_rel_dreturn": 0.04, "first_step_diverging": 0,
             "default": "euler"}]
    table = solver.integrator_table(rows).splitlines()
    assert "max abs dq vs euler" in table[0] and len(table) == 4
    assert table[2].startswith("| hopper | euler | same | 1.000 |") and "(baseline)" in table[2]
    assert table[3].startswith("| hopper | rk4 | same | 3.500 |") and "| 0.04 | 0 | euler |" in table[3]
    from experiments.bench.flags import parse_flags

    with pytest.raises(SystemExit, match="integrator mode compares MJX tasks"):
        parse_flags(["integrator", "tasks=point_mass", "batch=2"])
