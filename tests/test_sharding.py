"""mmpo_jax.sharding and the sharded sweep.

Pure pieces (padding, host split, merge of host parts, distributed=auto detection, CLI keys) are
tested here on the default single CPU device. The sharded sweeps need several devices, and
XLA_FLAGS=--xla_force_host_platform_device_count=4 only takes effect before jax starts, so one
child process (this file run as a script) does all of them on 4 CPU devices and the tests read its
run directories and facts.json:
  ref     devices=1: 2 grid points x 3 seeds = 6 runs in one unsharded program
  shard   devices=all: the 6 runs padded to 8, 2 per device
  resume  devices=all, interrupted after the first checkpoint, then the same command again
  hosts   two simulated processes (MMPO_SWEEP_PROCESS=1/2, then 0/2): runs 3..5 and 0..2, each
          sharded over 3 devices; process 0 merges the host parts
Tolerance (measured on CPU, jax 0.10.2): sharded vs devices=1 is not bit-identical but within float32
rounding: returns, episode counts, evaluation returns, NaN flags and the ramp shares are identical;
entropy, kl and the surrogate/value losses differ by at most 2.4e-7 absolute (the partitioned
executable rounds a few reductions differently; shard_map gives the same numbers as jit). TOL
allows 1e-6 + 1e-4 relative. The same sharded program interrupted and resumed is bit-identical.
"""

import json
import os
import subprocess
import sys
import time

import numpy as np
import pytest

from experiments import runner, sweep
from experiments.files import load_npz
from mmpo_jax import sharding
from tests import toy

pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

TINY = toy.SWEEP + ["progress=on", "lr=3e-4,1e-3", "seeds=3"]  # tests/toy.py's tiny sweep, 2 x 3 runs
TOL = dict(rtol=1e-4, atol=1e-6)  # sharded vs devices=1: float32 rounding (seen: |diff| <= 2.4e-7)


# ------------------------------------------------------------------------------------ pure parts

def test_pad_repeats_real_runs_and_unpad_slices_them_off():
    np.testing.assert_array_equal(sharding.pad_index(6, 4), [0, 1, 2, 3, 4, 5, 0, 1])
    np.testing.assert_array_equal(sharding.pad_index(5, 4), [0, 1, 2, 3, 4, 0, 1, 2])
    np.testing.assert_array_equal(sharding.pad_index(8, 4), np.arange(8))
    np.testing.assert_array_equal(sharding.pad_index(1, 3), [0, 0, 0])
    tree = {"a": np.arange(5.0), "b": np.arange(10).reshape(5, 2)}
    p = sharding.pad(tree, 4)
    assert p["a"].shape == (8,) and p["b"].shape == (8, 2)
    np.testing.assert_array_equal(p["a"][5:], [0.0, 1.0, 2.0])  # copies of real runs, not zeros/NaN
    back = sharding.unpad(p, 5)
    for k in tree:
        np.testing.assert_array_equal(back[k], tree[k])
    assert sharding.pad(tree, 5) is tree
    with pytest.raises(ValueError):
        sharding.pad({"a": np.zeros(3), "b": np.zeros(4)}, 2)


def test_split_runs_covers_every_run_once():
    for n in (1, 2, 5, 6, 7, 12):
        for count in (1, 2, 3, 4):
            blocks = [sharding.split_runs(n, i, count) for i in range(count)]
            assert [i for b in blocks for i in b] == list(range(n))
            assert max(map(len, blocks)) - min(map(len, blocks)) <= 1
    assert sharding.split_runs(6, 1, 2) == range(3, 6)
    with pytest.raises(ValueError):
        sharding.split_runs(6, 2, 2)


def test_merge_host_parts_orders_runs_and_combines_timing():
    C, S, n = 2, 3, 4
    full = np.arange(C * S * n, dtype=np.float32).reshape(C * S, n)
    parts = []
    for i, (steps, secs) in enumerate(((100.0, 2.0), (200.0, 5.0))):
        runs = sharding.split_runs(C * S, i, 2)
        parts.append({"m/x": full[runs.start:runs.stop], "eval/r": full[runs.start:runs.stop, 0],
                      "timing": np.array([1.0 + i, secs, steps, 0.5]), "devices": np.array([3, 1]),
                      "runs": np.asarray(runs)})
    merged = runner.merge_host_parts(parts[::-1], C, S)  # order of the parts does not matter
    np.testing.assert_array_equal(merged["m/x"], full.reshape(C, S, n))
    np.testing.assert_array_equal(merged["eval/r"], full[:, 0].reshape(C, S))
    np.testing.assert_array_equal(merged["timing"], [2.0, 5.0, 300.0, 0.5])
    np.testing.assert_array_equal(merged["devices"], [6, 2])
    assert "runs" not in merged
    with pytest.raises(ValueError, match="expected 0..5"):
        runner.merge_host_parts(parts[:1], C, S)


