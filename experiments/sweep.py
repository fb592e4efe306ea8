"""`python -m experiments.sweep key=value ...`: a grid of hyperparameters x seeds x tasks, one
vmapped, once-compiled program per task and algorithm group, written to a run directory.

    python -m experiments.sweep                                   # MMPO, thesis defaults, InvertedPendulum
    python -m experiments.sweep preset=table3.4 env=hopper seeds=3
    python -m experiments.sweep algo=mmpo eps=0.01,0.015,0.02 beta=none,-0.003 env=all
    python -m experiments.sweep algo=fppo alpha=-1 beta_f=2.0 total_steps=200000

Every word is `key=value`; a comma list makes a grid (hyperparameters: points of one program;
shape-changing keys such as minibatch_size: separate programs). `beta=none` switches MMPO's entropy
term off. `python -m experiments.sweep help` lists the keys. Everything is validated before any
work: a bad word prints what is wrong and the valid choices, exits with status 2, and creates nothing.
Rerunning the same command on an existing run directory resumes from its last checkpoint.
"""

from __future__ import annotations

import difflib
import hashlib
import itertools
import json
import math
import os
import sys
from typing import Any

from mmpo_jax import config, envs, xla_flags
from mmpo_jax.config import ALGO_HPARAMS, ALGOS, HPARAM_NAMES, ConfigError

from experiments import compile_cache
from experiments import presets as presets_lib
from experiments.spec import NON_IDENTITY, GroupSpec, SweepSpec, UsageError, hp_from_json, hp_to_json  # noqa: F401

# keys of the sweep itself (not of one run)
GENERAL_KEYS = {
    "algo": f"algorithm(s): {', '.join(ALGOS)} (comma list: one group each)",
    "env": "task name, comma list, or 'all' (the seven thesis tasks)",
    "seeds": "number of seeds (6 -> seeds 0..5) or a comma list of seed integers",
    "preset": f"one of {', '.join(presets_lib.PRESETS)} (explicit keys override it)",
    "out": "run directory (default: runs/<name>)",
    "name": "run name under runs/ when out= is not given",
    "checkpoint_every": "iterations per jitted chunk; a checkpoint and a progress line follow each chunk (default: auto, ~20 chunks)",
    "progress": "on, off or auto (auto: in-place line on a terminal, one line per chunk otherwise)",
    "devices": "all (default: every local device) or a count: the runs (configs x seeds) are sharded over them; 1 = no sharding",
    "distributed": "auto (default), on or off: jax.distributed over several hosts, each training a block of the runs (docs/MULTI_GPU.md)",
    "workers": "auto (default) or a count: the task x group programs run side by side as worker processes "
               "on one GPU (through an MPS daemon where one can be started), each with 0.9/N of its memory "
               "and one device, into one run directory and report; auto: one per program on a host with "
               "one GPU (at most 8), else 1 (CPU: 1, one process as ever); with more workers than programs "
               "the longest program's runs are split into blocks, one worker each; N > 1 needs devices=1 "
               "or all and distributed off",
    "tensorboard": "on (default) or off: TensorBoard event files under <out>/tensorboard/, one run per grid point x seed, "
                   "written as each chunk finishes (tensorboard --logdir runs/)",
    "compile_cache": "auto (default), off or a folder: JAX's persistent compilation cache, so a rerun, a resume or "
                     "another grid of the same shapes loads its programs instead of compiling them; auto: "
                     "$JAX_COMPILATION_CACHE_DIR, else ~/.cache/mmpo_jax/xla (experiments/compile_cache.py)",
}
STATIC_KEYS = tuple(config.STATIC_KEYS)  # declared once, on the StaticConfig fields
ALL_KEYS = tuple(GENERAL_KEYS) + STATIC_KEYS + HPARAM_NAMES

DEFAULT_ALGO = "mmpo"
DEFAULT_TASKS = ("inverted_pendulum",)
DEFAULT_SEEDS = 6
DEFAULT_TOTAL_STEPS = 1_000_000


