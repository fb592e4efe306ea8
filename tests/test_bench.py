"""experiments.bench through its pure parts (flags, rates, agreement, tables, results files, the
protocol's rows and totals, child-process coordination, HLO and trace parsing) and one small
end-to-end train run on the toy task."""

import json
import os
import sys
import threading
import time

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import files
from experiments.bench import common, hlo, ppo, procs, protocol, raw, results, solver, train_mode
from experiments.bench.flags import one_setting, parse_flags, settings, task_list
from mmpo_jax import envs

TINY_TRAIN = ["runs=2", "num_envs=4", "steps_per_iter=32", "minibatch_size=16", "epochs=1", "iterations=2",
              "repeats=1", "total_steps=1024"]


def _flags(*words, mode="train"):
    return parse_flags([mode, *words])[1]


# --------------------------------------------------------------------------- flags

def test_bad_flags_modes_and_choices_name_the_valid_ones():
    with pytest.raises(SystemExit, match="bad flag 'bogus=1'"):
        parse_flags(["train", "bogus=1"])
    with pytest.raises(SystemExit, match="bad cholesky='lapack'.*unrolled"):
        parse_flags(["raw", "cholesky=lapack"])
    with pytest.raises(SystemExit, match="unknown mode .nope.*table3_4"):
        parse_flags(["train,nope"])
    with pytest.raises(SystemExit, match="run alone"):
        parse_flags(["raw,train"])
    with pytest.raises(SystemExit, match="give a mode first"):
        parse_flags(["tasks=hopper"])
    mode, flags = parse_flags(["train,brax_ppo", "tasks=all"])
    assert mode == "train,brax_ppo" and task_list(flags["tasks"]) == list(envs.NAMES)


def test_solver_settings_and_train_rows_take_one_value():
    assert settings("brax,default,3", "solver_iterations") == [None, "default", 3]
    assert settings("brax,default,3") == [None, envs.DEFAULT_LS_ITERATIONS, 3]
    with pytest.raises(SystemExit, match="bad ls_iterations value 'x'"):
        settings("8,x")
    flags = _flags("solver_iterations=2", "tasks=inverted_pendulum")
    assert train_mode.train_row(flags, train_mode.train_static(flags, "inverted_pendulum"))["solver_iterations"] == 2
    flags = _flags()
    assert train_mode.train_row(flags, train_mode.train_static(flags, "inverted_pendulum"))["solver_iterations"] == "default"
    assert one_setting(_flags("solver_iterations=brax"), "solver_iterations") is None
    with pytest.raises(SystemExit, match="one solver_iterations value.*'1,2'"):
        one_setting(_flags("solver_iterations=1,2"), "solver_iterations")


def test_budget():
    b = common.Budget(max_seconds=100.0)
    assert b.allows("x")
    b.longest["x"] = 1000.0  # the longest measurement of this kind would pass the limit
    assert not b.allows("x") and b.allows("y")
    assert common.Budget(max_seconds=0).allows("x")  # 0 = no limit


def test_environment_record_names_the_cholesky_choice_without_touching_the_environment():
    before = dict(os.environ)
    assert common.environment_info(_flags("cholesky=unrolled"))["cholesky"] == "unrolled"
    assert common.environment_info(_flags())["cholesky"].startswith("per task")
    with pytest.raises(SystemExit, match="bad cholesky"):
        from experiments.bench.cli import main

        main(["raw", "tasks=point_mass", "cholesky=lapack", "out=/nonexistent/x"])
    assert dict(os.environ) == before and not os.path.exists("/nonexistent/x")


@pytest.mark.slow
def test_disable_bits_switch_physics_parts_off_and_a_bad_name_is_named():
    from mujoco import mjx

    env = common.make_env("inverted_pendulum", disable="constraint")
    assert common.env_opt(env)["disableflags"] & int(mjx.DisableBit.CONSTRAINT)
    assert not common.env_opt(common.make_env("inverted_pendulum"))["disableflags"] & int(mjx.DisableBit.CONSTRAINT)
    with pytest.raises(SystemExit, match="bad disable='nope'"):
        common.make_env("inverted_pendulum", disable="nope")
    assert common.env_opt(common.make_env("point_mass")) is None


@pytest.mark.slow
def test_bench_envs_take_each_tasks_default_integrator():
    """What a sweep of the task runs (RK4 on InvertedPendulum, Euler on Hopper), unless a mode asks."""
    assert common.env_opt(common.make_env("inverted_pendulum"))["integrator"] == "rk4"
    assert common.env_opt(common.make_env("hopper"))["integrator"] == "euler"
    assert common.env_opt(common.make_env("inverted_pendulum", integrator="euler"))["integrator"] == "euler"