def test_collectives_found_in_hlo_text():
    assert sharding.collectives("%a = f32[2] add(%x, %y)") == []
    text = "%ar = f32[] all-reduce(%x), replica_groups={}\n%s = (f32[2]) all-gather-start(%y)"
    assert sharding.collectives(text) == ["all-gather", "all-reduce"]


def test_distributed_auto_detection():
    assert not sharding.distributed_requested("auto", {})
    assert sharding.distributed_requested("auto", {"JAX_COORDINATOR_ADDRESS": "h0:1234"})
    assert sharding.distributed_requested("auto", {"SLURM_STEP_NUM_TASKS": "2"})
    assert not sharding.distributed_requested("auto", {"SLURM_STEP_NUM_TASKS": "1", "SLURM_JOB_ID": "7"})
    assert sharding.distributed_requested("auto", {"OMPI_COMM_WORLD_SIZE": "4"})
    assert sharding.distributed_requested("on", {}) and not sharding.distributed_requested("off", {"JAX_COORDINATOR_ADDRESS": "x"})


def test_devices_and_distributed_keys(tmp_path, monkeypatch, capsys):
    s = sweep.parse(["env=point_mass", "out=x"])
    assert s.devices == "all" and s.distributed == "auto"
    s = sweep.parse(["env=point_mass", "devices=2", "distributed=off", "out=x"])
    assert s.devices == 2 and s.distributed == "off"
    # placement keys do not change the run's identity (same default directory, resumable across them)
    assert sweep.parse(["env=point_mass", "devices=1"]).out == sweep.parse(["env=point_mass"]).out
    monkeypatch.chdir(tmp_path)
    for words, msg in ((["devices=0"], "devices='0' is not valid"), (["devices=many"], "devices='many'"),
                       (["distributed=maybe"], "valid choices: auto, on, off")):
        with pytest.raises(SystemExit) as e:
            sweep.main(["env=point_mass", "out=run"] + words)
        assert e.value.code == 2 and msg in capsys.readouterr().err
    # more devices than visible: refused at start, before anything is created
    with pytest.raises(SystemExit) as e:
        sweep.main(["env=point_mass", "out=run", "devices=64"])
    assert e.value.code == 2 and "devices=64 but this process sees" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []
    place = runner.make_placement(sweep.parse(["env=point_mass", "out=x"]), {runner.PROCESS_ENV: "1/2"})
    assert (place.process_index, place.process_count, place.host_name()) == (1, 2, "host1of2")
    assert place.share(6) == range(3, 6)


# --------------------------------------------------------------------- sharded sweeps (child, 4 CPUs)

@pytest.fixture(scope="module")
def child(tmp_path_factory, child_env):
    out = tmp_path_factory.mktemp("sharded")
    # the 4 simulated devices are threads of one process: on a loaded 2-core machine one can reach a
    # collective > 40 s (XLA's default) after the others, which then abort the process; allow 600 s
    flags = os.environ.get("XLA_FLAGS", "") + (" --xla_force_host_platform_device_count=4"
                                               " --xla_cpu_collective_call_terminate_timeout_seconds=600")
    env = child_env({"XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"})  # the cache keys name the flags
    t0 = time.perf_counter()
    p = subprocess.run([sys.executable, os.path.abspath(__file__), str(out)], env=env, capture_output=True,
                       text=True, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:] + p.stderr[-5000:]
    facts = json.load(open(out / "facts.json"))
    facts["child_s"] = time.perf_counter() - t0
    print(f"child process with 4 CPU devices: {facts['child_s']:.1f} s")
    return out, facts


def _metrics(d):
    return load_npz(os.path.join(d, "metrics.npz"))


def _results(d):
    return json.load(open(os.path.join(d, "results.json")))["groups"][0]


def _compare(a, b, exact):
    ma, mb = _metrics(a), _metrics(b)
    assert sorted(ma) == sorted(mb)
    worst = 0.0
    for k in ma:
        assert ma[k].shape == (2, 3, 4), (k, ma[k].shape)
        np.testing.assert_array_equal(np.isnan(ma[k]), np.isnan(mb[k]), err_msg=k)
        if exact:
            np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)
        else:
            np.testing.assert_allclose(ma[k], mb[k], err_msg=k, **TOL)
            ok = np.isfinite(ma[k])
            worst = max(worst, float(np.max(np.abs(ma[k][ok] - mb[k][ok]), initial=0)))
    ra, rb = _results(a), _results(b)
    for k in ("sampled", "mean_action", "nan"):
        if exact:
            assert ra[k] == rb[k], k
        else:
            np.testing.assert_allclose(np.array(ra[k], float), np.array(rb[k], float), err_msg=k, **TOL)
    return worst


@pytest.mark.slow
def test_the_runs_axis_is_really_split(child):
    _, facts = child
    assert facts["devices"] == 4
    h = facts["hlo"]
    assert h["outputs_split"] and h["collectives"] == [], h
    assert h["shard_rows"] == [2, 2, 2, 2]          # 8 padded runs, 2 on each device
    assert facts["control_collectives"] == ["all-reduce"]  # a sum over runs does communicate
    log = facts["logs"]["shard"]
    assert "sharded over 4 devices (2 run(s) per device, 2 padding)" in log, log
    assert "not cleanly split" not in "".join(facts["logs"].values())


