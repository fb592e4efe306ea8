"""experiments.bench's throughput modes at tiny sizes on CPU: train (keys, ratio, merged results
file, latest.json, a failing task recorded while the others go on), ours_ppo, the brax PPO
configuration and the jax.device_put_replicated shim, the time budget, the sweep command."""

import json
import os

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import bench
from mmpo_jax import envs

TINY_TRAIN = ["runs=2", "num_envs=4", "steps_per_iter=32", "minibatch_size=16", "epochs=1", "iterations=2",
              "repeats=1", "total_steps=1024"]
TINY_PPO = ["ppo_task=point_mass", "ppo_envs=4", "ppo_unroll=8", "ppo_minibatches=2", "ppo_batch=2", "ppo_epochs=1",
            "ppo_iterations=2", "repeats=1"]
TRAIN_KEYS = ("raw_sps", "train_sps", "ratio", "batch", "compile_s", "step_latency_ms", "raw_compile_s",
              "train_first_call_s", "train_steady_s")


def _load(out):
    with open(os.path.join(out, "cpu-throughput.json")) as f:
        return json.load(f)


def test_train_and_ours_ppo_merge_into_one_file(tmp_path):
    out = str(tmp_path)
    bench.main(["train", "tasks=point_mass,no_such_task", f"out={out}", *TINY_TRAIN])
    doc = _load(out)
    assert doc["device"] == jax.devices()[0].device_kind and doc["jax_version"] == jax.__version__
    assert doc["date"]
    row = doc["train"]["point_mass"]
    for k in TRAIN_KEYS:
        assert k in row, k
    assert row["batch"] == 8 and row["sequential_env_steps"] == 2 * 32 // 4
    assert row["ratio"] == pytest.approx(row["train_sps"] / row["raw_sps"])
    assert row["raw_sps"] > 0 and row["train_sps"] > 0 and row["nan_runs"] == 0
    assert row["compiles_in_steady_calls"] == 0
    assert "error" not in row
    assert "unknown task" in doc["train"]["no_such_task"]["error"]  # recorded, point_mass still measured

    bench.main(["ours_ppo", f"out={out}", *TINY_PPO])
    doc2 = _load(out)
    assert doc2["train"]["point_mass"] == row  # merged, not overwritten
    ours = doc2["ours_ppo_same_config"]["point_mass"]
    assert ours["sps"] > 0 and ours["steps_per_iter"] == 32 and ours["minibatch_size"] == 16
    assert ours["time_to_first_chunk_s"] >= ours["compile_s"]
    assert len(doc2["invocations"]) == 2
    with open(os.path.join(out, "latest.json")) as f:
        assert json.load(f) == doc2
    md = open(os.path.join(out, "cpu-throughput.md")).read()
    assert "| point_mass | mmpo | 2 x 4 = 8 |" in md and "ours_ppo_same_config" in md
    assert len(bench._COMPILES) > 0  # the compile counter sees XLA compiles


def test_train_pipelined_compiles_and_max_seconds(tmp_path):
    out = str(tmp_path)
    bench.main(["train", "tasks=point_mass", "compile_workers=1", f"out={out}", *TINY_TRAIN])
    row = _load(out)["train"]["point_mass"]
    assert row["compile_workers"] == 1 and row["train_sps"] > 0 and "background_compiles" in row
    # max_seconds already spent: nothing new starts, the skip is noted
    bench.main(["train", "tasks=inverted_pendulum", "max_seconds=1e-9", f"out={out}", *TINY_TRAIN])
    doc = _load(out)
    assert "inverted_pendulum" not in doc["train"]
    assert any("skipped by max_seconds" in n for n in doc["invocations"][-1]["notes"])


def test_budget():
    b = bench.Budget(max_seconds=100.0)
    assert b.allows("x")
    b.longest["x"] = 1000.0  # the longest measurement of this kind would pass the limit
    assert not b.allows("x") and b.allows("y")
    assert bench.Budget(max_seconds=0).allows("x")  # 0 = no limit