@pytest.mark.slow
def test_bench_envs_pass_the_contact_set_through():
    gym = common.make_env("hopper", contacts="gym").sys.mj_model
    assert gym.geom_contype.tolist() == [0, 1, 1, 1, 1]  # the floor, then every body geom
    assert common.make_env("hopper").sys.mj_model.geom_contype.tolist() == [0, 0, 0, 0, 1]


def test_contacts_mode_refuses_the_toy_task():
    from experiments.bench.cli import main

    with pytest.raises(SystemExit, match="contacts mode compares MJX tasks"):
        main(["contacts", "tasks=point_mass", "out=/nonexistent/x"])
    assert not os.path.exists("/nonexistent/x")


# --------------------------------------------------------------------------- raw and solver

def test_raw_rates_and_table():
    r = raw.raw_rates(batch=4, steps=10, first_s=3.0, times=[0.5, 0.25])
    assert r["best_s"] == 0.25 and r["steps_per_s"] == 4 * 10 / 0.25 and r["step_latency_ms"] == 25.0
    assert r["compile_s_est"] == 2.75
    rows = [dict(task="hopper", batch=4, ls_iterations=8, solver_iterations="default", disable="none", **r),
            {"task": "hopper", "batch": 1, "ls_iterations": None, "solver_iterations": 2, "disable": "contact",
             "error": "boom"}]
    md = raw.raw_table(rows)
    assert "| hopper | ls=8 | 4 | 160 | 25.00 | 2.8 | 3.0 |" in md
    assert "| hopper | it=2 ls=brax -contact | 1 | error: boom |" in md


def test_raw_plan_orders_batches_or_tasks_outermost():
    flags = _flags("tasks=a,b", "batches=1,64", "ls_iterations=8,brax", mode="raw")
    plan = raw.raw_plan(flags)
    assert [(t, b) for t, _, b in plan][:4] == [("a", 1), ("a", 1), ("b", 1), ("b", 1)]
    assert {s for _, s, _ in plan} == {("default", 8, "none"), ("default", None, "none")}
    plan = raw.raw_plan(_flags("tasks=a,b", "batches=1,64", "order=task_outer", mode="raw"))
    assert [(t, b) for t, _, b in plan] == [("a", 1), ("a", 64), ("b", 1), ("b", 64)]


def test_random_actions_uniform_and_clipped_normal():
    """uniform fills [-1, 1] evenly; normal is clip(N(0, 1)): about 31.7% on the bounds."""
    key = jax.random.PRNGKey(0)
    u = np.asarray(common.random_actions(key, (20000, 3), "uniform"))
    n = np.asarray(common.random_actions(key, (20000, 3), "normal"))
    assert u.min() >= -1.0 and u.max() <= 1.0 and abs(np.mean(np.abs(u)) - 0.5) < 0.01
    assert n.min() == -1.0 and n.max() == 1.0 and abs(np.mean(np.abs(n) == 1.0) - 0.317) < 0.01


def test_agreement_against_the_baseline():
    q = np.zeros((5, 2, 3))
    ret = np.array([10.0, -4.0])
    assert solver.agreement(q, ret) == {"max_abs_dq": 0.0, "max_abs_dreturn": 0.0}
    same = solver.agreement(q.copy(), ret.copy(), (q, ret))
    assert same["bit_identical"] and same["first_step_diverging"] is None and same["max_abs_dq"] == 0.0
    moved = q.copy()
    moved[3, 1, 2] = 1e-3
    d = solver.agreement(moved, ret + np.array([0.0, 2.0]), (q, ret))
    assert not d["bit_identical"] and d["first_step_diverging"] == 3 and d["max_abs_dq"] == pytest.approx(1e-3)
    assert d["max_abs_dreturn"] == 2.0 and d["max_rel_dreturn"] == pytest.approx(0.5)
    nudged = solver.fixed_actions(type("E", (), {"action_size": 2})(), 3, 4, seed=0, perturb=5.0)
    assert nudged.shape == (4, 3, 2) and np.all(np.asarray(nudged) == 1.0)  # clipped to the bound


