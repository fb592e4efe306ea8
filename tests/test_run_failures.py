"""How a sweep fails and what it leaves: unusable out= paths exit 2 before any work, a corrupt
checkpoint exits 2 with one clear message and no traceback, a changed sweep is refused with the
differing settings, files follow the umask, and a plain run prints no notice of the libraries."""

import asyncio
import gc
import os
import subprocess
import sys

import numpy as np
import pytest

from experiments import files, report, runner, spec, sweep

from tests import toy

TINY = toy.TINY + ["progress=off"]  # the shared 2 x 2 MMPO sweep (its programs are in the cache)


def _cli(child_env, args, cwd, env=None, timeout=300):
    """`python -m experiments.sweep args` from `cwd` (conftest's `child_env`: this checkout, the
    session's compilation cache)."""
    return subprocess.run([sys.executable, "-m", "experiments.sweep", *args], cwd=cwd, env=child_env(env),
                          capture_output=True, text=True, timeout=timeout)


# --------------------------------------------------------------------------------- bad out= paths

@pytest.mark.parametrize("out", ["/proc/forbidden", "/sys/forbidden", "/proc/forbidden/deeper"])
def test_unusable_out_exits_2_before_any_work(out, tmp_path, monkeypatch, capsys):
    if not os.path.isdir("/" + out.split("/")[1]):
        pytest.skip("no /proc or /sys on this system")
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        sweep.main(TINY + [f"out={out}"])
    assert e.value.code == 2
    cap = capsys.readouterr()
    assert f"out={out} cannot be used" in cap.err and "choose another out=" in cap.err, cap.err
    assert "Traceback" not in cap.err and "sweep:" not in cap.out  # refused before the plan is printed
    assert not os.path.exists(out) and os.listdir(tmp_path) == []


def test_out_below_a_file_exits_2(tmp_path, capsys):
    (tmp_path / "afile").write_text("x")
    with pytest.raises(SystemExit) as e:
        sweep.main(TINY + [f"out={tmp_path / 'afile' / 'run'}"])
    assert e.value.code == 2
    assert "is not a directory" in capsys.readouterr().err
    assert sorted(os.listdir(tmp_path)) == ["afile"]


@pytest.mark.slow
def test_unusable_out_from_the_command_line_has_no_traceback(tmp_path, child_env):
    r = _cli(child_env, TINY + ["out=/proc/forbidden"], tmp_path)
    assert r.returncode == 2, r.stderr
    assert r.stderr.startswith("error: out=/proc/forbidden cannot be used"), r.stderr
    assert "Traceback" not in r.stderr and r.stdout == ""


# --------------------------------------------------------------------------------- changed sweep

def _write_config(tmp_path, argv):
    s = sweep.parse(argv)
    os.makedirs(s.out)
    files.atomic_write_json(os.path.join(s.out, "config.json"), s.to_json())
    return s.out


def test_changed_sweep_lists_the_differing_settings(tmp_path):
    out = _write_config(tmp_path, ["env=point_mass", "seeds=2", "eps=0.015", "num_envs=8", f"out={tmp_path / 'r'}"])
    other = sweep.parse(["env=point_mass", "seeds=3", "eps=0.01,0.02", "num_envs=16", f"out={out}", "progress=off"])
    with pytest.raises(spec.UsageError) as e:
        runner.check_outputs(other)
    msg = str(e.value)
    assert "seeds: [0, 1] (run dir) vs [0, 1, 2] (command)" in msg, msg
    assert "group mmpo: eps: [0.015] (run dir) vs [0.01, 0.02] (command)" in msg, msg
    assert "group mmpo: num_envs: 8 (run dir) vs 16 (command)" in msg, msg
    assert "rerun its command: python -m experiments.sweep env=point_mass seeds=2" in msg
    assert "{" not in msg  # settings, not a JSON dump
    # settings that do not change results may differ (progress, tensorboard, checkpoint_every)
    same = sweep.parse(["env=point_mass", "seeds=2", "eps=0.015", "num_envs=8", f"out={out}", "tensorboard=off",
                        "checkpoint_every=3"])
    runner.check_outputs(same)


def test_differences_name_groups_and_defaults():
    a = sweep.parse(["env=point_mass", "algo=mmpo,ppo"]).identity()
    b = sweep.parse(["env=point_mass", "algo=mmpo", "epochs=3"]).identity()
    lines = spec.differences(a, b)
    assert "group ppo: only in the run dir" in lines
    assert "group mmpo: epochs: default (run dir) vs 3 (command)" in lines
    assert spec.differences(a, a) == []


# ------------------------------------------------------------------------------------- file modes

@pytest.mark.parametrize("mask,mode", [(0o022, 0o644), (0o077, 0o600), (0o002, 0o664)])
def test_atomic_writes_follow_the_umask(tmp_path, mask, mode):
    old = os.umask(mask)
    try:
        assert files.umask() == mask
        files.atomic_write_json(str(tmp_path / "a.json"), {"x": 1})
        files.atomic_savez(str(tmp_path / "b.npz"), {"x": np.zeros(2)})
        files.atomic_write_text(str(tmp_path / "c.md"), "text")
    finally:
        os.umask(old)
    for name in ("a.json", "b.npz", "c.md"):
        assert os.stat(tmp_path / name).st_mode & 0o777 == mode, name