def test_device_put_replicated_shim(monkeypatch):
    tree = {"a": jnp.arange(3.0), "b": 0, "c": (jnp.ones((2, 2)),)}
    devices = jax.local_devices()[:1]
    rep = bench._device_put_replicated(tree, devices)
    assert rep["a"].shape == (1, 3) and rep["b"].shape == (1,) and rep["c"][0].shape == (1, 2, 2)
    np.testing.assert_array_equal(np.asarray(rep["a"][0]), np.arange(3.0))
    # the layout brax's pmapped functions (axis 'i') give back: feeding it again must not recompile
    f = jax.pmap(lambda t: jax.tree.map(lambda v: v + 1, t), axis_name="i")
    out = f(rep)
    assert out["a"].sharding == rep["a"].sharding
    assert rep["a"].addressable_shards[0].data.squeeze(0).shape == (3,)  # brax's _unpmap
    monkeypatch.delattr(jax, "device_put_replicated", raising=False)
    assert bench.ensure_device_put_replicated() is True
    assert jax.device_put_replicated is bench._device_put_replicated
    assert bench.ensure_device_put_replicated() is False  # present now: left alone


def test_ppo_configs_match_brax_halfcheetah():
    _, flags = bench.parse_flags(["brax_ppo"])
    cfg = bench.brax_ppo_config(flags)
    assert (cfg["num_envs"], cfg["unroll_length"], cfg["num_minibatches"], cfg["batch_size"],
            cfg["num_updates_per_batch"]) == (2048, 20, 32, 512, 8)
    assert cfg["normalize_observations"] and cfg["reward_scaling"] == 1.0 and cfg["episode_length"] == 1000
    assert cfg["num_evals"] == 3 and cfg["run_evals"]
    assert cfg["num_timesteps"] == 2 * 512 * 20 * 32  # one training step in each of the 2 epochs
    static = bench.ours_ppo_static(flags, "halfcheetah")
    assert (static.algo, static.num_envs, static.steps_per_iter, static.minibatch_size, static.epochs) == \
        ("ppo", 2048, 512 * 32 * 20, 512 * 20, 8)  # one brax training step: 160 steps per env
    assert static.normalize_obs and not static.scale_reward and static.rollout_length == 160


def test_sweep_command_and_flags():
    _, flags = bench.parse_flags(["table3_4", "total_steps=1e5", "num_envs=32", "sweep_args=epochs=2;progress=off"])
    cmd = bench.sweep_command(flags, "hopper", "/tmp/x")
    assert cmd[1:3] == ["-m", "experiments.sweep"]
    assert {"preset=table3.4", "env=hopper", "total_steps=100000", "num_envs=32", "seeds=6", "out=/tmp/x",
            "epochs=2"} <= set(cmd)
    with pytest.raises(SystemExit):
        bench.parse_flags(["train", "bogus=1"])


def test_procs_children_compile_together_and_time_alone(tmp_path):
    """procs=2: two child processes, their rows merged into one file; every timing window is disjoint
    from the other child's (the device lock), and both compiled before either timed (the barrier)."""
    out = str(tmp_path)
    bench.main(["raw", "tasks=point_mass,point_mass", "batches=2,1", "steps=5", "repeats=1", "procs=2",
                f"out={out}"])
    (path,) = [p for p in os.listdir(out) if p.endswith(".json")]
    with open(os.path.join(out, path)) as f:
        rows = json.load(f)["results"]
    assert len(rows) == 4 and all("error" not in r for r in rows)
    assert all(r["procs_child_returncode"] == 0 and "timed alone" in r["compile_note"] for r in rows)
    windows = sorted(r["device_window"] for r in rows)
    for (a0, a1), (b0, b1) in zip(windows, windows[1:]):
        assert a1 <= b0  # no two measurements on the device at once
    (sync,) = [p for p in os.listdir(out) if p.startswith(".procs-")]
    marks = os.listdir(os.path.join(out, sync))
    assert {"compiled-0", "compiled-1", "timed-0", "timed-1", "exited-0", "exited-1"} <= set(marks)
    # turns go in child order (rows merge child by child): child 0 timed everything before child 1
    assert max(r["device_window"][1] for r in rows[:2]) <= min(r["device_window"][0] for r in rows[2:])