def test_solver_and_cholesky_tables():
    base = {"task": "hopper", "opt": {"iterations": 4, "ls_iterations": 50}, "step_latency_ms": 2.0,
            "max_abs_dq": 0.0, "max_abs_dreturn": 0.0, "actions": "uniform"}
    policy = dict(base, opt={"iterations": 4, "ls_iterations": 8}, max_abs_dq=4.2e-7, bit_identical=False,
                  actions="policy", train_iters=4)
    md = solver.solver_table([base, policy])
    assert "| hopper | uniform | it=4 ls=50 | 2.000 | 0 | 0 | (baseline) |" in md
    assert "| hopper | policy (4 it.) | it=4 ls=8 |" in md and "| False |" in md
    chol = [dict(base, cholesky="jax", perturb=0.0, mean_return=1.0, default="unrolled"),
            dict(base, cholesky="unrolled", perturb=0.0, mean_return=1.0, default="unrolled", max_rel_dreturn=0.0,
                 first_step_diverging=None),
            dict(base, cholesky="jax", perturb=1e-6, mean_return=1.0, default="unrolled", max_rel_dreturn=0.1,
                 first_step_diverging=7)]
    md = solver.cholesky_table(chol)
    assert "| hopper | unrolled | same |" in md and "| +1e-06 |" in md and "| 7 | unrolled |" in md


# --------------------------------------------------------------------------- train rows and results files

def test_split_keys_and_the_update_share():
    sp = {"collect_s": 0.01, "update_s": 0.03, "rollout_s": 0.008, "iteration_s": 0.05, "from_steady_states": True}
    keys = train_mode.split_keys(sp)
    assert keys["split_update_share"] == pytest.approx(0.75) and keys["split_rollout_s"] == 0.008
    assert keys["split_from_steady_states"] is True and len(keys) == len(sp) + 1


def test_train_rates_ratio_and_env_share():
    rawm = {"sps": 1000.0, "step_latency_ms": 2.0, "compile_s": 1.0, "first_call_s": 0.1, "steady_s": [0.5],
            "finite": True, "best_s": 0.5}
    tr = {"sps": 800.0, "compile_s": 9.0, "lower_s": 1.0, "init_s": 2.0, "first_call_s": 0.7, "steady_s": [0.625],
          "nan_runs": 0, "compiles_in_steady_calls": 0, "best_s": 0.625}
    r = train_mode.train_rates(rawm, tr, iterations=5)
    assert r["ratio"] == pytest.approx(0.8) and r["train_s_per_iteration"] == pytest.approx(0.125)
    assert r["env_share_est"] == pytest.approx(0.8) and r["raw_sps"] == 1000.0 and r["compile_s"] == 9.0
    assert train_mode.train_rates(rawm, dict(tr, best_s=0.1), 1)["env_share_est"] == 1.0


def _train_entry(**over):
    return {"algo": "mmpo", "runs": 2, "num_envs": 4, "batch": 8, "raw_sps": 1000.0, "train_sps": 848.0,
            "ratio": 0.848, "step_latency_ms": 2.0, "compile_s": 30.0, "raw_compile_s": 5.0,
            "solver_iterations": "default", "ls_iterations": 8, "learner_unroll": 1, "resets": "lazy", **over}


def test_throughput_markdown_tables():
    split = _train_entry(split_collect_s=0.01, split_update_s=0.03, split_update_share=0.75, rollout_length=8,
                         split_update_kernels={"fusions": 10, "custom_calls": 2, "step_fusions": 3,
                                               "step_custom_calls": 1},
                         train_loops=[{"trips": 32, "async_starts": 1}])
    doc = {"device": "cpu", "jax_version": "0.x", "date": "2026-12-21",
           "invocations": [{"argv": ["train"], "started": "t"}],
           "train": {"hopper": split, "bad": {"error": "boom"}},
           "brax_ppo": {"halfcheetah": {"sps": 100.0, "num_envs": 2048}},
           "ours_ppo_same_config": {"halfcheetah": {"sps": 300.0, "num_envs": 2048}},
           "table3_4": {"hopper": {"total_steps": 1000000, "wall_s": 99.0, "resumed": ["x"]},
                        "_total": {"table3_4_wall_s": None, "tasks_done": 1, "tasks_planned": 7}},
           "presets": {"fig3.6/hopper/mmpo": {"total_steps": 10, "wall_s": 5.0}, "_total": {}}}
    md = results.throughput_markdown(doc)
    assert "| hopper | mmpo | 2 x 4 = 8 | 1,000 | 848 | 0.848 |" in md and "async copies in the loops of 32 trips" in md
    assert "| bad |" in md and "boom" in md
    halves = md.split("an iteration's halves")[1]
    assert "| hopper | no |" in halves and "| 10.0 | 30.0 | 0.75 |" in halves and "10 / 2; 3 / 1" in halves
    assert "ours / brax on halfcheetah, same solver settings: 3.00" in md
    assert "| hopper | 1000000 | 99.0 |" in md and "resumed" in md and "no figure" in md
    assert "| fig3.6/hopper/mmpo | 10 | 5.0 |" in md


