"""experiments.bench.latest: merging benchmark folders of one card into latest.json (pure, synthetic files)."""

import json
import os
import re
import subprocess
import sys

import pytest

from experiments.bench import latest

H100 = "NVIDIA H100 80GB HBM3"


def _raw_doc(card, rows):
    return {"mode": "raw", "flags": {}, "env": {"device_kind": card, "jax": "0.11.2"}, "results": rows}


def _raw_row(task, batch, sps, **over):
    return {"task": task, "batch": batch, "ls_iterations": 8, "solver_iterations": None, "disable": "none",
            "steps_per_s": sps, "step_latency_ms": batch * 1e3 / sps, "compile_s_est": 20.0,
            "first_call_s": 0.3, "resets": "lazy", **over}


def _train_row(raw, train, when, **over):
    return {"batch": 192, "raw_sps": raw, "train_sps": train, "ratio": train / raw, "compile_s": 30.0,
            "step_latency_ms": 5.0, "measured_at": when, "resets": "lazy", **over}


def _throughput_doc(card, **sections):
    return {"device": card, "date": "2026-12-14", "jax_version": "0.11.2", "env": {}, "invocations": [],
            **sections}


def _write(folder, name, doc):
    os.makedirs(folder, exist_ok=True)
    with open(os.path.join(folder, name), "w") as f:
        json.dump(doc, f)


def test_collect_takes_newest_error_free_entries_and_lists_what_is_missing():
    docs = [
        ("a.json", _raw_doc(H100, [_raw_row("hopper", 1, 200.0), _raw_row("hopper", 4096, 4e5),
                                   _raw_row("hopper", 4096, 9e5, ls_iterations=50),  # not the default
                                   {"task": "swimmer", "batch": 1, "error": "boom"}])),
        ("b.json", _throughput_doc(H100, train={
            "hopper": _train_row(1000.0, 900.0, "2026-12-14T01:00:00"),
            "swimmer": {"error": "not compiled"}})),
        ("c.json", _throughput_doc(H100, train={"hopper": _train_row(1000.0, 800.0, "2026-12-14T02:00:00")},
                                   brax_ppo_brax_solver={"halfcheetah": {"sps": 50.0}},
                                   ours_ppo_same_config={"halfcheetah": {"sps": 150.0}})),
    ]
    out = latest.collect(docs)
    assert out["device"] == H100 and out["jax_version"] == "0.11.2"
    hop = out["tasks"]["hopper"]
    assert hop["train_sps"] == 800.0 and hop["source"] == "c.json"  # the newer measurement
    assert hop["ratio"] == pytest.approx(0.8)
    assert "swimmer" not in out["tasks"]  # an error row is not a result
    assert out["raw"]["hopper"]["4096"]["sps"] == 4e5  # the ls=50 row is not the library's default
    assert out["raw"]["hopper"]["1"]["sps"] == 200.0 and "swimmer" not in out["raw"]
    assert out["brax_ppo"]["halfcheetah"]["sps"] == 50.0
    assert out["ppo_speedup_vs_brax"] == pytest.approx(3.0)
    assert "tasks.hopper" not in out["missing"] and "tasks.swimmer" in out["missing"]
    assert "raw.swimmer.1" in out["missing"] and "raw.hopper.1" not in out["missing"]
    assert "table3_4_wall_s" in out["missing"] and "table3_4_wall_s" not in out
    md = latest.markdown(out)
    assert "| hopper | 192 | 1,000 | 800 | 0.800 |" in md and "ratio ours / brax: 3.00" in md


def test_table3_4_total_carries_its_measured_flag():
    total = {"measured_wall_s": 700.0, "table3_4_wall_s": 850.0, "projected": True, "measured": False,
             "measured_at": "2026-12-14T03:00:00"}
    out = latest.collect([("t.json", _throughput_doc(H100, table3_4={"_total": total}))])
    assert out["table3_4_wall_s"] == 850.0 and out["table3_4_wall_s_measured"] is False
    assert "PROJECTED" in latest.markdown(out)
    unknown = {"measured_wall_s": 297.7, "table3_4_wall_s": None, "resumed_tasks": ["a"],
               "measured": False, "measured_at": "2026-12-19T22:37:24"}  # a resumed protocol: no figure
    out = latest.collect([("t.json", _throughput_doc(H100, table3_4={"_total": unknown}))])
    assert "table3_4_wall_s" not in out and "table3_4_wall_s" in out["missing"]
    assert "not measured" in latest.markdown(out)