def test_procs_train_children_print_and_merge_their_rows(tmp_path):
    """train with procs=2: each child compiles its task, times it on its turn, prints its row (wall
    time included) and exits 0; the parent merges both rows."""
    out = str(tmp_path)
    bench.main(["train", "tasks=point_mass,point_mass", "procs=2", f"out={out}", *TINY_TRAIN])
    rows = _load(out)["train"]
    assert rows["point_mass"]["wall_s"] > 0 and rows["point_mass"]["train_sps"] > 0
    (sync,) = [p for p in os.listdir(out) if p.startswith(".procs-")]
    logs = [open(os.path.join(out, sync, f"w{i}.log")).read() for i in range(2)]
    assert all("Traceback" not in log and "train point_mass" in log for log in logs)


def test_procs_children_end_before_the_parent_so_it_can_merge():
    """A child's hard_seconds is the parent's less CHILD_MARGIN_S (given once): a call cut by it
    still merges the rows its children finished (H200, 2026-12-20: parent and children used to
    stop together at 210 s, and the merged file held none of the finished IP row)."""
    words = ["train", "tasks=a,b", "hard_seconds=210", "max_seconds=180", "procs=2"]
    child = bench.child_words("train", words, ["a"], "/o", "/s", 2, 0, 210.0)
    assert [w for w in child if w.startswith("hard_seconds=")] == [f"hard_seconds={210 - bench.CHILD_MARGIN_S:g}"]
    assert "max_seconds=180" in child and "tasks=a" in child and "procs=1" in child
    free = bench.child_words("train", ["train", "tasks=a,b", "procs=2"], ["b"], "/o", "/s", 2, 1, 0.0)
    assert "hard_seconds=0" in free


def test_table3_4_mode_runs_a_sweep_and_keeps_its_row_when_rechecked(tmp_path):
    """table3_4 end to end on the toy (a sweep subprocess per task): wall, compile and run times are
    recorded; a second call on the same runs_dir finds the work done and keeps the first call's
    measured row and total instead of overwriting them with its own ~0 s recheck."""
    out, runs = str(tmp_path / "out"), str(tmp_path / "runs")
    words = ["table3_4", "tasks=point_mass", "total_steps=4096", "seeds=1", "num_envs=4", "mps=1",
             f"runs_dir={runs}", "sweep_args=eval_episodes=2;steps_per_iter=256;minibatch_size=64", f"out={out}"]
    bench.main(words)
    first = _load(out)["table3_4"]
    row = first["point_mass"]
    assert row["returncode"] == 0 and row["compile_s"] > 0 and row["run_s"] > 0 and "resumed" not in row
    assert first["_total"]["tasks_done"] == 1 and not first["_total"]["resumed_tasks"]
    assert not first["_total"]["mps"]  # no MPS daemon on a CPU machine: noted, plain processes
    bench.main(words)
    second = _load(out)["table3_4"]
    assert second["point_mass"] == first["point_mass"] and second["_total"] == first["_total"]
    log = open(os.path.join(out, "table3_4-logs", "point_mass.log")).read()
    assert "already finished" in log  # the second call did run the sweep, which found nothing to do


def test_raw_disable_variants_and_bad_name(tmp_path, capsys):
    """disable=none,constraint: one row per variant with the MJX disable bit set; a bad name exits 2."""
    out = str(tmp_path)
    bench.main(["raw", "tasks=inverted_pendulum", "batches=2", "steps=3", "repeats=1",
                "disable=none,constraint", f"out={out}"])
    (path,) = [p for p in os.listdir(out) if p.endswith(".json")]
    with open(os.path.join(out, path)) as f:
        rows = {r["disable"]: r for r in json.load(f)["results"]}
    from mujoco import mjx

    assert set(rows) == {"none", "constraint"}
    assert rows["constraint"]["opt"]["disableflags"] & int(mjx.DisableBit.CONSTRAINT)
    assert not rows["none"]["opt"]["disableflags"] & int(mjx.DisableBit.CONSTRAINT)
    assert all(r["steps_per_s"] > 0 for r in rows.values())
    import subprocess
    import sys

    bad = subprocess.run([sys.executable, "-m", "experiments.bench", "raw", "tasks=inverted_pendulum",
                          "disable=nope", f"out={out}/bad"], capture_output=True, text=True, timeout=300)
    assert bad.returncode == 2 and "bad disable='nope'" in bad.stderr