def test_results_doc_merges_invocations_and_writes_latest(tmp_path):
    out, flags = str(tmp_path), _flags()
    doc = results.ResultsDoc(out, flags, "cpu")
    doc.set("train", "point_mass", _train_entry())
    doc.set("train", "swimmer", {"error": "not compiled"})
    second = results.ResultsDoc(out, flags, "cpu")  # a later invocation into the same folder
    second.set("ours_ppo_same_config", "point_mass", {"sps": 5.0, "num_envs": 4, "bad": float("nan")})
    with open(os.path.join(out, "cpu-throughput.json")) as f:
        merged = json.load(f)
    assert merged["train"]["point_mass"]["train_sps"] == 848.0 and len(merged["invocations"]) == 2
    assert merged["ours_ppo_same_config"]["point_mass"]["bad"] is None  # strict JSON
    with open(os.path.join(out, "latest.json")) as f:
        summary = json.load(f)
    assert summary["collected_by"] == "experiments.bench.latest" and summary["device"] == jax.devices()[0].device_kind
    assert summary["tasks"]["point_mass"]["ratio"] == 0.848 and "tasks.swimmer" in summary["missing"]
    assert "| point_mass | mmpo |" in open(os.path.join(out, "cpu-throughput.md")).read()
    rec = results.Recorder(out, "raw", _flags(mode="raw"), "cpu", raw.raw_table)
    rec.add(dict(task="hopper", batch=1, ls_iterations=8, solver_iterations="default", disable="none",
                 resets="lazy", opt={"iterations": 4}, **raw.raw_rates(1, 10, 1.0, [0.01])))
    with open(rec.json_path) as f:
        assert json.load(f)["results"][0]["steps_per_s"] == pytest.approx(1000.0)
    with open(os.path.join(out, "latest.json")) as f:
        assert json.load(f)["raw"]["hopper"]["1"]["sps"] == pytest.approx(1000.0)


# --------------------------------------------------------------------------- brax peer

def test_ppo_configs_match_brax_halfcheetah():
    flags = _flags(mode="brax_ppo")
    cfg = ppo.brax_ppo_config(flags)
    assert (cfg["num_envs"], cfg["unroll_length"], cfg["num_minibatches"], cfg["batch_size"],
            cfg["num_updates_per_batch"]) == (2048, 20, 32, 512, 8)
    assert cfg["normalize_observations"] and cfg["reward_scaling"] == 1.0 and cfg["episode_length"] == 1000
    assert cfg["num_evals"] == 3 and cfg["run_evals"]
    assert cfg["num_timesteps"] == 2 * 512 * 20 * 32  # one training step in each of the 2 epochs
    static = ppo.ours_ppo_static(flags, "halfcheetah")
    assert (static.algo, static.num_envs, static.steps_per_iter, static.minibatch_size, static.epochs) == \
        ("ppo", 2048, 512 * 32 * 20, 512 * 20, 8)  # one brax training step: 160 steps per env
    assert static.normalize_obs and not static.scale_reward and static.rollout_length == 160
    with pytest.raises(ValueError, match="must divide"):
        ppo.ours_ppo_static(_flags("ppo_envs=3"), "halfcheetah")


def test_brax_rates_take_the_last_epoch_and_the_compile_from_the_first():
    cfg = {"num_timesteps": 2000, "num_evals": 3}
    progress = [{"t_s": 1.0, "eval/episode_reward": 0.0},
                {"t_s": 30.0, "training/sps": 100.0, "training/walltime": 10.0},
                {"t_s": 35.0, "training/sps": 500.0, "training/walltime": 12.0, "eval/episode_reward": 7.0}]
    r = ppo.brax_rates(progress, cfg, t_start=0.0)
    assert r["sps"] == 500.0 and r["sps_first_epoch"] == 100.0 and r["steady_epochs"] == 1
    assert r["compile_s"] == pytest.approx(1000 / 100 - 1000 / 500) and r["eval_episode_reward"] == 7.0
    assert r["time_to_first_eval_s"] == 1.0 and r["time_to_first_training_metrics_s"] == 30.0
    assert "brax_evals >= 3" in ppo.brax_rates(progress[:2], cfg, 0.0)["note"]


def test_device_put_replicated_shim(monkeypatch):
    tree = {"a": jnp.arange(3.0), "b": 0, "c": (jnp.ones((2, 2)),)}
    rep = ppo.device_put_replicated(tree, jax.local_devices()[:1])
    assert rep["a"].shape == (1, 3) and rep["b"].shape == (1,) and rep["c"][0].shape == (1, 2, 2)
    np.testing.assert_array_equal(np.asarray(rep["a"][0]), np.arange(3.0))
    # the layout brax's pmapped functions (axis 'i') give back: feeding it again must not recompile
    out = jax.pmap(lambda t: jax.tree.map(lambda v: v + 1, t), axis_name="i")(rep)
    assert out["a"].sharding == rep["a"].sharding
    assert rep["a"].addressable_shards[0].data.squeeze(0).shape == (3,)  # brax's _unpmap
    monkeypatch.delattr(jax, "device_put_replicated", raising=False)
    assert ppo.ensure_device_put_replicated() is True
    assert jax.device_put_replicated is ppo.device_put_replicated
    assert ppo.ensure_device_put_replicated() is False  # present now: left alone