# ------------------------------------------------------------------------------------ summary.csv

def _group(task, name, algo, point, label):
    one = np.ones((1, 2))
    return {"task": task, "group": name, "algo": algo, "labels": [label], "points": [point], "seeds": [0, 1],
            "sampled": one, "mean_action": one, "nan": np.zeros((1, 2), bool),
            "nan_iteration": -np.ones((1, 2), int), "metrics": {}, "timing": {}}


def test_summary_csv_keeps_each_algorithms_own_hyperparameters():
    from mmpo_jax import config

    groups = [_group("t", "mmpo", "mmpo", config.default_hparams("mmpo").to_dict(), "MMPO"),
              _group("t", "ppo", "ppo", config.default_hparams("ppo").to_dict(), "PPO")]
    data = {"tasks": ["t"], "groups": groups, "random": {"t": {"mean": 0.0}}, "reference": {}}
    rows = [line.split(",") for line in report.summary_csv(data).strip().split("\n")]
    head, by_algo = rows[0], {r[3]: dict(zip(rows[0], r)) for r in rows[1:]}
    own = {a: set(config.ALGO_HPARAMS[a]) for a in ("mmpo", "ppo")}
    assert set(head) >= own["mmpo"] | own["ppo"]
    for algo, row in by_algo.items():
        for k in own["mmpo"] ^ own["ppo"]:
            assert (row[k] != "") == (k in own[algo]), (algo, k, row[k])
    assert by_algo["mmpo"]["beta"] == "none" and float(by_algo["ppo"]["clip"]) == pytest.approx(0.2)
    foreign = set(config.HPARAM_NAMES) - own["mmpo"] - own["ppo"]
    assert not foreign & set(head), foreign & set(head)


# ------------------------------------------------------------------------------------ plot axes

def test_step_axis_labels_are_readable():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    assert [report.fmt_steps(x) for x in (0, 512, 20_000, 200_000, 1_000_000, 1_500_000)] == \
        ["0", "512", "20k", "200k", "1M", "1.5M"]
    fig, ax = plt.subplots()
    ax.plot([0, 1_000_000], [0, 1])
    report._steps_axis(ax)
    fig.canvas.draw()
    labels = [t.get_text() for t in ax.get_xticklabels() if t.get_text()]
    plt.close(fig)
    assert "1M" in labels and all("e" not in lab for lab in labels), labels
    assert ax.xaxis.get_offset_text().get_text() == ""


# ------------------------------------------------------------- corrupt checkpoint, library notices

def test_closed_loop_wakeups_are_dropped_and_other_unraisables_kept(monkeypatch):
    from mmpo_jax import checkpoint

    seen = []
    monkeypatch.setattr(sys, "unraisablehook", lambda u: seen.append(repr(u.exc_value)))
    checkpoint._drop_closed_loop_wakeups()
    checkpoint._drop_closed_loop_wakeups()  # idempotent: one wrapper
    loop = asyncio.new_event_loop()
    loop.close()

    class WakesClosedLoop:
        def __del__(self):
            loop.call_soon_threadsafe(print)

    class FailsOtherwise:
        def __del__(self):
            raise RuntimeError("something else")

    WakesClosedLoop()
    FailsOtherwise()
    gc.collect()
    assert seen == ["RuntimeError('something else')"]


@pytest.mark.slow
def test_plain_run_and_corrupt_checkpoint_print_no_notice_or_traceback(tmp_path, child_env):
    out = str(tmp_path / "run")
    r = _cli(child_env, TINY + [f"out={out}"], tmp_path, env={runner.STOP_ENV: "1"})
    assert r.returncode == 130, r.stderr
    assert r.stderr == ""  # no warning of jax, orbax, brax or matplotlib on a plain run
    assert "Failed to import" not in r.stdout
    manifest = os.path.join(out, "checkpoints", "point_mass__mmpo", "2", "state", "manifest.ocdbt")
    with open(manifest, "wb") as f:
        f.write(b"garbage")
    r = _cli(child_env, TINY + [f"out={out}"], tmp_path)
    assert r.returncode == 2
    assert r.stderr.startswith("error: checkpoint ") and "unreadable" in r.stderr, r.stderr
    assert "Traceback" not in r.stderr and "Event loop is closed" not in r.stderr, r.stderr


@pytest.mark.slow
def test_mjx_tasks_build_without_library_notices(child_env):
    code = ("from mmpo_jax import envs\n"
            "envs.make('inverted_pendulum'); envs.make('swimmer'); print('built')\n")
    r = subprocess.run([sys.executable, "-c", code], env=child_env(), capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    assert r.stdout == "built\n" and r.stderr == "", (r.stdout, r.stderr)


def test_runner_does_not_import_the_command_line(child_env):
    code = "import sys, experiments.runner\nprint('experiments.sweep' in sys.modules)\n"
    r = subprocess.run([sys.executable, "-c", code], env=child_env(), capture_output=True, text=True, timeout=300)
    assert r.stdout.strip() == "False", r.stderr
