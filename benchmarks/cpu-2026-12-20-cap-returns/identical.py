"""Which metrics of two run directories are bit-identical, and the first iteration where the
episode returns differ per run: `python benchmarks/cpu-2026-12-20-cap-returns/identical.py BASE NEW`."""
import sys

import numpy as np

a, b = (np.load(f"{d}/metrics.npz") for d in sys.argv[1:3])
same = [k for k in a.files if np.array_equal(a[k], b[k], equal_nan=True)]
print(f"{len(same)} of {len(a.files)} metrics bit-identical")
k = next(k for k in a.files if k.endswith("episode_return"))
d = np.nan_to_num(np.abs(a[k] - b[k])) > 0
print("first differing iteration per run:", np.where(d.any(-1), d.argmax(-1), -1).ravel().tolist())
