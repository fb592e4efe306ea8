"""experiments.sweep: parsing, presets, validation (exit 2, nothing on disk), a tiny end-to-end sweep,
resume after an interruption equal to an uninterrupted run, and NaN isolation of one grid point."""

import json
import math
import os
import re
import shutil
import signal

import numpy as np
import pytest

from experiments import presets, report, sweep
from experiments.files import load_npz
from mmpo_jax.checkpoint import Checkpointer
from tests import toy

# orbax's background threads may outlive a closed asyncio loop at interpreter exit; harmless
pytestmark = pytest.mark.filterwarnings("ignore::pytest.PytestUnraisableExceptionWarning")

# the shared tiny sweep (tests/toy.py): its programs come from conftest's compilation cache
TINY = toy.SWEEP + ["progress=on"]


def _listing(root):
    out = []
    for d, _, fs in os.walk(root):
        out += [os.path.relpath(os.path.join(d, f), root) for f in fs]
    return sorted(out)


# ------------------------------------------------------------------------------------------ parsing

def test_grid_parsing():
    spec = sweep.parse(["eps=0.01,0.015,0.02", "beta=none,-0.003", "env=point_mass", "seeds=3", "out=x"])
    (g,) = spec.groups
    assert g.algo == "mmpo" and len(g.points) == 6 and spec.seeds == [0, 1, 2] and spec.out == "x"
    assert [p["eps"] for p in g.points] == [0.01, 0.01, 0.015, 0.015, 0.02, 0.02]
    assert math.isinf(g.points[0]["beta"]) and g.points[1]["beta"] == -0.003
    assert g.labels[:2] == ["MMPO (eps=0.01)", "MMPO+Ent (eps=0.01, beta=-0.003)"]
    assert g.points[0]["lr"] == pytest.approx(3e-4)  # thesis default
    # seeds as an explicit list; 1e6 accepted as an integer
    spec = sweep.parse(["seeds=3,7", "total_steps=1e5", "env=point_mass"])
    assert spec.seeds == [3, 7] and spec.groups[0].static["total_steps"] == 100000


def test_fppo_and_static_grid_split_into_groups():
    spec = sweep.parse(["algo=fppo", "alpha=-1,2", "beta_f=2.0", "minibatch_size=64,128", "env=point_mass"])
    assert [g.name for g in spec.groups] == ["fppo-minibatch_size64", "fppo-minibatch_size128"]
    assert all(len(g.points) == 2 for g in spec.groups)
    assert spec.groups[1].labels[0] == "f-PPO (alpha=-1, beta_f=2) [minibatch_size=128]"


def test_defaults_are_the_thesis():
    spec = sweep.parse([])
    (g,) = spec.groups
    assert spec.tasks == ["inverted_pendulum"] and len(spec.seeds) == 6
    assert g.static["total_steps"] == 1_000_000 and g.points[0]["eps"] == 0.015 and math.isinf(g.points[0]["beta"])
    st = spec.static_config(g, "inverted_pendulum")
    assert (st.steps_per_iter, st.epochs, st.minibatch_size) == (2048, 10, 64)
    assert spec.out.startswith("runs" + os.sep + "mmpo-inverted_pendulum-")
    assert "6 seed(s)" in sweep.describe(spec)


def test_presets():
    s = sweep.parse(["preset=table3.3"])
    assert len(s.groups[0].points) == 12 and len(s.tasks) == 7 and len(s.seeds) == 6
    assert set(s.groups[0].labels) == set(presets.PRESETS["table3.3"].reference["normalized"])
    s = sweep.parse(["preset=table3.4"])
    assert s.groups[0].labels == ["MMPO (eps=0.015)", "MMPO+Ent (eps=0.02, beta=-0.003)"]
    assert s.reference["final"]["hopper"]["MMPO (eps=0.015)"] == [3143.46, 710.90]
    s = sweep.parse(["preset=fig3.6"])
    assert [g.algo for g in s.groups] == ["mmpo", "trpo", "ppo"]
    assert s.groups[0].points[0]["eps"] == 0.02 and s.groups[0].points[0]["beta"] == -0.003
    s = sweep.parse(["preset=fig4.2"])
    assert [p["alpha"] for p in s.groups[0].points] == [-4, 5, -1, 2, 0, 1, 0.5]
    assert "swimmer" not in s.tasks and len(s.tasks) == 6
    # explicit keys override the preset
    s = sweep.parse(["preset=fig3.6", "algo=trpo", "env=point_mass", "seeds=2", "total_steps=4096", "delta=0.02"])
    assert [g.algo for g in s.groups] == ["trpo"] and s.tasks == ["point_mass"] and s.seeds == [0, 1]
    assert s.groups[0].points[0]["delta"] == 0.02 and s.groups[0].static["total_steps"] == 4096
    s = sweep.parse(["preset=table3.4", "eps=0.01"])  # both points now eps=0.01, beta as before
    assert [p["eps"] for p in s.groups[0].points] == [0.01, 0.01]