def test_protocol_jobs_queue_table3_4_first_then_one_sweep_per_preset_task_and_group():
    _, flags = bench.parse_flags(["table3_4", "tasks=swimmer,hopper", "presets=table3.4,fig3.6,fig4.2",
                                  "total_steps=4096"])
    jobs = bench.protocol_jobs(flags, "/r")
    keys = [j["key"] for j in jobs]
    assert keys == ["swimmer", "hopper",
                    "fig3.6/swimmer/mmpo", "fig3.6/swimmer/trpo", "fig3.6/swimmer/ppo",
                    "fig3.6/hopper/mmpo", "fig3.6/hopper/trpo", "fig3.6/hopper/ppo",
                    "fig4.2/hopper/fppo"]  # fig4.2 has no swimmer
    assert [j["section"] for j in jobs] == ["table3_4"] * 2 + ["presets"] * 7
    last = jobs[-1]
    assert last["out"] == os.path.join("/r", "fig4.2", "hopper__fppo")
    assert {"preset=fig4.2", "env=hopper", "algo=fppo", f"out={last['out']}"} <= set(last["cmd"])
    assert jobs[0]["out"] == os.path.join("/r", "swimmer") and "preset=table3.4" in jobs[0]["cmd"]
    _, bad = bench.parse_flags(["table3_4", "presets=table3.4,fig9"])
    with pytest.raises(SystemExit, match="fig9"):
        bench.protocol_jobs(bad, "/r")
    # an entry P@T1+T2 runs P on its own tasks
    _, own = bench.parse_flags(["table3_4", "tasks=swimmer", "presets=fig3.6,fig4.2@reacher+hopper"])
    assert [j["key"] for j in bench.protocol_jobs(own, "/r")] == [
        "fig3.6/swimmer/mmpo", "fig3.6/swimmer/trpo", "fig3.6/swimmer/ppo", "fig4.2/reacher/fppo", "fig4.2/hopper/fppo"]
    _, toy = bench.parse_flags(["table3_4", "presets=table3.3@point_mass"])
    assert [j["key"] for j in bench.protocol_jobs(toy, "/r")] == ["table3.3/point_mass/mmpo"]
    for entry in ("fig4.2@hoper", "fig4.2@"):
        _, bad = bench.parse_flags(["table3_4", f"presets={entry}"])
        with pytest.raises(SystemExit, match="bad task.*valid tasks"):
            bench.protocol_jobs(bad, "/r")


class _Doc:
    def __init__(self, doc=None):
        self.doc = doc or {}

    def set(self, section, key, entry):
        self.doc.setdefault(section, {})[key] = entry


def test_table3_4_total_is_measured_only_when_every_task_ran_in_this_call():
    from mmpo_jax import envs

    _, flags = bench.parse_flags(["table3_4", "total_steps=1e6"])
    row = {"wall_s": 100.0, "run_s": 80.0, "projected_wall_s": 100.0}
    jobs = [{"section": "table3_4", "key": t, "task": t} for t in envs.NAMES]
    fresh = [(j, dict(row, task=j["task"]), False) for j in jobs]
    doc = _Doc()
    bench._set_table3_4_total(flags, doc, fresh, 7, 7, 10 ** 6, 400.0, True, "/r")
    assert doc.doc["table3_4"]["_total"]["measured"] and doc.doc["table3_4"]["_total"]["table3_4_wall_s"] == 400.0
    mixed = [(j, r, i < 6) for i, (j, r, _) in enumerate(fresh)]  # six finished by an earlier call
    doc = _Doc()
    bench._set_table3_4_total(flags, doc, mixed, 7, 7, 10 ** 6, 120.0, True, "/r")
    total = doc.doc["table3_4"]["_total"]
    assert not total["measured"] and len(total["resumed_tasks"]) == 6 and "earlier call" in total["note"]
    earlier = {"table3_4": {"_total": {"table3_4_wall_s": 404.0, "measured": True}}}
    doc = _Doc(earlier)
    bench._set_table3_4_total(flags, doc, [(j, r, True) for j, r, _ in fresh], 7, 7, 10 ** 6, 4.0, True, "/r")
    assert doc.doc["table3_4"]["_total"] == {"table3_4_wall_s": 404.0, "measured": True}  # kept, not 4 s