# --------------------------------------------------------------------------- table3_4

def test_sweep_command():
    flags = _flags("total_steps=1e5", "num_envs=32", "sweep_args=epochs=2;progress=off", mode="table3_4")
    cmd = protocol.sweep_command(flags, "hopper", "/tmp/x")
    assert cmd[1:3] == ["-m", "experiments.sweep"]
    assert {"preset=table3.4", "env=hopper", "total_steps=100000", "num_envs=32", "seeds=6", "out=/tmp/x",
            "epochs=2"} <= set(cmd)


def test_protocol_jobs_queue_table3_4_first_then_one_sweep_per_preset_task_and_group():
    flags = _flags("tasks=swimmer,hopper", "presets=table3.4,fig3.6,fig4.2", "total_steps=4096", mode="table3_4")
    jobs = protocol.protocol_jobs(flags, "/r")
    assert [j["key"] for j in jobs] == ["swimmer", "hopper",
                                        "fig3.6/swimmer/mmpo", "fig3.6/swimmer/trpo", "fig3.6/swimmer/ppo",
                                        "fig3.6/hopper/mmpo", "fig3.6/hopper/trpo", "fig3.6/hopper/ppo",
                                        "fig4.2/hopper/fppo"]  # fig4.2 has no swimmer
    assert [j["section"] for j in jobs] == ["table3_4"] * 2 + ["presets"] * 7
    last = jobs[-1]
    assert last["out"] == os.path.join("/r", "fig4.2", "hopper__fppo")
    assert {"preset=fig4.2", "env=hopper", "algo=fppo", f"out={last['out']}"} <= set(last["cmd"])
    assert jobs[0]["out"] == os.path.join("/r", "swimmer") and "preset=table3.4" in jobs[0]["cmd"]
    with pytest.raises(SystemExit, match="fig9"):
        protocol.protocol_jobs(_flags("presets=table3.4,fig9", mode="table3_4"), "/r")
    own = _flags("tasks=swimmer", "presets=fig3.6,fig4.2@reacher+hopper", mode="table3_4")
    assert [j["key"] for j in protocol.protocol_jobs(own, "/r")] == [
        "fig3.6/swimmer/mmpo", "fig3.6/swimmer/trpo", "fig3.6/swimmer/ppo", "fig4.2/reacher/fppo", "fig4.2/hopper/fppo"]
    toy = _flags("presets=table3.3@point_mass", mode="table3_4")
    assert [j["key"] for j in protocol.protocol_jobs(toy, "/r")] == ["table3.3/point_mass/mmpo"]
    for entry in ("fig4.2@hoper", "fig4.2@"):
        with pytest.raises(SystemExit, match="bad task.*valid tasks"):
            protocol.protocol_jobs(_flags(f"presets={entry}", mode="table3_4"), "/r")


def test_table3_4_total_measured_projected_or_no_figure():
    flags = _flags("total_steps=1e6", mode="table3_4")
    rows = [{"task": t, "wall_s": 100.0, "run_s": 80.0, "projected_wall_s": 100.0} for t in envs.NAMES]
    total = protocol.table3_4_total(flags, rows, 7, 7, 10 ** 6, 400.0, True, "/r")
    assert total["measured"] and total["table3_4_wall_s"] == 400.0 and total["mps"]
    rows[0]["resumed"] = ["[x] resumed from checkpoint at iteration 3/9"]
    total = protocol.table3_4_total(flags, rows, 7, 7, 10 ** 6, 120.0, True, "/r")
    assert not total["measured"] and total["table3_4_wall_s"] is None and total["resumed_tasks"] == [envs.NAMES[0]]
    short = [{"task": t, "wall_s": 10.0, "run_s": 8.0, "projected_wall_s": 50.0} for t in envs.NAMES[:5]]
    total = protocol.table3_4_total(flags, short, 7, 7, 10 ** 5, 20.0, False, "/r")
    assert total["projected"] and not total["measured"]
    assert total["table3_4_wall_s"] == pytest.approx(20.0 + 5 * 8.0 * 9 / 7 + 2 * 50.0 / 7)