# ----------------------------------------------------------------------------------------- parsing

def _suggest(word: str, choices) -> str:
    close = difflib.get_close_matches(word, list(choices), n=3)
    return f" (did you mean {' or '.join(close)}?)" if close else ""


def _parse_int(key: str, s: str, minimum: int = 1) -> int:
    try:
        f = float(s)  # accept 1e6
        if not math.isfinite(f) or f != int(f):
            raise ValueError
        v = int(f)
    except ValueError:
        raise UsageError(f"{key}={s!r} is not an integer") from None
    if v < minimum:
        raise UsageError(f"{key}={s!r} is out of range; expected an integer >= {minimum}")
    return v


def _parse_count_or(key: str, s: str, word: str) -> int | str:
    """`word` itself or an integer >= 1 (`devices=all`, `workers=auto`)."""
    if s == word:
        return s
    try:
        return _parse_int(key, s)
    except UsageError:
        raise UsageError(f"{key}={s!r} is not valid; expected {word} or an integer >= 1") from None


def _parse_bool(key: str, s: str) -> bool:
    t = s.lower()
    if t in ("1", "true", "yes", "on"):
        return True
    if t in ("0", "false", "no", "off"):
        return False
    raise UsageError(f"{key}={s!r} is not a boolean; valid: true, false (or on/off, 1/0)")


def _parse_static(key: str, s: str) -> Any:
    kind, choices = config.STATIC_KEYS[key]
    if kind == "int":
        return _parse_int(key, s)
    if kind == "bool":
        return _parse_bool(key, s)
    if kind == "choice":
        if s not in choices:
            raise UsageError(f"{key}={s!r} is not valid; valid choices: {', '.join(choices)}")
        return s
    if kind == "widths":
        try:
            widths = tuple(int(w) for w in s.lower().split("x"))
        except ValueError:
            raise UsageError(f"hidden={s!r} is not valid; expected widths joined by 'x', e.g. 64x64") from None
        if not widths or min(widths) <= 0:
            raise UsageError(f"hidden={s!r} is out of range; widths must be positive, e.g. 64x64")
        return list(widths)
    if kind == "int_or_none":
        return None if s.lower() in ("none", "default") else _parse_int(key, s)
    raise AssertionError(key)


def _parse_hparam(key: str, s: str) -> float:
    if key == "beta" and s.lower() in ("none", "off", "inf", "n/a"):
        return math.inf
    if key in config.SELECTORS:
        names = config.SELECTORS[key]
        if s in names:
            return float(names.index(s))
        if s not in ("0", "1"):
            raise UsageError(f"{key}={s!r} is not valid; valid choices: {', '.join(names)} (or 0, 1)")
    try:
        v = float(s)
    except ValueError:
        extra = " or none (no entropy term)" if key == "beta" else ""
        raise UsageError(f"{key}={s!r} is not a number; expected a number{extra}") from None
    try:
        config.validate_hparam(key, v)
    except ConfigError as e:
        raise UsageError(str(e)) from None
    return v


def _valid_tasks() -> tuple[str, ...]:
    from mmpo_jax import envs
    return tuple(envs.NAMES) + tuple(getattr(envs, "TOY_NAMES", ()))


def split_words(argv: list[str]) -> dict[str, str]:
    words: dict[str, str] = {}
    for w in argv:
        if "=" not in w:
            raise UsageError(f"argument {w!r} is not key=value; valid keys: {', '.join(ALL_KEYS)}")
        k, v = w.split("=", 1)
        k = k.strip().lstrip("-").replace("-", "_")
        if k not in ALL_KEYS:
            raise UsageError(f"unknown key {k!r}{_suggest(k, ALL_KEYS)}; valid keys: {', '.join(ALL_KEYS)}")
        if k in words:
            raise UsageError(f"key {k!r} given twice")
        if v.strip() == "":
            raise UsageError(f"{k}= has no value")
        words[k] = v.strip()
    return words


