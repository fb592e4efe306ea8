"""Command-line experiments: sweep, report, bench."""
