"""`python -m experiments.bench MODE[,MODE...] key=value ...`: set up the process, run the modes, write
the results (`experiments.bench.results`). Bad input exits with status 2, before anything is written.

    python -m experiments.bench raw tasks=all batches=1,4096 steps=50 repeats=2
    python -m experiments.bench train tasks=all runs=12 num_envs=16 iterations=8 procs=7
    python -m experiments.bench brax_ppo ppo_sides=brax_own,ours
    python -m experiments.bench table3_4 tasks=all concurrency=7 mps=1
    python -m experiments.bench solver tasks=hopper,halfcheetah ls_iterations=8 batch=8 steps=150
    python -m experiments.bench cholesky tasks=all batch=8 steps=300
    python -m experiments.bench integrator tasks=hopper,walker2d batch=8 steps=300
    python -m experiments.bench contacts tasks=hopper,walker2d,halfcheetah batch=192 steps=100
    python -m experiments.bench warp tasks=all batches=96,192 steps=100 repeats=3
"""

from __future__ import annotations

import os
import sys
import threading
import warnings

import jax

from experiments.bench import procs
from experiments.bench.common import Budget, card_name, install_compile_counter
from experiments.bench.flags import ALONE, parse_flags
from mmpo_jax import xla_flags


def _alone(mode, flags, words):
    """raw / solver / cholesky / integrator / contacts / warp: their own Recorder file."""
    from experiments.bench import raw, solver, warp_mode
    from experiments.bench.results import Recorder

    run, table = {"raw": (raw.run_raw, raw.raw_table), "solver": (solver.run_solver, solver.solver_table),
                  "cholesky": (solver.run_cholesky, solver.cholesky_table),
                  "integrator": (solver.run_integrator, solver.integrator_table),
                  "contacts": (solver.run_contacts, solver.contacts_table),
                  "warp": (warp_mode.run_warp, warp_mode.warp_table)}[mode]
    if mode == "warp":
        warp_mode.check(flags)  # bad flags or a missing package: exit 2 before any file exists
    rec = Recorder(flags["out"], mode, flags, card_name(), table)
    if mode == "raw" and int(flags["procs"]) > 1 and not flags["_sync"]:
        procs.merge_raw_children(procs.run_children("raw", flags, words)[0], rec)
    else:
        run(flags, rec)
    print(f"\nwrote {rec.json_path} and {rec.md_path}\n")
    print(rec.markdown(), flush=True)


def _joined(modes, flags, words):
    """train / brax_ppo / ours_ppo / table3_4 in order, into one ResultsDoc under one time budget."""
    from experiments.bench import ppo, protocol, train_mode
    from experiments.bench.results import ResultsDoc, throughput_markdown

    for cat in (DeprecationWarning, FutureWarning):  # brax / MJX deprecations, also in compile threads
        warnings.filterwarnings("ignore", category=cat)
    install_compile_counter()
    doc = ResultsDoc(flags["out"], flags, card_name())
    doc.write()
    budget = Budget(flags["max_seconds"], flags["hard_seconds"], doc)
    if "train" in modes and int(flags["compile_workers"]) > 0 and flags["early_compiles"] == "1":
        train_mode.start_train_compiles(flags)
    for m in modes:
        if m == "train" and int(flags["procs"]) > 1 and not flags["_sync"]:
            procs.merge_train_children(procs.run_children("train", flags, words)[0], doc)
        elif m == "train":
            train_mode.run_train(flags, doc, budget)
        elif m in ("brax_ppo", "ours_ppo"):
            ppo.run_ppo(flags, doc, budget, sides=["ours"] if m == "ours_ppo" else None)
        elif m == "table3_4":
            protocol.run_table3_4(flags, doc, budget)
    doc.note(f"finished at {budget.elapsed():.0f} s")
    train_mode.stop_train_compiles()
    print(f"\nwrote {doc.json_path}, {doc.md_path} and {doc.latest_path} ({budget.elapsed():.0f} s)\n")
    print(throughput_markdown(doc.doc), flush=True)


def main(argv=None):
    words = list(sys.argv[1:] if argv is None else argv)
    mode, flags = parse_flags(words)
    if flags["command_buffers"] == "1":  # before the backend starts; children inherit XLA_FLAGS
        xla_flags.enable_loop_command_buffers()
    if flags["async_copies"] == "0":
        xla_flags.disable_async_copies()
    modes = [m for m in mode.split(",") if m]
    if flags["_sync"]:
        procs.set_turn(procs.GpuTurn(flags["_sync"], flags["_procs"], flags["_index"],
                                     wait_s=0.8 * (float(flags["max_seconds"]) or 1500.0)))
    elif int(flags["procs"]) > 1 or "table3_4" in modes:
        os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")  # the children need the memory
    print(f"jax {jax.__version__} on {jax.devices()[0].device_kind} ({jax.devices()[0].platform})", flush=True)
    if modes[0] in ALONE:
        _alone(modes[0], flags, words)
        return
    _joined(modes, flags, words)
    stragglers = [t for t in threading.enumerate() if t.name.startswith("bench-compile") and t.is_alive()]
    if stragglers and argv is None:  # compiles nobody will time: do not wait for them at exit
        sys.stderr.flush()
        os._exit(0)


def cli():
    """Bad input (a SystemExit carrying a message) exits with status 2 (experiments.cli)."""
    from experiments.cli import run

    run(main)
