"""JAX's persistent compilation cache for sweeps (the sweep key `compile_cache`).

A program compiled once loads from disk whenever it is built again with the same static configuration,
shapes, jax/XLA version and device: a rerun of a command, a resumed sweep, another grid of the same
shapes (hyperparameters are inputs, not constants), each worker process of one sweep. Only programs
that took at least `jax_persistent_cache_min_compile_time_secs` (JAX's default: 1 s) to compile are
stored; the cache has no size limit, and deleting the folder is always safe.

    compile_cache=auto  (default) a folder already chosen for JAX in this process or by
                        $JAX_COMPILATION_CACHE_DIR, else $XDG_CACHE_HOME/mmpo_jax/xla
                        (~/.cache/mmpo_jax/xla); no cache where that folder cannot be made or
                        $JAX_ENABLE_COMPILATION_CACHE is false
    compile_cache=off   no persistent cache
    compile_cache=DIR   that folder
"""

from __future__ import annotations

import os
from typing import Mapping, MutableMapping

from experiments import files

ENV_DIR = "JAX_COMPILATION_CACHE_DIR"
ENV_ENABLE = "JAX_ENABLE_COMPILATION_CACHE"
CHOICES = "auto, off, or a folder"


def default_dir(environ: Mapping[str, str]) -> str:
    """$XDG_CACHE_HOME/mmpo_jax/xla, or ~/.cache/mmpo_jax/xla."""
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "mmpo_jax", "xla")


def resolve(setting: str, environ: Mapping[str, str], configured: str | None = None) -> tuple[str | None, str]:
    """(folder or None for no cache, why) for a `compile_cache` value; nothing is created.

    configured: the folder JAX already has in this process (`jax.config.jax_compilation_cache_dir`),
    which `auto` keeps. An explicit folder that cannot be made raises ValueError naming it."""
    if setting == "off":
        return None, "off"
    if setting != "auto":
        why = files.creatable(setting)
        if why is not None:
            raise ValueError(f"compile_cache={setting!r}: {why}; valid choices: {CHOICES}")
        return os.path.abspath(setting), "given"
    if environ.get(ENV_ENABLE, "").strip().lower() in ("0", "false", "no", "off"):
        return None, f"off: ${ENV_ENABLE}={environ[ENV_ENABLE]}"
    if configured:
        return configured, "set for JAX in this process"
    if environ.get(ENV_DIR):
        return environ[ENV_DIR], f"${ENV_DIR}"
    folder = default_dir(environ)
    why = files.creatable(folder)
    return (None, f"off: {why}") if why is not None else (folder, "the default; compile_cache=off for none")


def exports(folder: str | None) -> dict[str, str | None]:
    """The environment variables that give a child process the same cache (None: unset it)."""
    return {ENV_ENABLE: "false", ENV_DIR: None} if folder is None else {ENV_ENABLE: None, ENV_DIR: folder}


def apply(folder: str | None, environ: MutableMapping[str, str] = os.environ) -> None:
    """Point this process' JAX at `folder` (None: no persistent cache) before anything compiles, and
    export it (`exports`), so that the sweep's worker processes use the same cache."""
    import jax

    if folder is None:
        jax.config.update("jax_enable_compilation_cache", False)
    else:
        os.makedirs(folder, exist_ok=True)
        if jax.config.jax_compilation_cache_dir != folder:
            jax.config.update("jax_compilation_cache_dir", folder)
    for name, value in exports(folder).items():
        if value is None:
            environ.pop(name, None)
        else:
            environ[name] = value
