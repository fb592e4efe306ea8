"""Compile and run times of a few test-suite programs with XLA's default CPU flags and with
`mmpo_jax.xla_flags.FAST_CPU_COMPILE` (what tests/conftest.py sets), each program in a fresh process.

    python benchmarks/cpu-2026-12-22-compile-flags/measure.py [OUT_DIR]

Programs: the toy MMPO and TRPO training programs of tests/toy.py (`toy_static`, 2 seeds), and the
rollout of tests/conftest.py (4 envs reset, then 200 vmapped steps) on InvertedPendulum and Hopper.
Writes results.json and results.md to OUT_DIR (default: beside this file).
"""

import json
import os
import subprocess
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.dirname(os.path.dirname(HERE))
PROGRAMS = ("toy:mmpo", "toy:trpo", "rollout:inverted_pendulum", "rollout:hopper")

CHILD = r'''
import functools, json, sys, time, warnings
warnings.simplefilter("ignore")
import jax, jax.numpy as jnp
kind, name = sys.argv[1].split(":")
if kind == "toy":
    from mmpo_jax import config
    from tests.toy import seeds_fn, toy_static
    fn = seeds_fn(toy_static(name))
    args = (config.default_hparams(name), jax.random.split(jax.random.PRNGKey(0), 2))
else:
    from mmpo_jax import envs
    from tests.conftest import _rollout
    env = envs.make(name)
    fn = jax.jit(functools.partial(_rollout, env))
    args = (jax.random.split(jax.random.PRNGKey(0), 4), jnp.zeros((200, 4, env.action_size)))
t = time.perf_counter(); lowered = fn.lower(*args); lower_s = time.perf_counter() - t
t = time.perf_counter(); compiled = lowered.compile(); compile_s = time.perf_counter() - t
runs = []
for _ in range(3):
    t = time.perf_counter(); jax.block_until_ready(compiled(*args)); runs.append(time.perf_counter() - t)
print(json.dumps({"lower_s": lower_s, "compile_s": compile_s, "run_s": min(runs)}))
'''


def measure(program, xla_flags):
    env = dict(os.environ, XLA_FLAGS=xla_flags, JAX_PLATFORMS="cpu", PYTHONPATH=ROOT,
               MMPO_TEST_FAST_COMPILE="0")  # importing tests.conftest must not add the flags
    env.pop("JAX_COMPILATION_CACHE_DIR", None)
    p = subprocess.run([sys.executable, "-c", CHILD, program], env=env, capture_output=True, text=True,
                       cwd=ROOT, timeout=900, check=False)
    if p.returncode != 0:
        raise SystemExit(f"{program} with XLA_FLAGS={xla_flags!r} failed:\n{p.stderr[-3000:]}")
    return json.loads(p.stdout.strip().splitlines()[-1])


def main(out=HERE):
    sys.path.insert(0, ROOT)
    import jax

    from mmpo_jax import xla_flags

    fast = " ".join(xla_flags.FAST_CPU_COMPILE)
    rows = []
    for program in PROGRAMS:
        row = {"program": program}
        for label, flags in (("default", ""), ("fast", fast)):
            row[label] = measure(program, flags)
        rows.append(row)
        print(program, {k: {a: round(b, 2) for a, b in row[k].items()} for k in ("default", "fast")}, flush=True)
    facts = {"jax": jax.__version__, "cpu_count": os.cpu_count(), "fast_flags": fast, "rows": rows}
    with open(os.path.join(out, "results.json"), "w") as f:
        json.dump(facts, f, indent=1)
    lines = [f"jax {facts['jax']}, {facts['cpu_count']} CPU cores; fast = `{fast}`", "",
             "| program | lower (s) | compile default (s) | compile fast (s) | run default (s) | run fast (s) |",
             "|---|---:|---:|---:|---:|---:|"]
    for r in rows:
        d, q = r["default"], r["fast"]
        lines.append(f"| {r['program']} | {d['lower_s']:.1f} | {d['compile_s']:.1f} | {q['compile_s']:.1f} | "
                     f"{d['run_s']:.3f} | {q['run_s']:.3f} |")
    with open(os.path.join(out, "results.md"), "w") as f:
        f.write("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main(*sys.argv[1:])