def test_table3_4_total_over_calls_adds_the_walls_of_the_calls_a_resume_continues():
    """A protocol run split over calls (max_seconds, then a resume on the same runs_dir): the resumed
    call's total is the sum of the chain's walls, measured over 2 calls; a call killed before it wrote
    its wall, or another protocol in between, breaks the chain and nothing is summed."""
    from mmpo_jax import envs

    _, flags = bench.parse_flags(["table3_4", "total_steps=1e6", "num_envs=16"])
    row = {"wall_s": 100.0, "run_s": 80.0, "projected_wall_s": 100.0}
    jobs = [{"section": "table3_4", "key": t, "task": t} for t in envs.NAMES]
    first = [(j, dict(row, task=j["task"]), False) for j in jobs[:4]]  # three interrupted, not done
    second = [(j, r, True) for j, r, _ in first] + [
        (j, dict(row, task=j["task"], resumed=["resumed from checkpoint at iteration 305/488"]), False)
        for j in jobs[4:]]

    def protocol(doc, walls, runs="/r", fl=flags):
        for parts, wall in walls:
            bench._set_table3_4_total(fl, doc, parts, 7, 7, 10 ** 6, wall, True, runs,
                                      call=bench._start_call(doc, fl, runs))
        return doc.doc["table3_4"]["_total"]

    total = protocol(_Doc(), [(first, 560.0), (second, 150.0)])
    assert total["measured"] and total["table3_4_wall_s"] == 710.0 and total["calls"] == 2
    assert total["earlier_calls_wall_s"] == 560.0 and "upper bound" in total["note"]
    doc = _Doc()
    bench._start_call(doc, flags, "/r")  # a call killed before its total: its wall is unknown
    total = protocol(doc, [(second, 150.0)])
    assert not total["measured"] and "calls" not in total and "earlier call" in total["note"]
    assert total["table3_4_wall_s"] is None and total["wall_lower_bound_s"] == 150.0  # no figure, a bound
    doc = _Doc()  # the same kill after max_seconds had recorded the wall: the chain holds
    bench._record_call_wall(doc, bench._start_call(doc, flags, "/r"), 545.0, False)
    total = protocol(doc, [(second, 150.0)])
    assert total["measured"] and total["table3_4_wall_s"] == 695.0 and total["calls"] == 2
    doc = _Doc()
    protocol(doc, [(first, 560.0)])
    _, other = bench.parse_flags(["table3_4", "total_steps=1e6", "num_envs=64"])
    protocol(doc, [(first, 300.0)], fl=other)  # another protocol run on the same runs_dir in between
    total = protocol(doc, [(second, 150.0)])
    assert not total["measured"] and "calls" not in total and total["table3_4_wall_s"] is None
    assert [c["wall_s"] for c in doc.doc["table3_4"]["_calls"]["calls"]] == [560.0, 300.0, 150.0]


def test_table3_4_stop_signals_every_sweep_at_once_and_records_the_wall_first(tmp_path):
    """At max_seconds every running sweep gets SIGTERM before any is waited for (their shutdowns
    overlap), and the call's wall and resumed flag are on record before the shutdowns."""
    import sys

    child = ("import signal, sys, time\n"
             "def stop(*_):\n"
             "    print('term', time.time(), flush=True); time.sleep(1.0); print('exit', time.time(), flush=True)\n"
             "    sys.exit(1)\n"
             "signal.signal(signal.SIGTERM, stop)\n"
             "print('[x/mmpo] resumed from checkpoint at iteration 3/9', flush=True)\n"
             "time.sleep(120)\n")
    jobs = [{"section": "table3_4", "key": t, "task": t, "out": str(tmp_path / t), "cmd": [sys.executable, "-c", child]}
            for t in ("swimmer", "hopper")]
    _, flags = bench.parse_flags(["table3_4", "max_seconds=2", "total_steps=1e6"])
    os.makedirs(tmp_path / "logs")
    doc = _Doc()
    bench._table3_4_loop(flags, doc, bench.Budget(2.0), jobs, 2, 10 ** 6, str(tmp_path / "runs"),
                         str(tmp_path / "logs"), dict(os.environ), False)
    times = {}
    for t in ("swimmer", "hopper"):
        with open(tmp_path / "logs" / f"{t}.log") as f:
            times[t] = {w.split()[0]: float(w.split()[1]) for w in f.read().splitlines() if w[:4] in ("term", "exit")}
    assert max(v["term"] for v in times.values()) < min(v["exit"] for v in times.values()), times
    assert all("killed at max_seconds" in doc.doc["table3_4"][t]["error"] for t in ("swimmer", "hopper"))
    (call,) = doc.doc["table3_4"]["_calls"]["calls"]
    assert call["wall_s"] >= 2.0 and call["resumed"] is True  # the killed sweeps had resumed


