"""experiments.workers (workers=N): a sweep's task x group pieces as worker processes give the run
directory and results of one process; a killed worker's piece resumes; bad values exit 2 creating
nothing; workers=auto is 1 on CPU and one per piece on one GPU."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest

from experiments import report, runner, sweep, worker_child, workers
from experiments.files import load_npz

from tests import toy

# two algorithm groups (two pieces) of the shared tiny sweep (tests/toy.py): 4 iterations of 128 steps,
# a checkpoint every 2; 4 seeds, so the MMPO group is the 4-run program the other sweep tests compile
TINY = toy.SWEEP + ["algo=mmpo,ppo", "seeds=4", "tensorboard=off", "progress=on"]
SCORES = ("sampled", "mean_action", "nan", "nan_iteration", "labels", "points", "seeds")


# ------------------------------------------------------------------------------------ validation

BAD = [
    (["workers=0"], "workers='0' is not valid; expected auto or an integer >= 1"),
    (["workers=x"], "workers='x' is not valid; expected auto or an integer >= 1"),
    (["workers=-2"], "workers='-2' is not valid"),
    (["workers=2", "devices=2"], "workers=2 with devices=2: each worker uses one device"),
    (["workers=2", "distributed=on"], "workers=2 with distributed=on"),
]


@pytest.mark.parametrize("argv,message", BAD, ids=[" ".join(a) for a, _ in BAD])
def test_bad_workers_exit_2_nothing_on_disk(tmp_path, monkeypatch, capsys, argv, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        sweep.main(TINY + argv + ["out=run"])
    assert e.value.code == 2
    assert message in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_workers_on_several_hosts_exit_2(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv(runner.PROCESS_ENV, "0/2")
    with pytest.raises(SystemExit) as e:
        sweep.main(TINY + ["workers=2", "out=run"])
    assert e.value.code == 2
    assert "several processes" in capsys.readouterr().err and os.listdir(tmp_path) == []


def test_workers_key_is_not_identity():
    a, b = sweep.parse(TINY + ["workers=1"]), sweep.parse(TINY + ["workers=3"])
    assert "workers" in sweep.NON_IDENTITY and a.identity() == b.identity()
    assert sweep.default_name(a) == sweep.default_name(b)
    assert sweep.parse(TINY).workers == "auto" and b.workers == 3


def test_resolve_counts(monkeypatch):
    spec = sweep.parse(TINY)  # auto, two pieces
    cpu = {"JAX_PLATFORMS": "cpu"}
    assert workers.gpu_count(cpu) == 0
    assert workers.resolve(spec, cpu) == 1
    assert workers.resolve(sweep.parse(TINY + ["workers=5"]), cpu) == 2  # at most one per piece
    assert workers.resolve(sweep.parse(TINY + ["workers=1"]), cpu) == 1
    monkeypatch.setattr(workers, "gpu_count", lambda environ=None: 1)
    assert workers.resolve(spec, {}) == 2
    sizes = ",".join(str(2 ** k) for k in range(4, 13))  # nine minibatch sizes: nine groups
    nine = sweep.parse(["env=point_mass", f"minibatch_size={sizes}", "total_steps=4096", "steps_per_iter=4096",
                        "num_envs=1"])
    assert len(workers.pieces(nine)) == 9 and workers.resolve(nine, {}) == workers.MAX_AUTO
    monkeypatch.setattr(workers, "gpu_count", lambda environ=None: 2)  # several GPUs: sharded, not workers
    assert workers.resolve(spec, {}) == 1
    assert workers.resolve(sweep.parse(TINY + ["devices=1"]), {}) == 2
    assert workers.resolve(spec, {"JAX_COORDINATOR_ADDRESS": "h:1"}) == 1


def test_the_longest_pieces_start_first():
    """fig3.6's 21 pieces: HalfCheetah's and Walker2d's start first, Reacher's last; pieces of one
    task keep the sweep's group order; the sequential steps per run (total_steps / num_envs) count."""
    spec = sweep.parse(["preset=fig3.6", "out=/tmp/unused-dir"])
    order = workers.longest_first(spec, workers.pieces(spec))
    assert sorted(order) == sorted(workers.pieces(spec))
    assert [t for t, _ in order[:6]] == ["halfcheetah"] * 3 + ["walker2d"] * 3
    assert [t for t, _ in order[-3:]] == ["reacher"] * 3
    assert [g for t, g in order if t == "hopper"] == [g.name for g in spec.groups]
    wide = sweep.parse(["env=reacher,halfcheetah", "num_envs=16,1", "out=/tmp/unused-dir"])
    task, group = workers.longest_first(wide, workers.pieces(wide))[0]
    num_envs = {g.name: g.static.get("num_envs") for g in wide.groups}
    assert task == "halfcheetah" and num_envs[group] == 1  # 1e6 sequential steps per run, not 62,500