def _values(s: str) -> list[str]:
    return [x.strip() for x in s.split(",") if x.strip()]


def parse(argv: list[str]) -> SweepSpec:
    """Validate the command line into a `SweepSpec` (raises `UsageError`/`ConfigError`; no side effects)."""
    words = split_words(argv)

    preset = None
    if "preset" in words:
        name = words["preset"]
        if name not in presets_lib.PRESETS:
            raise UsageError(f"unknown preset {name!r}{_suggest(name, presets_lib.PRESETS)}; "
                             f"valid choices: {', '.join(presets_lib.PRESETS)}")
        preset = presets_lib.PRESETS[name]

    # algorithms -> base groups
    if "algo" in words:
        algos = _values(words["algo"])
        for a in algos:
            if a not in ALGOS:
                raise UsageError(f"unknown algo {a!r}{_suggest(a, ALGOS)}; valid choices: {', '.join(ALGOS)}")
    else:
        algos = None
    if preset is not None:
        base = [g for g in preset.groups if algos is None or g.algo in algos]
        if not base:
            have = sorted({g.algo for g in preset.groups})
            raise UsageError(f"preset {preset.name} has no group of algo {','.join(algos)}; it has: {', '.join(have)}")
    else:
        base = [presets_lib.Group(a, a) for a in (algos or [DEFAULT_ALGO])]

    # tasks
    valid_tasks = _valid_tasks()
    if "env" in words:
        env_words = _values(words["env"])
        tasks = list(presets_lib.THESIS_TASKS) if env_words == ["all"] else env_words
    else:
        tasks = list(preset.tasks) if preset else list(DEFAULT_TASKS)
    for t in tasks:
        if t not in valid_tasks:
            raise UsageError(f"unknown env {t!r}{_suggest(t, valid_tasks)}; valid choices: all, {', '.join(valid_tasks)}")
    if len(set(tasks)) != len(tasks):
        raise UsageError(f"env={words.get('env')} names a task twice")

    # seeds
    if "seeds" in words:
        vals = _values(words["seeds"])
        if len(vals) == 1:
            seeds = list(range(_parse_int("seeds", vals[0])))
        else:
            seeds = [_parse_int("seeds", v, minimum=0) for v in vals]
            if len(set(seeds)) != len(seeds):
                raise UsageError(f"seeds={words['seeds']} repeats a seed")
    else:
        seeds = list(range(preset.seeds if preset else DEFAULT_SEEDS))

    # static keys (comma lists -> separate groups)
    static_grid: dict[str, list[Any]] = {}
    for k in STATIC_KEYS:
        if k in words:
            static_grid[k] = [_parse_static(k, v) for v in _values(words[k])]
    if "total_steps" not in static_grid:
        static_grid["total_steps"] = [preset.total_steps if preset else DEFAULT_TOTAL_STEPS]

    # hyperparameters (comma lists -> grid points)
    hp_grid: dict[str, list[float]] = {}
    for k in HPARAM_NAMES:
        if k in words:
            hp_grid[k] = list(dict.fromkeys(_parse_hparam(k, v) for v in _values(words[k])))
            readers = [g.algo for g in base if k in ALGO_HPARAMS[g.algo]]
            if not readers:
                algs = sorted({g.algo for g in base})
                valid = sorted({h for a in algs for h in ALGO_HPARAMS[a]})
                raise UsageError(f"{k} is not a hyperparameter of {', '.join(algs)}; valid: {', '.join(valid)}")

    groups = _expand_groups(base, static_grid, hp_grid, tasks)

    if "checkpoint_every" in words:
        checkpoint_every = _parse_int("checkpoint_every", words["checkpoint_every"])
    else:
        checkpoint_every = None
    progress = words.get("progress", "auto")
    if progress not in ("on", "off", "auto"):
        raise UsageError(f"progress={progress!r} is not valid; valid choices: on, off, auto")

    devices = _parse_count_or("devices", words.get("devices", "all"), "all")
    distributed = words.get("distributed", "auto")
    if distributed not in ("on", "off", "auto"):
        raise UsageError(f"distributed={distributed!r} is not valid; valid choices: auto, on, off")

    workers = _parse_count_or("workers", words.get("workers", "auto"), "auto")
    if workers != "auto" and workers > 1 and devices not in ("all", 1):
        raise UsageError(f"workers={workers} with devices={devices}: each worker uses one device; "
                         f"use devices=1 (or all) with workers, or workers=1 to shard over {devices} devices")
    if workers != "auto" and workers > 1 and distributed == "on":
        raise UsageError(f"workers={workers} with distributed=on: workers share one host's GPU; "
                         f"use workers=1 with distributed=on")

    tensorboard = words.get("tensorboard", "on")
    if tensorboard not in ("on", "off"):
        raise UsageError(f"tensorboard={tensorboard!r} is not valid; valid choices: on, off")

    cache = words.get("compile_cache", "auto")
    try:
        compile_cache.resolve(cache, os.environ)  # an explicit folder must be creatable; nothing is made
    except ValueError as e:
        raise UsageError(str(e)) from None

    spec = SweepSpec(preset=preset.name if preset else None, tasks=tasks, seeds=seeds, groups=groups,
                     out="", checkpoint_every=checkpoint_every, progress=progress,
                     reference=preset.reference if preset else {}, argv=list(argv),
                     devices=devices, distributed=distributed, tensorboard=tensorboard == "on",
                     workers=workers, compile_cache=cache)
    if "out" in words:
        spec.out = words["out"]
    else:
        name = words.get("name") or default_name(spec)
        if "/" in name or name in (".", ".."):
            raise UsageError(f"name={name!r} must be a plain directory name (use out= for a path)")
        spec.out = os.path.join("runs", name)
    return spec


