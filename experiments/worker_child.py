"""`python -m experiments.worker_child TASK GROUP WORD...`: one worker of `workers=N`
(experiments/workers.py starts it): the piece TASK x GROUP of the sweep the words describe, on one
device, with relayed progress lines and no report."""

from __future__ import annotations

import sys

from mmpo_jax import xla_flags
from mmpo_jax.config import ConfigError

from experiments import runner
from experiments.workers import pieces


def main(argv: list[str]) -> int:
    """Run one piece; exit status 2 for words that do not parse or a piece the sweep does not have."""
    task, group, words = argv[0], argv[1], argv[2:]
    xla_flags.enable_loop_command_buffers()
    from experiments import sweep

    try:
        spec = sweep.parse(words)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    if (task, group) not in pieces(spec):
        print(f"error: {task}/{group} is not a piece of this sweep; pieces: "
              + ", ".join(f"{t}/{g}" for t, g in pieces(spec)), file=sys.stderr)
        return 2
    spec.progress = "off" if spec.progress == "off" else "relay"
    spec.devices, spec.workers = 1, 1
    return runner.run_sweep(spec, only=(task, group))


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