def test_the_longest_piece_is_split_into_blocks_while_it_alone_sets_the_length():
    """Table 3.4 with eight worker slots: HalfCheetah (the longest, 8.3 against Walker2d's 6.7) as two
    blocks of its twelve runs, nothing else; seven slots: no split; pieces of equal length, a single
    piece and a piece with fewer runs than blocks are not split."""
    spec = sweep.parse(["preset=table3.4", "out=/tmp/unused-dir"])
    all_ = workers.pieces(spec)
    eight = workers.plan_blocks(spec, all_, 8)
    assert eight[("halfcheetah", "mmpo")] == 2 and sum(eight.values()) == 8
    assert workers.plan_blocks(spec, all_, 7) == dict.fromkeys(all_, 1)
    nine = workers.plan_blocks(spec, all_, 9)
    assert nine[("halfcheetah", "mmpo")] == nine[("walker2d", "mmpo")] == 2 and sum(nine.values()) == 9
    ten = workers.plan_blocks(spec, all_, 10)
    assert (ten[("halfcheetah", "mmpo")], ten[("walker2d", "mmpo")], sum(ten.values())) == (3, 2, 10)
    tiny = sweep.parse(TINY)
    assert workers.plan_blocks(tiny, workers.pieces(tiny), 8) == dict.fromkeys(workers.pieces(tiny), 1)
    one = [("halfcheetah", "mmpo")]
    assert workers.plan_blocks(spec, one, 8) == {one[0]: 1}
    two_runs = sweep.parse(["env=reacher,halfcheetah", "eps=0.015", "seeds=2", "out=/tmp/unused-dir"])
    assert workers.plan_blocks(two_runs, workers.pieces(two_runs), 8)[("halfcheetah", "mmpo")] == 2  # a run each
    # auto on one GPU takes the slot the split uses
    assert workers.resolve(spec, {"JAX_PLATFORMS": "cpu"}) == 1
    assert workers.resolve(sweep.parse(["preset=table3.4", "workers=8", "out=/tmp/unused-dir"]), {}) == 8


def test_a_resumed_piece_keeps_the_split_it_has_on_disk(tmp_path):
    """Block parts or block checkpoints name the split; a whole piece's checkpoints mean 1; the
    workers' plan yields to what is on disk."""
    spec = sweep.parse(["preset=table3.4", f"out={tmp_path}"])
    assert runner.split_on_disk(str(tmp_path), "halfcheetah", "mmpo") is None
    os.makedirs(tmp_path / "checkpoints" / "walker2d__mmpo")
    os.makedirs(tmp_path / "checkpoints" / "halfcheetah__mmpo__host1of3")
    assert runner.split_on_disk(str(tmp_path), "walker2d", "mmpo") == 1
    assert runner.split_on_disk(str(tmp_path), "halfcheetah", "mmpo") == 3
    os.makedirs(tmp_path / "parts")
    (tmp_path / "parts" / "hopper__mmpo__host0of2.npz").write_bytes(b"")
    assert runner.split_on_disk(str(tmp_path), "hopper", "mmpo") == 2
    counts = workers.block_counts(spec, workers.pieces(spec), 8, {})
    assert counts[("halfcheetah", "mmpo")] == 3 and counts[("walker2d", "mmpo")] == 1
    assert counts[("hopper", "mmpo")] == 2 and counts[("reacher", "mmpo")] == 1


