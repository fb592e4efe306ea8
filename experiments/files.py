"""Atomic result files (temp file in the same directory + os.replace) and JSON helpers."""

from __future__ import annotations

import io
import json
import math
import os
import re
import tempfile
from typing import Any

import numpy as np


def card_slug(device_kind: str) -> str:
    """A card's name for file names: "NVIDIA H100 80GB HBM3" -> "nvidia-h100-80gb-hbm3"."""
    return re.sub(r"[^A-Za-z0-9]+", "-", device_kind).strip("-").lower()


def umask() -> int:
    """The process' file mode creation mask (read from /proc where it can be, so no other thread
    ever sees a changed mask; else set and restored)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def atomic_write_bytes(path: str, data: bytes) -> None:
    """Write `data` to `path` so that readers see the old file or the whole new one, never a part.
    The file gets the mode a plain open() would give it (0o666 less the umask), not mkstemp's 0o600."""
    d = os.path.dirname(os.path.abspath(path))
    os.makedirs(d, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=d, prefix="." + os.path.basename(path) + ".", suffix=".tmp")
    try:
        os.fchmod(fd, 0o666 & ~umask())
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: str, text: str) -> None:
    atomic_write_bytes(path, text.encode())


def jsonable(x: Any) -> Any:
    """Numpy scalars/arrays -> lists and floats; non-finite floats -> None (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        x = float(x)
        return x if math.isfinite(x) else None
    if isinstance(x, (np.integer,)):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def atomic_write_json(path: str, obj: Any) -> None:
    atomic_write_text(path, json.dumps(jsonable(obj), indent=2, allow_nan=False) + "\n")


def atomic_savez(path: str, arrays: dict[str, np.ndarray]) -> None:
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    atomic_write_bytes(path, buf.getvalue())


def load_npz(path: str) -> dict[str, np.ndarray]:
    with np.load(path) as z:
        return {k: z[k] for k in z.files}


def floats(x: Any) -> np.ndarray:
    """A JSON list (None = NaN) back to a float array."""
    return np.array(jsonable_back(x), dtype=float)


def jsonable_back(x: Any) -> Any:
    if isinstance(x, list):
        return [jsonable_back(v) for v in x]
    return math.nan if x is None else x


def creatable(out: str) -> str | None:
    """None when directory `out` exists or can be made, else why not. Probes by creating (and at
    once removing) a temporary directory in `out` or its nearest existing ancestor: nothing stays."""
    probe_in = os.path.abspath(out)
    while not os.path.isdir(probe_in):
        if os.path.exists(probe_in):
            return f"{probe_in} is not a directory"
        probe_in = os.path.dirname(probe_in)
    try:
        os.rmdir(tempfile.mkdtemp(dir=probe_in, prefix=".probe-"))
    except OSError as e:
        return f"cannot create a directory in {probe_in} ({e.strerror or e})"
    return None