@pytest.mark.slow
def test_sharded_sweep_equals_unsharded(child):
    out, facts = child
    worst = _compare(out / "shard", out / "ref", exact=False)
    print(f"sharded vs devices=1: max absolute metric difference {worst:.2e}")
    res = json.load(open(out / "shard" / "results.json"))["groups"][0]
    assert res["timing"]["devices"] == 4 and np.array(res["sampled"]).shape == (2, 3)  # padding sliced off
    assert json.load(open(out / "ref" / "results.json"))["groups"][0]["timing"]["devices"] == 1


@pytest.mark.slow
def test_sharded_resume_equals_uninterrupted(child):
    out, facts = child
    assert "resumed from checkpoint at iteration 2/4" in facts["logs"]["resume"]
    _compare(out / "resume", out / "shard", exact=True)
    # the checkpoint holds the 6 real runs as [configs, seeds, ...], whatever the device count
    assert facts["checkpoint_shape"][:2] == [2, 3]


@pytest.mark.slow
def test_two_simulated_hosts_merge_to_the_whole_sweep(child):
    out, facts = child
    logs = facts["logs"]
    assert "(runs 3..5 of 6), sharded over 3 devices (1 run(s) per device)" in logs["host1"], logs["host1"]
    assert "process 0 merges" in logs["host1"] and not os.path.exists(out / "hosts_after_host1" / "metrics.npz")
    assert "merged the parts of 2 host(s)" in logs["host0"]
    parts = sorted(os.listdir(out / "hosts" / "parts"))
    assert "point_mass__mmpo__host0of2.npz" in parts and "point_mass__mmpo__host1of2.npz" in parts
    _compare(out / "hosts", out / "shard", exact=False)
    assert _results(out / "hosts")["timing"]["hosts"] == 2


# ------------------------------------------------------------------------------------ child side

def _child(out: str) -> None:
    import contextlib
    import io
    import shutil

    import jax

    assert jax.device_count() == 4, jax.devices()
    if not jax.config.jax_compilation_cache_dir:  # run by hand; under pytest: the session's cache
        jax.config.update("jax_compilation_cache_dir", os.path.join(out, "jax_cache"))
        jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
        jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
    logs = {}

    def sweep_(name, words, env=None, expect=0, out_name=None):
        os.environ.pop(runner.STOP_ENV, None)
        os.environ.pop(runner.PROCESS_ENV, None)
        os.environ.update(env or {})
        buf = io.StringIO()
        with contextlib.redirect_stdout(buf):
            code = sweep.main(TINY + [f"out={os.path.join(out, out_name or name)}"] + words)
        logs[name] = logs.get(name, "") + buf.getvalue()
        assert code == expect, (name, code, buf.getvalue()[-3000:])

    sweep_("ref", ["devices=1"])
    sweep_("shard", [])
    sweep_("resume", [], {runner.STOP_ENV: "1"}, expect=130)
    # the interrupted run's checkpoint (orbax JSON metadata): the train state's leaf shapes as stored
    meta = json.load(open(os.path.join(out, "resume", "checkpoints", "point_mass__mmpo", "2", "meta", "metadata")))
    spec = meta["structure"]["['state'].iteration"]  # e.g. "int32[2, 3]"
    shape = [int(x) for x in spec[spec.index("[") + 1:-1].split(",")]
    sweep_("resume", [])
    sweep_("host1", [], {runner.PROCESS_ENV: "1/2"}, out_name="hosts")
    shutil.copytree(os.path.join(out, "hosts"), os.path.join(out, "hosts_after_host1"))
    sweep_("host0", [], {runner.PROCESS_ENV: "0/2"}, out_name="hosts")

    # the compiled program itself (the "shard" sweep's chunk of 2 iterations, from the cache): 8
    # padded runs on 4 devices, no communication
    from mmpo_jax import api
    spec = sweep.parse(TINY + ["out=unused"])
    program = api.plan(spec.static_config(spec.groups[0], "point_mass"), spec.groups[0].points, spec.seeds)
    states = api.init_state(program)
    compiled = api._chunk_fn(program, 2).lower(states, program.hparams).compile()
    hlo = sharding.check_split(compiled, program.sharding)
    new_states, _ = compiled(states, program.hparams)
    hlo["shard_rows"] = [s.data.shape[0] for s in jax.tree.leaves(new_states)[0].addressable_shards]
    control = jax.jit(lambda x: x.sum(0), in_shardings=program.sharding).lower(program.hparams.lr).compile()

    with open(os.path.join(out, "facts.json"), "w") as f:
        json.dump({"devices": jax.device_count(), "hlo": hlo, "logs": logs, "checkpoint_shape": shape,
                   "control_collectives": sharding.collectives(control.as_text())}, f)


if __name__ == "__main__":
    _child(sys.argv[1])