def test_mps_replaces_a_stale_daemon_that_fails_a_client_once(tmp_path, monkeypatch):
    """start_mps with a fake nvidia-cuda-mps-control on PATH: a daemon left by a killed call (the
    '-d' start fails) that a client cannot use is quit and started afresh once; a fresh daemon that
    fails, or a replacement that fails too, gives up and the sweeps time-slice."""
    bin_dir, state = tmp_path / "bin", tmp_path / "state"
    bin_dir.mkdir()
    exe = bin_dir / "nvidia-cuda-mps-control"
    exe.write_text("#!/bin/sh\n"
                   f"S={state}\n"
                   'if [ "$1" = -d ]; then echo start >> $S.log; [ -e $S ] && exit 1; touch $S; exit 0; fi\n'
                   'read cmd; echo "$cmd" >> $S.log; [ "$cmd" = quit ] && rm -f $S; exit 0\n')
    exe.chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_dir}{os.pathsep}{os.environ['PATH']}")

    def run(stale, answers):
        state.touch() if stale else state.unlink(missing_ok=True)
        open(f"{state}.log", "w").close()
        replies = iter(answers)
        monkeypatch.setattr(bench, "_mps_client_failure", lambda env: next(replies))
        extra, msg = bench.start_mps(str(tmp_path / "root"))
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


def test_train_split_times_collect_and_update_apart(tmp_path):
    out = str(tmp_path)
    bench.main(["train", "tasks=point_mass", "split=1", "profile=1", f"out={out}", *TINY_TRAIN])
    row = _load(out)["train"]["point_mass"]
    assert "error" not in row, row.get("error")
    assert row["split_collect_s"] > 0 and row["split_update_s"] > 0 and row["split_iteration_s"] > 0
    assert row["split_rollout_s"] > 0 and row["split_from_steady_states"] is True
    assert row["split_raw_from_steady_step_ms"] > 0
    assert row["split_rollout_kernels"]["fusions"] > 0 and row["split_raw_kernels"]["fusions"] > 0
    assert row["split_update_share"] == pytest.approx(
        row["split_update_s"] / (row["split_collect_s"] + row["split_update_s"]))
    k = row["split_update_kernels"]
    assert k["fusions"] > 0 and k["while_loops"] >= 2  # the epoch scan and the minibatch scan
    assert 0 < k["step_fusions"] < k["fusions"]  # the minibatch step's own kernels
    prof = row["train_profile"]
    assert "error" not in prof, prof
    host = [v for k, v in prof.items() if "CPU" in k]
    assert host and host[0]["events"] > 0 and 0 < host[0]["busy_ms"] <= host[0]["span_ms"] + 1e-9
    assert host[0]["top"] and all(count >= 1 and ms >= 0 for _, count, ms in host[0]["top"])
    raw_prof = row["raw_profile"]
    assert "error" not in raw_prof, raw_prof
    assert any("CPU" in k and v["events"] > 0 for k, v in raw_prof.items())
    assert os.path.isdir(os.path.join(out, "profile-point_mass"))
    md = open(os.path.join(out, "cpu-throughput.md")).read()
    assert "an iteration's halves" in md and "| point_mass |" in md.split("an iteration's halves")[1]


def test_hlo_kernel_count_counts_fusions_of_an_update():
    f = jax.jit(lambda x, y: jnp.tanh(x @ y) * 2.0 + jnp.exp(x).sum())
    k = bench.hlo_kernel_count(f.lower(jnp.ones((4, 4)), jnp.ones((4, 4))).compile())
    assert k["fusions"] >= 1 and k["while_loops"] == 0 and k["step_fusions"] == -1


