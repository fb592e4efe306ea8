"""The difference of two pooled sets of runs' sampled-action final returns on one task, with a 90%
bootstrap interval: for comparisons `experiments.ablation` does not make (seed blocks, devices),
where the runs' configuration labels differ between run directories.

    python results/ablation/pooled_difference.py TASK A_RUN[:LABEL] [...] -- B_RUN[:LABEL] [...]

A_RUN / B_RUN: run directories (their results.json); LABEL: the index of the configuration label in
that run's group (default 0). Prints each side's mean ± std (ddof=0) over its pooled runs and
mean(B) - mean(A) with the 5% and 95% quantiles of 20,000 bootstrap draws (each side's runs
resampled with replacement; numpy's default_rng(0)). Runs that share seeds are counted as
independent, which makes the interval narrower than it should be.
"""

import json
import os
import sys

import numpy as np

DRAWS = 20_000


def scores(task: str, run: str) -> np.ndarray:
    """Per-seed sampled-action returns of configuration LABEL of `run`'s group on `task`."""
    path, _, label = run.partition(":")
    with open(os.path.join(path, "results.json")) as f:
        groups = [g for g in json.load(f)["groups"] if g["task"] == task]
    if not groups:
        raise SystemExit(f"{path}: no group on task {task!r}")
    return np.asarray(groups[0]["sampled"][int(label or 0)], float)


def pooled_difference(a: np.ndarray, b: np.ndarray, draws: int = DRAWS) -> tuple[float, float, float]:
    """mean(b) - mean(a) and the 5% / 95% quantiles of its bootstrap distribution."""
    rng = np.random.default_rng(0)
    d = np.array([rng.choice(b, b.size).mean() - rng.choice(a, a.size).mean() for _ in range(draws)])
    return float(b.mean() - a.mean()), float(np.percentile(d, 5)), float(np.percentile(d, 95))


def main(argv: list[str]) -> None:
    if len(argv) < 4 or "--" not in argv[1:-1]:
        raise SystemExit(__doc__)
    task, rest = argv[0], argv[1:]
    cut = rest.index("--")
    a = np.concatenate([scores(task, r) for r in rest[:cut]])
    b = np.concatenate([scores(task, r) for r in rest[cut + 1:]])
    diff, lo, hi = pooled_difference(a, b)
    print(f"A: {a.mean():.2f} ± {a.std():.2f} ({a.size} runs)  B: {b.mean():.2f} ± {b.std():.2f} ({b.size} runs)  "
          f"B - A: {diff:+.2f}, 90% interval {lo:+.2f} to {hi:+.2f}")


if __name__ == "__main__":
    main(sys.argv[1:])