def test_job_row_reads_the_sweep_timing_and_its_log(tmp_path):
    out = tmp_path / "run"
    files.atomic_savez(str(out / "parts" / "hopper__mmpo.npz"), {"timing": np.array([3.0, 10.0, 4096, 1.0])})
    files.atomic_savez(str(out / "parts" / "hopper__trpo.npz"), {"timing": np.array([2.0, 5.0, 4096, 0.5])})
    log = tmp_path / "hopper.log"
    log.write_text("[hopper/mmpo] resumed from checkpoint at iteration 3/9\n")
    job = {"task": "hopper", "out": str(out), "cmd": [sys.executable, "-m", "experiments.sweep"]}
    row = protocol.job_row(job, 0, 30.0, False, 1, 100_000, str(log))
    assert (row["compile_s"], row["run_s"], row["env_steps"], row["eval_s"]) == (5.0, 15.0, 8192.0, 1.5)
    assert row["projected_wall_s"] == pytest.approx(30.0 + 15.0 * 9) and row["projected"]
    assert row["resumed"] and "runs_dir" in row["note"]
    stopped = protocol.job_row(job, -15, 30.0, True, 1, 100_000, str(log))
    assert stopped["error"].startswith("killed at max_seconds")


@pytest.mark.slow
def test_table3_4_stop_signals_every_sweep_at_once(tmp_path):
    """At max_seconds every running sweep gets SIGTERM before any is waited for (their shutdowns
    overlap); each is recorded as killed at max_seconds."""
    child = ("import signal, sys, time\n"
             "def stop(*_):\n"
             "    print('term', time.time(), flush=True); time.sleep(1.0); print('exit', time.time(), flush=True)\n"
             "    sys.exit(1)\n"
             "signal.signal(signal.SIGTERM, stop)\n"
             "print('ready', flush=True)\n"
             "time.sleep(120)\n")
    jobs = [{"section": "table3_4", "key": t, "task": t, "out": str(tmp_path / t), "cmd": [sys.executable, "-c", child]}
            for t in ("swimmer", "hopper")]
    flags = _flags("max_seconds=2", "total_steps=1e6", mode="table3_4")
    os.makedirs(tmp_path / "logs")

    class Doc:
        doc = {}

        def set(self, section, key, entry):
            self.doc.setdefault(section, {})[key] = entry

    doc = Doc()
    protocol.table3_4_loop(flags, doc, common.Budget(2.0), jobs, 2, str(tmp_path / "runs"), str(tmp_path / "logs"),
                           dict(os.environ), False)
    times = {}
    for t in ("swimmer", "hopper"):
        with open(tmp_path / "logs" / f"{t}.log") as f:
            times[t] = {w.split()[0]: float(w.split()[1]) for w in f.read().splitlines() if w[:4] in ("term", "exit")}
    assert max(v["term"] for v in times.values()) < min(v["exit"] for v in times.values()), times
    assert all("killed at max_seconds" in doc.doc["table3_4"][t]["error"] for t in ("swimmer", "hopper"))
    assert doc.doc["table3_4"]["_total"]["tasks_done"] == 0


def test_mps_replaces_a_running_daemon_that_fails_a_client_once(tmp_path, monkeypatch):
    """start_mps with a fake nvidia-cuda-mps-control on PATH: a daemon already running on the pipe
    folder (the '-d' start fails) that a client cannot use is quit and started afresh once; a fresh
    daemon that fails, or a replacement that fails too, gives up and the sweeps time-slice."""
    bin_dir, state = tmp_path / "bin", tmp_path / "state"
    bin_dir.mkdir()
    exe = bin_dir / "nvidia-cuda-mps-control"
    exe.write_text("#!/bin/sh\n"
                   f"S={state}\n"
                   'if [ "$1" = -d ]; then echo start >> $S.log; [ -e $S ] && exit 1; touch $S; exit 0; fi\n'
                   'read cmd; echo "$cmd" >> $S.log; [ "$cmd" = quit ] && rm -f $S; exit 0\n')
    exe.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")

    def run(running, answers):
        state.touch() if running else state.unlink(missing_ok=True)
        open(f"{state}.log", "w").close()
        replies = iter(answers)
        monkeypatch.setattr(procs, "mps_client_failure", lambda env: next(replies))
        extra, msg = procs.start_mps(str(tmp_path / "root"))
        with open(f"{state}.log") as f:
            return extra, msg, f.read().split()

    extra, msg, log = run(True, ["no CUDA platform", ""])
    assert extra and "replaced" in msg and log == ["start", "get_server_list", "quit", "start"], (msg, log)
    extra, msg, log = run(True, [""])
    assert extra and "reused" in msg and log == ["start", "get_server_list"]
    extra, msg, log = run(False, ["no CUDA platform"])
    assert extra is None and "no CUDA platform" in msg and log == ["start", "quit"]
    extra, msg, log = run(True, ["bad", "still bad"])
    assert extra is None and "still bad" in msg and log == ["start", "get_server_list", "quit", "start", "quit"]