def test_baselines_queue_shortest_task_first_and_only_where_missing(tmp_path):
    """The random-action baseline pieces, queued after the training pieces: one per task, the
    shortest task's first (its pieces end first), none for a task whose baseline file exists."""
    spec = sweep.parse(["preset=fig3.6", f"out={tmp_path}"])
    queue = workers.missing_baselines(spec)
    assert [t for t, _ in queue] == ["reacher", "inverted_pendulum", "swimmer", "inverted_double_pendulum",
                                     "hopper", "walker2d", "halfcheetah"]
    assert {g for _, g in queue} == {workers.BASELINE}
    os.makedirs(tmp_path / "parts")
    (tmp_path / "parts" / "random__swimmer.json").write_text("{}")
    assert "swimmer" not in [t for t, _ in workers.missing_baselines(spec)]


def test_child_env_shares_the_gpu_memory():
    env = workers.child_env(4, True, {"CUDA_MPS_PIPE_DIRECTORY": "/tmp/p"}, {workers.PIECE_STOP_ENV: "a/b=1"})
    assert env[workers.MEM_FRACTION_ENV] == "0.225" and env["CUDA_MPS_PIPE_DIRECTORY"] == "/tmp/p"
    assert workers.PIECE_STOP_ENV not in env
    assert workers.child_env(2, True, None, {workers.MEM_FRACTION_ENV: "0.5"})[workers.MEM_FRACTION_ENV] == "0.250"
    assert workers.MEM_FRACTION_ENV not in workers.child_env(2, False, None, {})


def test_a_failing_external_mps_daemon_is_left_out(monkeypatch):
    """CUDA_MPS_PIPE_DIRECTORY names a daemon: used while a JAX client computes through it; one that
    refuses clients (its earlier clients killed) is left out of the children's environment, and the
    daemon itself is not stopped (no folder of ours)."""
    from experiments.bench import procs

    outer = {"CUDA_MPS_PIPE_DIRECTORY": "/tmp/p", "CUDA_MPS_LOG_DIRECTORY": "/tmp/l"}
    monkeypatch.setattr(procs, "mps_client_failure", lambda env: "")
    assert workers._start_mps(True, 2, outer) == (None, None, "the MPS daemon of CUDA_MPS_PIPE_DIRECTORY=/tmp/p")
    refused = "Traceback ...\nRuntimeError: Unable to initialize backend 'cuda'\n"
    monkeypatch.setattr(procs, "mps_client_failure", lambda env: refused)
    mps, root, how = workers._start_mps(True, 2, outer)
    assert root is None and "failed a JAX client (RuntimeError: Unable to initialize backend 'cuda')" in how
    env = workers.child_env(2, True, mps, dict(outer, KEEP="1"))
    assert "CUDA_MPS_PIPE_DIRECTORY" not in env and "CUDA_MPS_LOG_DIRECTORY" not in env and env["KEEP"] == "1"
    assert workers.failure_advice(False, how) == ""
    assert "echo quit | nvidia-cuda-mps-control" in workers.failure_advice(True, how)


