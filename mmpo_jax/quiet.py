"""Quiet imports of MJX and brax: the two notices they print on every run, and nothing else.

- `mujoco.mjx` tries the optional NVIDIA Warp backend on import and, when it is not installed,
  prints "Failed to import warp: ..." and "Failed to import mujoco_warp: ..." to stdout. This
  library does not use that backend, so those two lines are dropped; anything else the import
  prints is passed on.
- brax's `mjcf.load` warns on every call that brax's own pipelines are not maintained any more
  (this library runs brax's environments on the MJX pipeline). That one UserWarning is ignored.
"""

from __future__ import annotations

import contextlib
import io
import sys
import warnings

WARP_NOTICES = ("Failed to import warp:", "Failed to import mujoco_warp:")
BRAX_NOTICE = r"Brax System, piplines and environments are not actively being maintained"


def import_mjx() -> None:
    """Import `mujoco.mjx` (once per process) without its Warp notices; idempotent and cheap after."""
    if "mujoco.mjx" in sys.modules:
        return
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        import mujoco.mjx  # noqa: F401
    rest = [line for line in buf.getvalue().splitlines(keepends=True) if not line.startswith(WARP_NOTICES)]
    sys.stdout.write("".join(rest))


def import_brax() -> None:
    """`import_mjx`, and ignore brax's maintenance notice (only that message, only from brax.io.mjcf)."""
    import_mjx()
    warnings.filterwarnings("ignore", message=BRAX_NOTICE, category=UserWarning, module=r"brax\.io\.mjcf")