# --------------------------------------------------------------------------- procs=K children

def test_child_words_end_before_the_parent_so_it_can_merge():
    """A child's hard_seconds is the parent's less CHILD_MARGIN_S, so a run cut by it still merges
    the rows its children finished."""
    words = ["train", "tasks=a,b", "hard_seconds=210", "max_seconds=180", "procs=2"]
    child = procs.child_words("train", words, ["a"], "/o", "/s", 2, 0, 210.0)
    assert [w for w in child if w.startswith("hard_seconds=")] == [f"hard_seconds={210 - procs.CHILD_MARGIN_S:g}"]
    assert "max_seconds=180" in child and "tasks=a" in child and "procs=1" in child and "_index=0" in child
    free = procs.child_words("train", ["train", "tasks=a,b", "procs=2"], ["b"], "/o", "/s", 2, 1, 0.0)
    assert "hard_seconds=0" in free


def test_children_compile_together_then_time_alone_in_order(tmp_path):
    """Two GpuTurns (threads here, processes in use): neither times before both compiled, their
    device windows are disjoint, and child 0 times before child 1 whatever the start order."""
    windows, compiled_at = {}, {}

    def child(index, delay):
        turn = procs.GpuTurn(str(tmp_path), 2, index, wait_s=20.0)
        time.sleep(delay)
        turn.compiled()
        compiled_at[index] = time.time()
        with turn:
            start = time.time()
            time.sleep(0.2)
            windows[index] = (start, time.time())

    threads = [threading.Thread(target=child, args=(1, 0.0)), threading.Thread(target=child, args=(0, 0.3))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert windows[0][1] <= windows[1][0]
    assert min(w[0] for w in windows.values()) >= max(compiled_at.values()) - 0.1
    assert {"compiled-0", "compiled-1", "timed-0", "timed-1"} <= set(os.listdir(tmp_path))


def test_merge_children_rows_and_name_the_silent_ones(tmp_path):
    ok, trained, silent = tmp_path / "w0", tmp_path / "t0", tmp_path / "w1"
    ok.mkdir()
    trained.mkdir()
    (ok / "cpu-2026-12-21.json").write_text(json.dumps({"results": [{"task": "a", "batch": 1}]}))
    (ok / "latest.json").write_text("{}")  # derived: never merged
    (trained / "cpu-throughput.json").write_text(json.dumps({"train": {"a": {"train_sps": 5.0}},
                                                        "invocations": [{"notes": ["finished at 3 s"]}]}))

    class Rec:
        doc = {"results": []}
        written = 0

        def write(self):
            self.written += 1

    rec = Rec()
    procs.merge_raw_children([(["a"], str(ok), 0), (["b", "c"], str(silent), -9)], rec)
    assert rec.doc["results"][0] == {"task": "a", "batch": 1, "procs_child_returncode": 0} and rec.written == 1
    assert [r["task"] for r in rec.doc["results"][1:]] == ["b", "c"] and "rc -9" in rec.doc["results"][1]["error"]

    class Doc:
        def __init__(self):
            self.rows, self.notes = {}, []

        def set(self, section, task, entry):
            self.rows[task] = entry

        def note(self, text):
            self.notes.append(text)

    doc = Doc()
    procs.merge_train_children([(["a"], str(trained), 0), (["b"], str(silent), 3)], doc)
    assert doc.rows["a"] == {"train_sps": 5.0, "procs_child_returncode": 0} and "rc 3" in doc.rows["b"]["error"]
    assert doc.notes == ["child ['a']: finished at 3 s"]


# --------------------------------------------------------------------------- HLO and traces

def test_hlo_kernel_count_counts_fusions_of_an_update():
    f = jax.jit(lambda x, y: jnp.tanh(x @ y) * 2.0 + jnp.exp(x).sum())
    k = hlo.hlo_kernel_count(f.lower(jnp.ones((4, 4)), jnp.ones((4, 4))).compile())
    assert k["fusions"] >= 1 and k["while_loops"] == 0 and k["step_fusions"] == -1


def test_hlo_kernel_count_finds_the_kernels_of_the_loop_with_most_trips():
    def f(x):
        inner = lambda c, _: (jnp.tanh(c) * 2.0 + jnp.exp(c).sum(), None)  # noqa: E731
        outer = lambda c, _: (jax.lax.scan(inner, jnp.sin(c), None, length=7)[0] * 3.0, None)  # noqa: E731
        return jax.lax.scan(outer, x, None, length=3)[0]

    compiled = jax.jit(f).lower(jnp.ones((4, 4))).compile()
    k = hlo.hlo_kernel_count(compiled)
    assert k["while_loops"] == 2 and 1 <= k["step_fusions"] < k["fusions"]
    assert sorted(lp["trips"] for lp in hlo.hlo_loops(compiled)) == [3, 7]


def test_loops_of_hlo_text_and_their_note():
    text = """HloModule m

%body (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %a = f32[4]{0} fusion(%x), kind=kLoop, calls=%f
  %s = f32[4]{0} copy-start(%a)
  ROOT %t = (s32[], f32[4]) tuple(%i, %a)
}

ENTRY %main () -> f32[4] {
  %w = (s32[], f32[4]) while(%init), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"7"}}
}
"""
    (loop,) = hlo.loops_of(text)
    assert loop == {"body": "body", "trips": 7, "fusions": 1, "async_starts": 1, "nested_loops": 0}
    assert hlo.kernel_count(text)["step_fusions"] == 1
    loops = [{"trips": 32, "async_starts": 2}, {"trips": 128, "async_starts": 0}, {"trips": None, "async_starts": 1}]
    assert hlo.loops_note(loops) == "async copies in the loops of 32 trips, ? trips"
    assert hlo.loops_note(loops[1:2]) == "" and hlo.loops_note(None) == ""


def test_summarize_trace_unions_overlapping_events_per_process():
    ev = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}},
          {"ph": "X", "pid": 1, "ts": 0.0, "dur": 10.0}, {"ph": "X", "pid": 1, "ts": 5.0, "dur": 10.0},
          {"ph": "X", "pid": 1, "ts": 100.0, "dur": 20.0}, {"ph": "X", "pid": 2, "ts": 0.0, "dur": 1.0},
          {"ph": "M", "pid": 2, "name": "thread_name", "args": {"name": "t"}}]
    out = hlo.summarize_trace(ev)
    gpu = out["/device:GPU:0"]
    assert gpu["events"] == 3 and gpu["busy_ms"] == pytest.approx(0.035) and gpu["span_ms"] == pytest.approx(0.12)
    assert out["2"]["events"] == 1  # a process without a name keeps its pid
    assert gpu["top"] == [["?", 3, pytest.approx(0.04)]]  # unnamed events, 3 of them, 40 us in all