def test_child_refuses_a_piece_not_in_the_sweep(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert worker_child.main(["point_mass", "trpo", *TINY, "out=never"]) == 2
    assert "point_mass/trpo is not a piece of this sweep; pieces: point_mass/mmpo, point_mass/ppo" in \
        capsys.readouterr().err
    assert worker_child.main(["hopper", workers.BASELINE, *TINY, "out=never"]) == 2  # not a task of it
    assert "hopper/@random is not a piece of this sweep" in capsys.readouterr().err
    assert os.listdir(tmp_path) == []


def test_interrupt_reaches_every_worker_and_starts_no_more(monkeypatch, capsys):
    """SIGTERM (or Ctrl-C) in the parent: SIGINT to each running worker, no new piece, interrupted."""
    import signal
    import threading
    import time

    started = []

    class Sleeper:  # a worker that waits until interrupted, then exits as a sweep does (130)
        def __init__(self, spec, task, group, env, console, block=None):
            self.tag, self.nice = f"{task}/{group}", env[worker_child.NICE_ENV]
            code = ("import time\nfrom experiments.worker_child import accept_interrupts\naccept_interrupts()\n"
                    "try:\n    time.sleep(120)\nexcept KeyboardInterrupt:\n    raise SystemExit(130)")
            self.proc = subprocess.Popen([sys.executable, "-c", code])
            started.append(self)

        def finished(self):
            return self.proc.poll() is not None

    def interrupt():
        t0 = time.perf_counter()
        while len(started) < 2 and time.perf_counter() - t0 < 60:
            time.sleep(0.05)
        time.sleep(1.0)  # the sleepers are inside time.sleep
        os.kill(os.getpid(), signal.SIGTERM)

    monkeypatch.setattr(workers, "Worker", Sleeper)
    spec = sweep.parse([w for w in TINY if not w.startswith("algo=")] + ["algo=mmpo,ppo,trpo", "out=x"])
    todo = [(task, group, None) for task, group in workers.pieces(spec)]
    assert len(todo) == 3
    timer = threading.Thread(target=interrupt, daemon=True)
    timer.start()
    t0 = time.perf_counter()
    console = workers.Console(runner.Progress("off"), len(todo))
    failed, interrupted = workers._schedule(spec, todo, 2, {}, console, {})
    timer.join()
    assert interrupted and failed == [] and time.perf_counter() - t0 < 60
    assert [w.tag for w in started] == ["point_mass/mmpo", "point_mass/ppo"]  # the third never started
    assert [w.nice for w in started] == ["0", "1"]  # each worker's niceness: its start rank
    assert [w.proc.returncode for w in started] == [130, 130]


def _state(pid: int) -> str:
    """The process's state letter in /proc ("gone" once reaped; "Z" a zombie not yet reaped)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0]
    except FileNotFoundError:
        return "gone"


@pytest.mark.parametrize("watch", [True, False], ids=["watched", "unwatched"])
def test_worker_ends_when_its_parent_is_killed(watch, child_env):
    """A parent killed outright (a `timeout -k` SIGKILL) leaves no worker holding the card: the
    watched child ends within seconds; the unwatched control outlives its parent."""
    import time

    grandchild = ("import os, time\nfrom experiments import worker_child\n"
                  + ("worker_child.watch_parent(os.getppid(), 0.05)\n" if watch else "")
                  + "print('ready', flush=True)\ntime.sleep(60)")
    code = ("import subprocess, sys, time\n"
            f"c = subprocess.Popen([sys.executable, '-c', {grandchild!r}], stdout=subprocess.PIPE, text=True)\n"
            "c.stdout.readline()\nprint(c.pid, flush=True)\ntime.sleep(60)")
    parent = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True,
                              env=child_env({"JAX_PLATFORMS": "cpu"}))
    pid = int(parent.stdout.readline())
    parent.kill()
    parent.wait()
    t0 = time.perf_counter()
    while _state(pid) not in ("gone", "Z") and time.perf_counter() - t0 < (20 if watch else 1.5):
        time.sleep(0.05)
    ended = _state(pid) in ("gone", "Z")
    if not ended:
        os.kill(pid, 9)
    assert ended == watch


# ------------------------------------------------------------------------------------ end to end

@pytest.fixture(scope="module")
def cli(tmp_path_factory, child_env):
    """`python -m experiments.sweep TINY words` in a shared folder, every run (and its workers) with
    the session's compilation cache (the same programs compile once)."""
    root = tmp_path_factory.mktemp("workers")
    env = child_env({"JAX_PLATFORMS": "cpu"})

    def run(words, extra_env=None):
        return subprocess.run([sys.executable, "-m", "experiments.sweep", *TINY, *words], cwd=root,
                              env={**env, **(extra_env or {})}, capture_output=True, text=True, timeout=600)
    run.root = root
    return run


@pytest.fixture(scope="module")
def reference(cli):
    p = cli(["out=one", "workers=1"])
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    assert "workers:" not in p.stdout  # one process, as without the key
    return cli.root / "one"


def _same_results(a, b):
    """Bitwise: each piece is the same program with the same seeds, whichever process runs it."""
    ma, mb = load_npz(a / "metrics.npz"), load_npz(b / "metrics.npz")
    assert sorted(ma) == sorted(mb) and "point_mass/ppo/episode_return" in ma
    for k in ma:
        np.testing.assert_array_equal(ma[k], mb[k], err_msg=k)
    ra, rb = (json.loads((d / "results.json").read_text()) for d in (a, b))
    assert ra["random"] == rb["random"] and ra["tasks"] == rb["tasks"]
    assert [g["group"] for g in ra["groups"]] == [g["group"] for g in rb["groups"]] == ["mmpo", "ppo"]
    for ga, gb in zip(ra["groups"], rb["groups"]):
        assert {k: ga[k] for k in SCORES} == {k: gb[k] for k in SCORES}
        assert ga["timing"]["env_steps"] == gb["timing"]["env_steps"] > 0
    for name in ("summary.csv", "normalized.csv"):
        assert (a / name).read_text() == (b / name).read_text(), name
    # summary.md differs only in the run directory, the command and the timing table
    md = [(d / "summary.md").read_text().split("## Timing")[0].splitlines() for d in (a, b)]
    assert [x for x in md[0] if not x.startswith(("Run directories", "Command"))] == \
        [x for x in md[1] if not x.startswith(("Run directories", "Command"))]


def _files(d):
    """The run directory's files; under checkpoints/ only <piece>/<iteration> (orbax names and
    splits its data files as it likes)."""
    paths = (os.path.relpath(os.path.join(r, f), d) for r, _, fs in os.walk(d) for f in fs)
    return sorted({"/".join(p.split("/")[:3]) if p.startswith("checkpoints/") else p for p in paths})


@pytest.mark.slow
def test_two_workers_equal_one_process(cli, reference):
    p = cli(["out=two", "workers=2"])
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    out = p.stdout
    assert ("workers: 2 piece(s) and 1 random-action baseline(s) in 2 process(es) at a time; "
            "plain processes (no GPU)") in out
    for tag in ("point_mass/mmpo", "point_mass/ppo"):  # both workers' lines on the parent's console
        assert f"[{tag}] 512/512 steps per run (100%)" in out and f"[{tag}] done: 4 iterations" in out
    assert runner.RELAY_MARK not in out
    assert out.count("random-action baseline:") == 1 and "total wall time" in out
    # the baseline is a piece of its own, queued after the training pieces: it starts once one ends
    assert out.index("random-action baseline:") > out.index("done: 4 iterations")
    two = cli.root / "two"
    assert _files(two) == _files(reference)
    _same_results(reference, two)

    # a finished run directory takes another worker count (not part of its identity): only the report
    p = cli(["out=one", "workers=2"])
    assert p.returncode == 0, p.stderr[-3000:]
    assert "[point_mass/ppo] already finished" in p.stdout and "compiled" not in p.stdout
    _same_results(reference, cli.root / "one")


@pytest.mark.slow
def test_killed_worker_resumes(cli, reference):
    hook = {workers.PIECE_STOP_ENV: "point_mass/ppo=1:kill"}  # SIGKILL right after its first checkpoint
    p = cli(["out=killed", "workers=2"], hook)
    assert p.returncode == 1, p.stdout[-2000:] + p.stderr[-3000:]
    assert "piece point_mass/ppo failed (killed by SIGKILL); rerun the same command to resume it" in p.stderr
    assert "[point_mass/mmpo] done: 4 iterations" in p.stdout  # the other piece went on
    d = cli.root / "killed"
    assert (d / "parts" / "point_mass__mmpo.npz").exists() and not (d / "parts" / "point_mass__ppo.npz").exists()
    assert (d / "checkpoints" / "point_mass__ppo" / "2").is_dir() and not (d / "results.json").exists()
    rep = cli.root / "killed-rep"
    assert report.main([str(d), "--partial", "--out", str(rep)]) == 0  # the finished piece alone
    run = report.load([str(rep)])
    assert [g["group"] for g in run["groups"]] == ["mmpo"] and run["unfinished"] == [f"{d}: point_mass/ppo"]
    assert not (d / "results.json").exists()

    p = cli(["out=killed", "workers=2"])
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    assert "[point_mass/mmpo] already finished" in p.stdout
    assert "[point_mass/ppo] resumed from checkpoint at iteration 2/4" in p.stdout
    _same_results(reference, d)


@pytest.mark.slow
def test_a_piece_split_into_blocks_equals_one_process_and_resumes(cli, reference):
    """The PPO piece as two blocks of its four runs, one worker each: the same results as one
    process; killed after their first checkpoint, the blocks resume under the split they have on
    disk, here in one process (workers=1)."""
    split = {workers.BLOCKS_ENV: "point_mass/ppo=2"}
    p = cli(["out=split", "workers=3"], split)
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    out = p.stdout
    assert "[point_mass/ppo] runs split into 2 blocks, one worker each" in out
    assert "workers: 2 piece(s) as 3 programs and 1 random-action baseline(s)" in out
    for tag in ("point_mass/ppo#1of2", "point_mass/ppo#2of2"):
        assert f"[{tag}] done: 4 iterations" in out, out
    assert "[point_mass/ppo] merged the parts of 2 block(s)" in out
    d = cli.root / "split"
    parts = sorted(os.listdir(d / "parts"))
    assert "point_mass__ppo__host0of2.npz" in parts and "point_mass__ppo__host1of2.npz" in parts
    _same_results(reference, d)

    hook = {**split, workers.PIECE_STOP_ENV: "point_mass/ppo=1:kill"}  # both blocks, after 2 of 4 iterations
    p = cli(["out=split-killed", "workers=3"], hook)
    assert p.returncode == 1, p.stdout[-2000:] + p.stderr[-3000:]
    assert "piece point_mass/ppo#1of2 failed (killed by SIGKILL)" in p.stderr
    d = cli.root / "split-killed"
    assert (d / "checkpoints" / "point_mass__ppo__host1of2" / "2").is_dir()
    p = cli(["out=split-killed", "workers=1"])  # one process: the blocks on disk, one after another
    assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
    for tag in ("point_mass/ppo#1of2", "point_mass/ppo#2of2"):
        assert f"[{tag}] resumed from checkpoint at iteration 2/4" in p.stdout, p.stdout
    assert "[point_mass/ppo] merged the parts of 2 block(s)" in p.stdout
    _same_results(reference, d)


def test_a_worker_accepts_sigint_when_started_with_it_ignored():
    """A sweep started as `cmd &` by a shell without job control inherits SIGINT ignored; the worker
    restores it, so the parent's SIGINT still stops it (exit 130 from KeyboardInterrupt)."""
    import signal

    code = ("import os, signal, time\nfrom experiments.worker_child import accept_interrupts\n"
            "accept_interrupts()\ntry:\n    os.kill(os.getpid(), signal.SIGINT)\n    time.sleep(1)\n"
            "except KeyboardInterrupt:\n    raise SystemExit(130)\nraise SystemExit(1)")
    ignored = lambda: signal.signal(signal.SIGINT, signal.SIG_IGN)  # noqa: E731  (as `cmd &` starts it)
    proc = subprocess.run([sys.executable, "-c", code], preexec_fn=ignored, timeout=60)
    assert proc.returncode == 130
    without = subprocess.run([sys.executable, "-c", code.replace("accept_interrupts()\n", "")],
                             preexec_fn=ignored, timeout=60)
    assert without.returncode == 1  # the ignored SIGINT is what the worker has to undo


def test_worker_lowers_its_cpu_priority_by_its_rank():
    """`worker_child.lower_priority` adds NICE_ENV to the process' niceness (in a child: a test
    process must keep its own)."""
    code = ("import os\nfrom experiments.worker_child import lower_priority\nbase = os.nice(0)\n"
            "print(lower_priority({'MMPO_WORKER_NICE': '3'}) - base, lower_priority({}) - base)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert p.stdout.split() == ["3", "3"]