def _expand_groups(base, static_grid, hp_grid, tasks) -> list[GroupSpec]:
    groups: list[GroupSpec] = []
    static_keys = list(static_grid)
    varied_static = [k for k in static_keys if len(static_grid[k]) > 1]
    for g in base:
        for combo in itertools.product(*(static_grid[k] for k in static_keys)):
            static = {**g.static, **dict(zip(static_keys, combo))}
            for t in tasks:  # shape checks (minibatch divides T, ...) and the task's own validity
                config.default_static(g.algo, t, **static)
            keys = [k for k in hp_grid if k in ALGO_HPARAMS[g.algo]]
            points, labels = [], []
            for pt in g.points:
                for values in itertools.product(*(hp_grid[k] for k in keys)):
                    over = {**pt, **dict(zip(keys, values))}
                    full = config.default_hparams(g.algo, **over).to_dict()
                    if full in points:
                        continue
                    points.append(full)
                    shown = {k: full[k] for k in presets_lib.LABEL_KEYS.get(g.algo, ())}
                    label = presets_lib.point_label(g.algo, {**shown, **over}, shown=tuple(keys))
                    if varied_static:
                        label += " [" + ", ".join(f"{k}={_fmt_static(static[k])}" for k in varied_static) + "]"
                    labels.append(label)
            name = g.name + "".join(f"-{k}{_fmt_static(static[k])}" for k in varied_static)
            groups.append(GroupSpec(name=name, algo=g.algo, static=static, points=points, labels=labels))
    all_labels = [lab for g in groups for lab in g.labels]
    dup = sorted({lab for lab in all_labels if all_labels.count(lab) > 1})
    if dup:
        raise UsageError(f"grid points with the same label {dup}; make the points differ")
    return groups


def _fmt_static(v: Any) -> str:
    return "x".join(map(str, v)) if isinstance(v, list) else str(v)


