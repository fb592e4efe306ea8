"""`python -m experiments.bench MODE key=value ...` (see `experiments.bench.cli`)."""

from experiments.bench.cli import cli

cli()