def test_profile_call_keeps_the_perfetto_trace_and_summarises_it(tmp_path):
    prof = hlo.profile_call(jax.jit(lambda x: jnp.tanh(x) * 2.0), (jnp.ones((8, 8)),), str(tmp_path / "p"))
    host = [v for k, v in prof.items() if "CPU" in k]
    assert host and host[0]["events"] > 0 and 0 < host[0]["busy_ms"] <= host[0]["span_ms"] + 1e-9
    kept = [os.path.join(d, n) for d, _, names in os.walk(tmp_path / "p") for n in names]
    assert kept and all(p.endswith("perfetto_trace.json.gz") for p in kept)


# --------------------------------------------------------------------------- end to end

@pytest.mark.slow
def test_train_on_the_toy_records_rates_and_latest(tmp_path):
    """train on point_mass (and a task that does not exist, recorded while point_mass is measured):
    the row's keys and ratio, the tables and latest.json."""
    from experiments.bench.cli import main

    out = str(tmp_path)
    main(["train", "tasks=point_mass,no_such_task", f"out={out}", *TINY_TRAIN])
    with open(os.path.join(out, "cpu-throughput.json")) as f:
        doc = json.load(f)
    assert doc["device"] == jax.devices()[0].device_kind and doc["jax_version"] == jax.__version__ and doc["date"]
    row = doc["train"]["point_mass"]
    assert "error" not in row, row.get("error")
    assert row["batch"] == 8 and row["sequential_env_steps"] == 2 * 32 // 4
    assert row["ratio"] == pytest.approx(row["train_sps"] / row["raw_sps"])
    assert row["raw_sps"] > 0 and row["train_sps"] > 0 and row["nan_runs"] == 0 and row["compiles_in_steady_calls"] == 0
    assert "unknown task" in doc["train"]["no_such_task"]["error"]
    md = open(os.path.join(out, "cpu-throughput.md")).read()
    assert "| point_mass | mmpo | 2 x 4 = 8 |" in md and "an iteration's halves" not in md
    with open(os.path.join(out, "latest.json")) as f:
        summary = json.load(f)
    assert summary["tasks"]["point_mass"]["train_sps"] == row["train_sps"]
    assert len(common.COMPILES) > 0  # the compile counter sees XLA compiles