def default_name(spec: SweepSpec) -> str:
    """<preset or algos>-<tasks>-<hash of the identity>: rerunning a command finds its directory."""
    head = spec.preset or "+".join(dict.fromkeys(g.algo for g in spec.groups))
    tasks = "all" if len(spec.tasks) == len(presets_lib.THESIS_TASKS) and set(spec.tasks) == set(presets_lib.THESIS_TASKS) \
        else ("+".join(spec.tasks) if len(spec.tasks) <= 2 else f"{len(spec.tasks)}tasks")
    h = hashlib.sha1(json.dumps(spec.identity(), sort_keys=True).encode()).hexdigest()[:6]
    return f"{head}-{tasks}-{h}"


USAGE = __doc__ + "\nKeys:\n" + "\n".join(
    [f"  {k:18s} {d}" for k, d in GENERAL_KEYS.items()]
    + [f"  {'<static>':18s} {', '.join(STATIC_KEYS)} (see mmpo_jax.config.StaticConfig)"]
    + [f"  {'<hyperparameter>':18s} per algo: " + "; ".join(f"{a}: {', '.join(h)}" for a, h in ALGO_HPARAMS.items())]
) + "\n"


def describe(spec: SweepSpec) -> str:
    """What the sweep is about to do, in words."""
    lines = [f"sweep{' preset ' + spec.preset if spec.preset else ''}: {len(spec.tasks)} task(s) x "
             f"{sum(len(g.points) for g in spec.groups)} configuration(s) x {len(spec.seeds)} seed(s) -> {spec.out}"]
    lines.append(f"  tasks: {', '.join(spec.tasks)}; seeds: {spec.seeds}")
    for g in spec.groups:
        st = config.default_static(g.algo, spec.tasks[0], **g.static)
        lines.append(f"  group {g.name}: {presets_lib.ALGO_DISPLAY[g.algo]}, {st.total_steps} steps "
                     f"({st.num_iterations} iterations of T={st.steps_per_iter}, N={st.num_envs} envs, "
                     f"M={st.epochs} epochs, K={st.minibatch_size})")
        if "integrator" not in g.static and set(spec.tasks) - set(envs.TOY_NAMES):  # the tasks' own defaults
            by = {t: config.default_static(g.algo, t, **g.static).integrator for t in spec.tasks}
            lines.append("    integrator: " + ", ".join(f"{t} {i}" for t, i in by.items()))
        for lab, p in zip(g.labels, g.points):
            hp = ", ".join(f"{k}={presets_lib.fmt_value(p[k], k)}" for k in ALGO_HPARAMS[g.algo])
            lines.append(f"    - {lab}: {hp}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if any(a in ("help", "-h", "--help") for a in argv):
        print(USAGE)
        return 0
    xla_flags.enable_loop_command_buffers()  # before JAX starts its backend (GPU loops on device)
    from experiments import runner  # heavy imports (jax programs) only once the words are valid
    try:
        spec = parse(argv)
        runner.check_outputs(spec)
    except ConfigError as e:
        print(f"error: {e}\n(python -m experiments.sweep help lists the keys)", file=sys.stderr)
        raise SystemExit(2)
    if not argv:
        print("no arguments: running the thesis' MMPO (Table A.1, eps=0.015, no entropy term) on "
              "InvertedPendulum with 6 seeds x 1e6 steps. Try `python -m experiments.sweep help`, "
              "or preset=table3.4 / table3.3 / fig3.6 / fig4.2.")
    from experiments import workers
    try:
        count = workers.resolve(spec)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        raise SystemExit(2)
    import jax

    folder, why = compile_cache.resolve(spec.compile_cache, os.environ, jax.config.jax_compilation_cache_dir)
    compile_cache.apply(folder)
    print(describe(spec) + f"\n  compile cache: {folder or 'off'} ({why})", flush=True)
    if count > 1:
        return workers.run(spec, count)
    return runner.run_sweep(spec)


if __name__ == "__main__":
    sys.exit(main())
