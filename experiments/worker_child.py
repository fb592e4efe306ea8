"""`python -m experiments.worker_child TASK GROUP WORD...`: one worker of `workers=N`
(experiments/workers.py starts it): the piece TASK x GROUP of the sweep the words describe, on one
device, with relayed progress lines and no report (with MMPO_WORKER_BLOCK=I/K set: block I of the
piece's runs split K ways, parts/TASK__GROUP__hostIofK.npz); GROUP `workers.BASELINE`: TASK's random-action
baseline (parts/random__TASK.json). It ends itself (SIGKILL) when the parent is
gone, killed or not: its work since the last checkpoint goes, as in a killed sweep, and the card is
free for the rerun that resumes it."""

from __future__ import annotations

import os
import signal
import sys
import threading
import time

PARENT_ENV = "MMPO_SWEEP_PARENT"  # the parent's pid (experiments.workers sets it)
NICE_ENV = "MMPO_WORKER_NICE"  # the CPU niceness the worker adds to its own (experiments.workers sets it)
BLOCK_ENV = "MMPO_WORKER_BLOCK"  # "I/K": train block I of the piece's runs split K ways (experiments.workers sets it)


def lower_priority(environ=os.environ) -> int:
    """Add environ[NICE_ENV] (an integer >= 0; absent: 0) to this process' CPU niceness; returns the
    niceness now. The parent gives each worker its start rank, so where the workers' programs compile
    at once on the host's cores, the longest piece (started first) compiles fastest."""
    inc = int(environ.get(NICE_ENV) or 0)
    return os.nice(inc) if inc > 0 else os.nice(0)


def watch_parent(parent: int, poll_s: float = 0.5) -> threading.Thread:
    """A daemon thread that SIGKILLs this process once its parent process is no longer `parent`
    (it died and this one was adopted); it runs while XLA computes, which releases the GIL."""
    def watch():
        while os.getppid() == parent:
            time.sleep(poll_s)
        os.kill(os.getpid(), signal.SIGKILL)

    t = threading.Thread(target=watch, name="watch-parent", daemon=True)
    t.start()
    return t


def accept_interrupts() -> None:
    """Let SIGINT raise KeyboardInterrupt here even where this process inherited it ignored: a shell
    without job control starts `cmd &` with SIGINT ignored, and its children inherit that, but the
    parent stops its workers with SIGINT (each then checkpoints its chunk in flight and stops; the
    sweep's own handler, experiments/interrupts.py, takes over SIGINT once the piece starts)."""
    signal.signal(signal.SIGINT, signal.default_int_handler)


def main(argv: list[str]) -> int:
    """Run one piece; exit status 2 for words that do not parse or a piece the sweep does not have."""
    accept_interrupts()
    lower_priority()
    task, group, words = argv[0], argv[1], argv[2:]
    if os.environ.get(PARENT_ENV, "").isdigit():
        watch_parent(int(os.environ[PARENT_ENV]))
    # imported here: `watch_parent` alone (its test) needs neither jax nor the runner
    from mmpo_jax import xla_flags
    from mmpo_jax.config import ConfigError

    from experiments import runner
    from experiments.workers import BASELINE, pieces

    xla_flags.enable_loop_command_buffers()
    from experiments import sweep

    try:
        spec = sweep.parse(words)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    known = (task in spec.tasks) if group == BASELINE else ((task, group) in pieces(spec))
    if not known:
        print(f"error: {task}/{group} is not a piece of this sweep; pieces: "
              + ", ".join(f"{t}/{g}" for t, g in pieces(spec)), file=sys.stderr)
        return 2
    spec.progress = "off" if spec.progress == "off" else "relay"
    spec.devices, spec.workers = 1, 1
    if group == BASELINE:
        return runner.run_baseline(spec, task)
    block = os.environ.get(BLOCK_ENV)
    return runner.run_sweep(spec, only=(task, group), block=tuple(int(x) for x in block.split("/")) if block else None)


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