def test_cards_are_never_mixed():
    docs = [("a.json", _throughput_doc(H100)), ("b.json", _throughput_doc("NVIDIA H200"))]
    with pytest.raises(SystemExit, match="2 cards.*H100.*H200"):
        latest.collect(docs)
    assert latest.collect(docs, device="NVIDIA H200")["sources"] == ["b.json"]
    with pytest.raises(SystemExit, match="device='A100'.*H100"):
        latest.collect(docs, device="A100")


def test_cli_writes_three_files_and_skips_its_own_output(tmp_path):
    src, out = tmp_path / "run", tmp_path / "bench"
    _write(src, "x-throughput.json", _throughput_doc(H100, train={"hopper": _train_row(10.0, 9.0, "t")}))
    _write(src, "latest.json", {"device": "ignored card"})  # a derived file: never a source
    latest.main([str(src), f"out={out}"])
    files = sorted(os.listdir(out))
    assert files == ["latest-nvidia-h100-80gb-hbm3-2026-12-14.json", "latest-nvidia-h100-80gb-hbm3-2026-12-14.md",
                     "latest.json"]
    with open(out / "latest.json") as f:
        doc = json.load(f)
    assert doc["tasks"]["hopper"]["train_sps"] == 9.0
    latest.main([str(src), str(out), f"out={out}"])  # its own files among the sources: skipped
    with open(out / "latest.json") as f:
        assert json.load(f)["sources"] == doc["sources"]
    with pytest.raises(SystemExit, match="no such log file 'no/such.log'"):  # nothing written either
        latest.main([str(src), f"out={tmp_path / 'none'}", "t34_log=no/such.log"])
    assert not (tmp_path / "none").exists()
    other = tmp_path / "other"
    latest.main([str(src), f"out={other}", "summary=no"])  # a second card's file: latest.json not written
    assert sorted(os.listdir(other)) == files[:2]


@pytest.mark.parametrize("args, message", [(["nowhere"], "no such benchmark folder"),
                                           (["out=x", "colour=red"], "unknown option.*colour"),
                                           (["x", "summary=maybe"], "summary='maybe' is not one of: yes, no")])