BAD = [
    (["epz=0.1"], "unknown key 'epz'"),
    (["algo=mmpoo"], "unknown algo 'mmpoo'"),
    (["env=hoper"], "unknown env 'hoper'"),
    (["preset=table9"], "unknown preset"),
    (["eps=abc"], "eps='abc' is not a number"),
    (["seeds=two"], "seeds='two' is not an integer"),
    (["normalize_obs=maybe"], "not a boolean"),
    (["eps=-1"], "eps=-1.0 is out of range"),
    (["lr=2"], "out of range"),
    (["seeds=0"], "out of range"),
    (["minibatch_size=100"], "minibatch_size=100 does not divide"),
    (["alpha=1"], "alpha is not a hyperparameter of mmpo"),
    (["mmpo_update=both"], "valid choices: sequential, simultaneous"),
    (["solver_iterations=0"], "solver_iterations='0' is out of range"),
    (["solver_iterations=2"], "no physics solver"),
    (["eps"], "not key=value"),
    (["eps=0.1", "eps=0.2"], "given twice"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[a[0] for a, _ in BAD])
def test_bad_input_exit_2_nothing_on_disk(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        sweep.main(argv + ["env=point_mass"] * (not any(a.startswith("env=") for a in argv)) + ["out=run"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert message in err, err
    assert os.listdir(tmp_path) == []


def test_help(capsys):
    assert sweep.main(["help"]) == 0
    assert "beta=none" in capsys.readouterr().out


# ------------------------------------------------------------------------------------- end to end

def _run(tmp_path, name, extra=(), env=None, monkeypatch=None):
    out = str(tmp_path / name)
    code = sweep.main(TINY + ["seeds=2", f"out={out}", *extra])
    return out, code


@pytest.mark.slow
def test_tiny_sweep_files_report_resume_and_nan(tmp_path, monkeypatch, capsys):
    # a two-point f-PPO grid: alpha=5 with lr=0.99 really diverges (NaN in the first iteration on the
    # toy task); the other point must keep its results
    grid = ["algo=fppo", "alpha=5", "lr=3e-4,0.99"]
    full, code = _run(tmp_path, "full", grid)
    assert code == 0
    files = _listing(full)
    for f in ("config.json", "metrics.npz", "results.json", "summary.md", "summary.csv", "normalized.csv",
              "plots/returns.png", "plots/entropy.png", "plots/kl.png"):
        assert f in files, (f, files)
    assert any(f.startswith("checkpoints/point_mass__fppo/") for f in files)
    m = load_npz(os.path.join(full, "metrics.npz"))
    assert m["point_mass/fppo/episode_return"].shape == (2, 2, 4)
    res = json.load(open(os.path.join(full, "results.json")))
    assert res["wall"]["one_invocation"] is True and res["wall"]["wall_s"] > 0  # one uninterrupted command
    assert res["device"] == "cpu"
    (g,) = res["groups"]
    assert g["static_resolved"]["task"] == "point_mass" and g["static_resolved"]["integrator"] == "euler"
    assert g["static_resolved"]["total_steps"] == 512  # the piece's whole static configuration, as it ran
    nan = np.array(g["nan"])
    assert not nan[0].any(), "the sane point must stay finite"
    assert nan[1].all(), "alpha=5, lr=0.99 should diverge on the toy task"
    assert all(v is not None for v in g["sampled"][0])
    out = capsys.readouterr().out
    assert "NaN in 'f-PPO (alpha=5, lr=0.99)' seed 0" in out
    md = open(os.path.join(full, "summary.md")).read()
    assert "NaN: seed" in md and "lr=0.99" in md.split("## Non-finite runs")[1]

    # report regenerates the tables and plots from the files
    for f in ("summary.md", "summary.csv", "normalized.csv", "plots/returns.png"):
        os.remove(os.path.join(full, f))
    assert report.main([full]) == 0
    assert open(os.path.join(full, "summary.md")).read() == md
    assert os.path.exists(os.path.join(full, "plots/returns.png"))

    # a real SIGTERM while the first chunk (2 iterations) is in flight, i.e. after XLA returned it and
    # before its checkpoint is written: that chunk is checkpointed, then the sweep stops; the same
    # command again resumes from it
    save = Checkpointer.save
    sent = []

    def save_after_sigterm(self, *args, **kwargs):
        if not sent:
            sent.append(signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)
        return save(self, *args, **kwargs)

    monkeypatch.setattr(Checkpointer, "save", save_after_sigterm)
    part, code = _run(tmp_path, "part", grid)
    assert code == 130 and sent
    out = capsys.readouterr().out
    assert "SIGTERM: stopping once the chunk in flight is checkpointed" in out
    assert re.search(r"interrupted after \d+\.\d s; rerun the same command", out)
    assert not os.path.exists(os.path.join(part, "metrics.npz"))
    monkeypatch.setattr(Checkpointer, "save", save)
    part, code = _run(tmp_path, "part", grid)
    assert code == 0
    assert "resumed from checkpoint at iteration 2/4" in capsys.readouterr().out
    m2 = load_npz(os.path.join(part, "metrics.npz"))
    assert sorted(m) == sorted(m2)
    for k in m:
        np.testing.assert_array_equal(m[k], m2[k], err_msg=k)
    res2 = json.load(open(os.path.join(part, "results.json")))
    assert res2["wall"]["one_invocation"] is False  # the finishing call resumed: not the sweep's wall time
    r2 = res2["groups"][0]
    assert r2["sampled"] == g["sampled"] and r2["mean_action"] == g["mean_action"]
    # the resumed run's timing covers the whole run (both calls), as the uninterrupted one's does
    assert r2["timing"]["env_steps"] == g["timing"]["env_steps"] > 0
    assert r2["timing"]["run_s"] > 0 and r2["timing"]["compile_s"] > 0

    # rerunning a finished command is a no-op that rewrites the report; a different command is refused
    before = _listing(part)
    with pytest.raises(SystemExit) as e:
        sweep.main(TINY + ["seeds=3", f"out={part}", *grid])
    assert e.value.code == 2 and "different sweep" in capsys.readouterr().err
    assert _listing(part) == before


@pytest.mark.slow
def test_corrupt_checkpoint_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv("MMPO_SWEEP_STOP_AFTER_CHUNKS", "1")
    out, code = _run(tmp_path, "run", toy.GRID[:1])  # the shared 2 x 2 MMPO program
    assert code == 130
    monkeypatch.delenv("MMPO_SWEEP_STOP_AFTER_CHUNKS")
    ck = os.path.join(out, "checkpoints", "point_mass__mmpo", "2")
    for d, _, fs in os.walk(os.path.join(ck, "state")):
        for f in fs:
            if "metadata" not in f.lower() and not f.endswith(".json"):
                with open(os.path.join(d, f), "wb") as fh:
                    fh.write(b"not a checkpoint")
    before = _listing(out)
    with pytest.raises(SystemExit) as e:
        _run(tmp_path, "run", toy.GRID[:1])
    assert e.value.code == 2
    assert "unreadable" in capsys.readouterr().err
    assert _listing(out) == before
    shutil.rmtree(os.path.join(ck, "meta"))
    with pytest.raises(SystemExit) as e:
        _run(tmp_path, "run", toy.GRID[:1])
    assert e.value.code == 2


@pytest.mark.slow
def test_checkpoints_name_the_cholesky_choice_and_refuse_another(tmp_path):
    import warnings

    from experiments import runner
    from mmpo_jax import envs
    from mmpo_jax.checkpoint import CheckpointError, Checkpointer

    assert runner.env_identity(envs.make("point_mass")) == {}  # no MJX: nothing to match
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert runner.env_identity(envs.make("hopper", cholesky="jax")) == {}
        assert runner.env_identity(envs.make("hopper", cholesky="unrolled")) == {"cholesky": "unrolled"}
        # envs.DEFAULT_SOLVER_ITERATIONS' caps are named (older IP checkpoints, at brax's 100, refuse)
        assert runner.env_identity(envs.make("inverted_pendulum", cholesky="jax")) == {"solver_iterations": 1}
        assert runner.env_identity(envs.make("inverted_pendulum", solver_iterations=None, cholesky="jax")) == {}
    tree = {"x": np.arange(3.0, dtype=np.float32)}
    Checkpointer(tmp_path, metadata={"task": "t"}).save(1, tree)  # written with jax's Cholesky
    with pytest.raises(CheckpointError, match="cholesky: expected unrolled"):
        Checkpointer(tmp_path, metadata={"task": "t", "cholesky": "unrolled"}).restore(tree, 1)