def test_hlo_kernel_count_finds_the_kernels_of_the_loop_with_most_trips():
    def f(x):
        inner = lambda c, _: (jnp.tanh(c) * 2.0 + jnp.exp(c).sum(), None)  # noqa: E731
        outer = lambda c, _: (jax.lax.scan(inner, jnp.sin(c), None, length=7)[0] * 3.0, None)  # noqa: E731
        return jax.lax.scan(outer, x, None, length=3)[0]

    k = bench.hlo_kernel_count(jax.jit(f).lower(jnp.ones((4, 4))).compile())
    assert k["while_loops"] == 2 and 1 <= k["step_fusions"] < k["fusions"]


def test_summarize_trace_unions_overlapping_events_per_process():
    ev = [{"ph": "M", "pid": 1, "name": "process_name", "args": {"name": "/device:GPU:0"}},
          {"ph": "X", "pid": 1, "ts": 0.0, "dur": 10.0}, {"ph": "X", "pid": 1, "ts": 5.0, "dur": 10.0},
          {"ph": "X", "pid": 1, "ts": 100.0, "dur": 20.0}, {"ph": "X", "pid": 2, "ts": 0.0, "dur": 1.0},
          {"ph": "M", "pid": 2, "name": "thread_name", "args": {"name": "t"}}]
    out = bench.summarize_trace(ev)
    gpu = out["/device:GPU:0"]
    assert gpu["events"] == 3 and gpu["busy_ms"] == pytest.approx(0.035) and gpu["span_ms"] == pytest.approx(0.12)
    assert out["2"]["events"] == 1  # a process without a name keeps its pid
    assert gpu["top"] == [["?", 3, pytest.approx(0.04)]]  # unnamed events, 3 of them, 40 us in all


def test_cholesky_flag_is_checked_and_recorded(tmp_path, monkeypatch):
    monkeypatch.delenv(envs.CHOLESKY_ENV_VAR, raising=False)
    with pytest.raises(SystemExit, match="bad cholesky='lapack'"):
        bench.main(["raw", "tasks=point_mass", "cholesky=lapack", f"out={tmp_path}"])
    monkeypatch.setenv(envs.CHOLESKY_ENV_VAR, "jax")  # restored after the test (main sets it)
    bench.main(["raw", "tasks=point_mass", "batches=1", "steps=2", "repeats=1", "cholesky=unrolled", f"out={tmp_path}"])
    (path,) = [p for p in os.listdir(tmp_path) if p.endswith(".json") and p != "latest.json"]
    with open(os.path.join(tmp_path, path)) as f:
        assert json.load(f)["env"]["cholesky"] == "unrolled"
    monkeypatch.delenv(envs.CHOLESKY_ENV_VAR)
    bench.main(["raw", "tasks=point_mass", "batches=1", "steps=2", "repeats=1", f"out={tmp_path}", "tag=d"])
    (path,) = [p for p in os.listdir(tmp_path) if p.endswith("-d.json")]
    with open(os.path.join(tmp_path, path)) as f:
        assert json.load(f)["env"]["cholesky"].startswith("per task")  # `default` leaves it to envs
    assert envs.CHOLESKY_ENV_VAR not in os.environ


def test_cholesky_mode_compares_the_two_factorisations_against_a_perturbation(tmp_path):
    with pytest.raises(SystemExit, match="point_mass"):
        bench.main(["cholesky", "tasks=point_mass", f"out={tmp_path}"])
    bench.main(["cholesky", "tasks=inverted_pendulum", "batch=2", "steps=40", "repeats=1", f"out={tmp_path}"])
    (path,) = [p for p in os.listdir(tmp_path) if p.endswith("-cholesky.json")]
    with open(os.path.join(tmp_path, path)) as f:
        base, unrolled, nudged = json.load(f)["results"]
    assert (base["cholesky"], unrolled["cholesky"], nudged["cholesky"]) == ("jax", "unrolled", "jax")
    assert base["opt"]["cholesky"] == "jax" and unrolled["opt"]["cholesky"] == "unrolled"
    assert unrolled["max_abs_dq"] < 1e-4 and unrolled["max_abs_dreturn"] < 1e-3
    assert nudged["perturb"] == 1e-6 and nudged["max_abs_dq"] > 0.0 and not nudged["bit_identical"]
    md = open(os.path.join(tmp_path, path[:-5] + ".md")).read()
    assert "| inverted_pendulum | unrolled | same |" in md and "| +1e-06 |" in md