def test_cli_bad_input_exits_2(tmp_path, args, message):
    proc = subprocess.run([sys.executable, "-m", "experiments.bench.latest", *args], capture_output=True, text=True,
                          cwd=os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    assert proc.returncode == 2
    assert re.search(message, proc.stderr), proc.stderr


def test_table3_4_wall_from_a_log_only_when_all_tasks_ran_at_once():
    tasks = ("a", "b")
    lines = ["jax 0.11.2 on X", "table3_4: started a (1 running)", "table3_4: started b (2 running)",
             "table3_4: a finished in 134 s (rc 0)", "table3_4: started fig3.6/a/mmpo (2 running)",
             "table3_4: b finished in 404 s (rc 0)", "table3_4: fig3.6/a/mmpo finished in 900 s (rc 130)"]
    total = latest.table3_4_from_log("\n".join(lines), tasks)
    assert total["table3_4_wall_s"] == 404.0 and total["per_task_wall_s"] == {"a": 134.0, "b": 404.0}
    late = [lines[1], lines[3], lines[2], lines[5]]  # b started after a finished: max wall is not the total
    with pytest.raises(SystemExit, match="started late \\['b'\\]"):
        latest.table3_4_from_log("\n".join(late), tasks)
    failed = lines[:5] + ["table3_4: b finished in 404 s (rc 130)"]
    with pytest.raises(SystemExit, match="unfinished or failed \\['b'\\]"):
        latest.table3_4_from_log("\n".join(failed), tasks)


def test_lever_files_and_older_raw_rows_do_not_replace_defaults():
    off = _throughput_doc(H100, train={"hopper": _train_row(1000.0, 999.0, "2026-12-15T00:00:00")})
    off["invocations"] = [{"flags": {"command_buffers": "0"}}]
    on = _throughput_doc(H100, train={"hopper": _train_row(1000.0, 900.0, "2026-12-14T00:00:00")})
    new = _raw_doc(H100, [_raw_row("hopper", 1, 300.0, device_window=[20.0, 21.0])])
    old = _raw_doc(H100, [_raw_row("hopper", 1, 200.0, device_window=[10.0, 11.0])])
    out = latest.collect([("on.json", on), ("off.json", off), ("new.json", new), ("old.json", old)])
    assert out["tasks"]["hopper"]["train_sps"] == 900.0 and "off.json" in out["skipped_sources"][0]
    assert out["raw"]["hopper"]["1"]["sps"] == 300.0  # the newer measurement, whatever the order


def test_rows_with_every_step_resets_are_not_the_default():
    """Lazy resets are the default: a row measured with resets=always, or recording none (measured
    before lazy resets), is not taken, even when newer."""
    always = _throughput_doc(H100, train={"hopper": _train_row(1000.0, 990.0, "2026-12-16T00:00:00", resets="always")})
    before = _throughput_doc(H100, train={"hopper": _train_row(1000.0, 980.0, "2026-12-17T00:00:00")})
    before["train"]["hopper"].pop("resets")
    lazy = _throughput_doc(H100, train={"hopper": _train_row(1000.0, 900.0, "2026-12-14T00:00:00")})
    raw = _raw_doc(H100, [_raw_row("hopper", 1, 300.0, device_window=[20.0, 21.0], resets="always"),
                          _raw_row("hopper", 1, 200.0, device_window=[10.0, 11.0])])
    out = latest.collect([("a.json", always), ("b.json", before), ("l.json", lazy), ("r.json", raw)])
    assert out["tasks"]["hopper"]["train_sps"] == 900.0 and out["raw"]["hopper"]["1"]["sps"] == 200.0


def test_capped_tasks_count_only_rows_at_their_cap():
    """envs.DEFAULT_SOLVER_ITERATIONS: a reacher row counts when its recorded opt has the cap; a
    newer row at brax's 100 (a peer of the cap) is not the default."""
    cap = {"iterations": 2, "ls_iterations": 8}
    docs = [("cap.json", _throughput_doc(H100, train={
                "reacher": _train_row(1000.0, 900.0, "2026-12-20T01:00:00", solver_iterations=2, opt=cap),
                "hopper": _train_row(1000.0, 950.0, "2026-12-20T01:00:00", solver_iterations=2,
                                     opt={"iterations": 2})})),  # a lever on an uncapped task
            ("brax.json", _throughput_doc(H100, train={
                "reacher": _train_row(1000.0, 800.0, "2026-12-20T02:00:00", solver_iterations=None,
                                      opt={"iterations": 100, "ls_iterations": 8})})),
            ("raw.json", _raw_doc(H100, [_raw_row("reacher", 1, 300.0, opt={"iterations": 100}),
                                         _raw_row("reacher", 4096, 5e5, solver_iterations="default", opt=cap)]))]
    out = latest.collect(docs)
    assert out["tasks"]["reacher"]["train_sps"] == 900.0 and out["tasks"]["reacher"]["source"] == "cap.json"
    assert "hopper" not in out["tasks"]
    assert "1" not in out["raw"]["reacher"] and out["raw"]["reacher"]["4096"]["sps"] == 5e5


def test_default_shape_ratio_is_its_own_key():
    """A train row at 6 runs x 16 envs of MMPO on inverted_pendulum gives default_shape_ratio and does
    not replace tasks.inverted_pendulum (measured at another shape); without one it is missing."""
    opt = {"iterations": 1, "integrator": "rk4"}  # IP's defaults: one solver iteration, RK4
    ip = dict(algo="mmpo", runs=48, num_envs=4, opt=opt)
    docs = [("wide.json", _throughput_doc(H100, train={"inverted_pendulum": _train_row(1000.0, 870.0, "2026-12-21T01:00:00", **ip)})),
            ("default.json", _throughput_doc(H100, train={"inverted_pendulum": _train_row(
                1000.0, 752.0, "2026-12-22T01:00:00", algo="mmpo", runs=6, num_envs=16, batch=96, opt=opt)}))]
    out = latest.collect(docs)
    assert out["default_shape_ratio"] == pytest.approx(0.752) and out["default_shape"]["source"] == "default.json"
    assert out["tasks"]["inverted_pendulum"]["source"] == "wide.json"
    assert "default_shape_ratio" not in out["missing"] and "table3_4_one_command_wall_s" in out["missing"]
    assert "(6 runs x 16 envs, inverted_pendulum): train 752 / raw 1,000 steps/s = 0.752" in latest.markdown(out)
    assert "default_shape_ratio" in latest.collect(docs[:1])["missing"]
    # a row that records no integrator ran Euler: not IP's default any more, still Hopper's
    euler = {"iterations": 1}
    old = [("old.json", _throughput_doc(H100, train={"inverted_pendulum": _train_row(
        1000.0, 752.0, "2026-12-22T01:00:00", algo="mmpo", runs=6, num_envs=16, batch=96, opt=euler)}))]
    assert "default_shape_ratio" in latest.collect(old)["missing"]
    hop = [("h.json", _throughput_doc(H100, train={"hopper": _train_row(1000.0, 900.0, "2026-12-22T01:00:00")}))]
    assert "hopper" in latest.collect(hop)["tasks"]


def _t34_run(path, one_invocation=True, envs=None, device=H100, tasks=latest.SEVEN):
    os.makedirs(path)
    static = {} if envs is None else {"num_envs": envs}
    _write(path, "config.json", {"preset": "table3.4", "tasks": list(tasks), "command": "python -m experiments.sweep preset=table3.4",
                                 "groups": [{"name": "mmpo", "algo": "mmpo", "static": static}]})
    _write(path, "results.json", {"device": device, "wall": {"wall_s": 555.5, "one_invocation": one_invocation}})
    return str(path)


def test_one_command_wall_from_an_uninterrupted_table3_4_run(tmp_path):
    """t34_run=: the wall of one invocation that ran all of Table 3.4 at 16 envs on the summary's
    card; a resumed run, another width, card or task list is refused with the reason."""
    one = latest.one_command_from_run(_t34_run(tmp_path / "ok"), H100)
    assert one["table3_4_one_command_wall_s"] == 555.5 and one["source"].endswith("ok")
    for name, kw, why in (("resumed", {"one_invocation": False}, "resumed or finished by a later invocation"),
                          ("wide", {"envs": 64}, "num_envs [64], not 16"),
                          ("h200", {"device": "NVIDIA H200"}, "device 'NVIDIA H200'"),
                          ("three", {"tasks": ("hopper", "reacher", "swimmer")}, "not the seven")):
        with pytest.raises(SystemExit, match=re.escape(why)):
            latest.one_command_from_run(_t34_run(tmp_path / name, **kw), H100)
    os.remove(tmp_path / "ok" / "results.json")  # an unfinished sweep
    with pytest.raises(SystemExit, match="results.json is missing"):
        latest.one_command_from_run(str(tmp_path / "ok"), H100)


def test_markdown_keeps_a_ratio_just_under_the_bar_and_names_table3_4_source():
    """0.848 must not print as 0.85; Table 3.4's line names the log it came from."""
    out = {"device": "NVIDIA H100 80GB HBM3", "jax_version": "0.11.2", "date": "2026-12-21", "raw": {},
           "tasks": {"swimmer": {"batch": 192, "raw_sps": 1000.0, "train_sps": 848.0, "ratio": 0.848,
                                 "step_latency_ms": 2.0, "compile_s": 50.0}},
           "table3_4_wall_s": 404.0, "table3_4_wall_s_measured": True,
           "table3_4": {"table3_4_wall_s": 404.0, "measured": True, "source": "t34/table3_4.log"},
           "missing": []}
    md = latest.markdown(out)
    assert "| swimmer | 192 | 1,000 | 848 | 0.848 |" in md and "0.85 |" not in md
    assert "Table 3.4 protocol wall time: 404 s (measured); from t34/table3_4.log" in md