def test_loops_note_names_the_loops_that_hold_async_copies():
    """The train table's note: loops with async starts by trip count (host-driven on a GPU); none -> ''."""
    loops = [{"trips": 32, "fusions": 57, "async_starts": 2, "nested_loops": 0},
             {"trips": 128, "fusions": 63, "async_starts": 0, "nested_loops": 1},
             {"trips": None, "fusions": 9, "async_starts": 1, "nested_loops": 0}]
    assert bench._loops_note(loops) == "async copies in the loops of 32 trips, ? trips"
    assert bench._loops_note(loops[1:2]) == "" and bench._loops_note(None) == ""


def test_random_actions_uniform_and_clipped_normal():
    """raw_actions: uniform fills [-1, 1] evenly; normal is clip(N(0, 1)): about 31.7% on the bounds."""
    key = jax.random.PRNGKey(0)
    u = np.asarray(bench.random_actions(key, (20000, 3), "uniform"))
    n = np.asarray(bench.random_actions(key, (20000, 3), "normal"))
    assert u.min() >= -1.0 and u.max() <= 1.0 and abs(np.mean(np.abs(u)) - 0.5) < 0.01
    assert n.min() == -1.0 and n.max() == 1.0 and abs(np.mean(np.abs(n) == 1.0) - 0.317) < 0.01


def test_solver_mode_replays_trained_policy_actions(tmp_path, monkeypatch):
    """solver_actions=policy: every setting replays one recorded action sequence of an MMPO policy
    (in [-1, 1], [steps, batch, A]); the library default's row is compared with brax's. (0 training
    iterations here: the initial policy, to keep the test short; trainer.run is tested elsewhere.)
    The real policy_actions runs once, wrapped to keep what it returned."""
    recorded, real = [], bench.policy_actions

    def spy(*args):
        recorded.append((args, real(*args)))
        return recorded[-1][1]

    monkeypatch.setattr(bench, "policy_actions", spy)
    bench.main(["solver", "tasks=inverted_pendulum", "batch=4", "steps=6", "repeats=1", "ls_iterations=8",
                "solver_actions=policy", "solver_train_iters=0", f"out={tmp_path}"])
    [(args, acts)] = recorded
    assert args == ("inverted_pendulum", 4, 6, 0, 0)
    assert acts.shape == (6, 4, 1) and np.all(np.abs(acts) <= 1.0) and np.std(acts) > 0
    doc = json.loads(next(tmp_path.glob("*.json")).read_text())
    rows = doc["results"]
    assert [r["actions"] for r in rows] == ["policy", "policy"]
    assert rows[1]["opt"]["ls_iterations"] == 8 and "max_abs_dq" in rows[1]
    assert "policy (0 it.)" in next(tmp_path.glob("*.md")).read_text()


def test_train_rows_take_one_solver_iterations_value():
    """train's env (and so its raw peer) gets `solver_iterations`; a list is an error naming it."""
    _, flags = bench.parse_flags(["train", "solver_iterations=2", "tasks=inverted_pendulum"])
    static = bench.train_static(flags, "inverted_pendulum")
    assert bench._train_row(flags, static)["solver_iterations"] == 2
    _, flags = bench.parse_flags(["train"])  # the library's per-task default (envs.DEFAULT_SOLVER_ITERATIONS)
    assert bench._train_row(flags, bench.train_static(flags, "inverted_pendulum"))["solver_iterations"] == "default"
    _, flags = bench.parse_flags(["train", "solver_iterations=brax"])
    assert bench._train_row(flags, bench.train_static(flags, "inverted_pendulum"))["solver_iterations"] is None
    assert bench._ints_or_default("brax,default,3", "solver_iterations") == [None, "default", 3]
    assert bench._ints_or_default("brax,default,3") == [None, None, 3]  # ls_iterations: its default is 8
    _, flags = bench.parse_flags(["train", "solver_iterations=1,2"])
    with pytest.raises(SystemExit, match="one solver_iterations value.*'1,2'"):
        bench._train_row(flags, bench.train_static(flags, "inverted_pendulum"))
