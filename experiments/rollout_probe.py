"""Where a training rollout step's time goes, against a raw MJX step (issue 6, target 1).

    python -m experiments.rollout_probe tasks=inverted_pendulum runs=12 num_envs=16 steps=128 out=DIR
    python -m experiments.rollout_probe tasks=inverted_pendulum,swimmer shapes=12x16,48x4 out=DIR

For each task and shape R x N (R runs of N environments, batch R * N), every variant below runs the
same `steps` sequential steps from the same states (the initial states after one warm-up rollout, or
with `train_iters=K` the states and policies after K MMPO training iterations), each its own
compiled program; timed as the best of `repeats` calls after a warm-up call:

    raw           uniform random actions, one vmap(env.step) over the R * N batch (bench's raw runner)
    raw_normal    the same with clip(N(0, 1), -1, 1) actions (the initial policy's distribution)
    runs_raw      uniform random actions under vmap over R runs of the flat `envs.batched_step`
                  (the rollout's structure without the policy); carries the env state, stacks the
                  reward
    policy        the same with the policy's actions: mean, Gaussian sample, clip
    policy_flat   the same written for R runs explicitly: the scan carries one flat [R * N] env
                  state (no vmap over runs; only observations and actions are reshaped)
    policy_nested the same with a plain nested `jax.vmap(env.step)` instead of `batched_step`
    norm          + the running observation statistics, reward scaling and episode returns, carried
                  as the library carries them; stacks the reward
    library       `rollout.collect` as training runs it (stacked Transition, `device_loops.opaque`)

Per variant: ms per step, its compile seconds, and the op counts of the compiled step loop's body
(the while loop with `steps` trips) in the optimised HLO: fusions, copies, custom calls (cuBLAS /
cuSOLVER), dots and the other instructions, each a kernel launch (or a memcpy) per step on a GPU.
`hlo=1` also writes each program's optimised HLO text, gzipped, to DIR/hlo/.

Results: DIR/<card>-rollout-probe.json and .md, rewritten after every measurement. A diagnostic, not
one of issue 6's figures (those come from experiments.bench). Bad input exits with status 2.
"""

from __future__ import annotations

import gzip
import json
import os
import re
import sys
import time
from collections import Counter

DEFAULTS = {"tasks": "inverted_pendulum", "shapes": "", "runs": "12", "num_envs": "16",
            "steps": "128", "repeats": "3", "variants": "all", "hlo": "0", "out": "benchmarks",
            "max_seconds": "0", "command_buffers": "1", "train_iters": "0"}
VARIANTS = ("raw", "raw_normal", "runs_raw", "policy", "policy_flat", "policy_nested", "norm", "library")


def parse_flags(argv: list[str]) -> dict:
    """['k=v', ...] -> flags; an unknown key, variant or a bad shape is a SystemExit naming it."""
    flags = dict(DEFAULTS)
    for word in argv:
        key, sep, value = word.partition("=")
        if not sep or key not in DEFAULTS:
            raise SystemExit(f"bad flag {word!r}; known: {sorted(DEFAULTS)}")
        flags[key] = value
    variants = VARIANTS if flags["variants"] == "all" else tuple(v for v in flags["variants"].split(",") if v)
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants:
        raise SystemExit(f"bad variant(s) {bad or flags['variants']!r} in variants={flags['variants']!r}; "
                         f"choices: all or a comma list of {', '.join(VARIANTS)}")
    flags["variants"] = variants
    for key, least in (("steps", 1), ("repeats", 1), ("train_iters", 0), ("max_seconds", 0)):
        if not re.fullmatch(r"\d+", flags[key]) or int(flags[key]) < least:
            raise SystemExit(f"bad {key}={flags[key]!r}; an integer >= {least}")
    flags["shapes"] = parse_shapes(flags["shapes"] or f"{flags['runs']}x{flags['num_envs']}")
    return flags


def parse_shapes(text: str) -> list[tuple[int, int]]:
    """'12x16,48x4' -> [(12, 16), (48, 4)] (runs x envs per run)."""
    out = []
    for word in text.split(","):
        m = re.fullmatch(r"(\d+)x(\d+)", word.strip())
        if not m or int(m.group(1)) < 1 or int(m.group(2)) < 1:
            raise SystemExit(f"bad shape {word!r} in shapes={text!r}; use RUNSxENVS, e.g. 12x16,48x4")
        out.append((int(m.group(1)), int(m.group(2))))
    return out


def body_op_counts(hlo_text: str, trips: int) -> dict[str, int]:
    """Op counts of the body of the while loop with `trips` known trips (the step loop) in optimised
    HLO text: {opcode: count} plus `kernels` = fusions + copies + custom calls + dots + the other
    non-trivial ops (what a GPU launches per trip); {} when no loop has that trip count."""
    from experiments import bench

    bodies = [b for b, n in bench._while_loops(hlo_text) if n == trips]
    if not bodies:
        return {}
    code = bench._hlo_computations(hlo_text).get(bodies[0], "")
    ops = Counter(re.findall(r"=\s*[^=\s]+\s+([a-z][\w-]*)\(", code))
    free = {"get-tuple-element", "tuple", "bitcast", "constant", "parameter"}
    out = dict(sorted(ops.items()))
    out["kernels"] = sum(n for op, n in ops.items() if op not in free)
    out["dus_fusions"] = len(re.findall(r"dynamic-update-slice[\w.-]*\s*=", code))
    return out


def _scan_policy(env, nets, steps: int, norm_level: bool, clip: bool, policy_actions: bool = True,
                 nested: bool = False):
    """(policy, collector, key, gamma, iteration) -> (collector, summed reward) for one run: the
    `runs_raw`, `policy`, `policy_nested` and `norm` variants (a stripped rollout step; see the
    module docstring). policy_actions False: uniform random actions instead of the policy's;
    nested: a plain `jax.vmap(env.step)` instead of the flat `envs.batched_step`."""
    import jax
    import jax.numpy as jnp

    from experiments import bench
    from mmpo_jax import normalization as norm
    from mmpo_jax.envs import batched_step
    from mmpo_jax.networks import gaussian_sample
    from mmpo_jax.rollout import env_action

    env_step = jax.vmap(env.step) if nested else batched_step(env)

    def run(policy, collector, key, gamma, iteration):
        del iteration

        def step(c, k):
            obs_rms = norm.rms_update(c.obs_rms, c.env.obs) if norm_level else c.obs_rms
            obs = norm.rms_normalize(obs_rms, c.env.obs) if norm_level else c.env.obs
            if policy_actions:
                mean, log_std = nets.policy(policy, obs)
                action = env_action(gaussian_sample(k, mean, log_std), clip)
            else:
                action = bench.random_actions(k, (obs.shape[0], env.action_size), "uniform")
            env_state, res = env_step(c.env, action)
            if not norm_level:
                return c.replace(env=env_state), res.reward
            done = jnp.logical_or(res.terminated, res.truncated)
            scaler, _ = norm.reward_scaler_step(c.reward_scaler, res.reward, done, gamma)
            ep = c.ep_return + res.reward
            return c.replace(env=env_state, obs_rms=obs_rms, reward_scaler=scaler,
                             ep_return=jnp.where(done, 0.0, ep)), res.reward

        collector, rewards = jax.lax.scan(step, collector, jax.random.split(key, steps))
        return collector, jnp.sum(rewards)

    return run


def _scan_policy_flat(env, nets, runs: int, steps: int, clip: bool):
    """The `policy_flat` variant: the `policy` step written for R runs explicitly (no vmap over runs),
    so the scan carries the env state as one flat [R * N] batch and only the observations and
    actions are reshaped to [R, N, ...] for the R policies. (policy [R], env state [R * N], keys [R])
    -> (env state, summed reward)."""
    import jax
    import jax.numpy as jnp

    from mmpo_jax.networks import gaussian_sample
    from mmpo_jax.rollout import env_action

    env_step = jax.vmap(env.step)

    def run(policy, env_state, keys):
        def step(state, k):
            obs = state.obs.reshape((runs, -1) + state.obs.shape[1:])
            mean, log_std = jax.vmap(nets.policy)(policy, obs)
            action = jax.vmap(gaussian_sample)(k, mean, log_std)
            state, res = env_step(state, env_action(action, clip).reshape((-1, action.shape[-1])))
            return state, res.reward

        step_keys = jax.vmap(lambda k: jax.random.split(k, steps), out_axes=1)(keys)  # [steps, R]
        env_state, rewards = jax.lax.scan(step, env_state, step_keys)
        return env_state, jnp.sum(rewards)

    return jax.jit(run)


def build_programs(task: str, runs: int, num_envs: int, steps: int, variants, train_iters: int = 0):
    """Yields (variant, {compiled, args, compile_s}) one variant at a time (compiled just before it
    is yielded, so a time limit keeps what was timed), all from one set of R x N states: the initial
    states after one rollout, or (train_iters > 0) the states and policies after that many MMPO
    training iterations, as training steps them (trained policies may steer the envs into states
    whose physics costs more per step than under random actions)."""
    import jax

    from experiments import bench
    from mmpo_jax import device_loops, envs, rollout
    from mmpo_jax.config import default_static
    from mmpo_jax.train import make_trainer

    static = default_static("mmpo", task, num_envs=num_envs, total_steps=int(1e6))
    env = envs.for_static(static)
    hps = bench.run_hparams("mmpo", runs)
    trainer = make_trainer(static, env)
    states = bench._init_states(trainer, hps)
    if train_iters > 0:
        run = jax.jit(jax.vmap(lambda st, hp: trainer.run(st, hp, train_iters)[0]))
        states = bench._block(run(states, hps))
        collectors = states.collector
    else:
        warm = jax.jit(jax.vmap(lambda st, hp: trainer.collect(st, hp, st.key)[0]))
        collectors = bench._block(warm(states, hps))  # one rollout away from the reset states
    policy = states.algo.policy
    keys = jax.vmap(lambda k: jax.random.fold_in(k, 1))(states.key)
    args_runs = (policy, collectors, keys, hps.gamma, states.iteration)
    for v in variants:
        t0 = time.perf_counter()
        if v in ("raw", "raw_normal"):
            flat = bench.flat_env_states(states.replace(collector=collectors))
            fn = bench.make_raw_runner(env, runs * num_envs, steps, "uniform" if v == "raw" else "normal",
                                       donate=False)  # every call starts from the same states
            args = (flat, bench._key(1))
        elif v == "policy_flat":
            fn = _scan_policy_flat(env, trainer.nets, runs, steps, static.clip_actions)
            args = (policy, bench.flat_env_states(states.replace(collector=collectors)), keys)
        elif v in ("runs_raw", "policy", "policy_nested", "norm"):
            fn = jax.jit(jax.vmap(_scan_policy(env, trainer.nets, steps, v == "norm", static.clip_actions,
                                               policy_actions=v != "runs_raw", nested=v == "policy_nested")))
            args = args_runs
        else:
            def one(policy, collector, key, gamma, iteration):
                zero = device_loops.runtime_zero(iteration)  # as training passes it
                return rollout.collect(env, trainer.nets, policy, collector, key, gamma, steps,
                                       static.normalize_obs, static.scale_reward, static.clip_actions,
                                       zero)
            fn = jax.jit(jax.vmap(one))
            args = args_runs
        compiled = fn.lower(*args).compile()
        yield v, {"compiled": compiled, "args": args, "compile_s": time.perf_counter() - t0}


def time_program(prog: dict, repeats: int) -> float:
    """Best seconds of `repeats` calls after one warm-up call (each call ended by block_until_ready)."""
    import jax

    fn, args = prog["compiled"], prog["args"]
    jax.block_until_ready(fn(*args))
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn(*args))
        best = min(best, time.perf_counter() - t0)
    return best


def markdown(doc: dict) -> str:
    lines = [f"# Rollout probe on {doc['device']} (jax {doc['jax']}, {doc['date']})", "",
             f"- `python -m experiments.rollout_probe {' '.join(doc['argv'])}`", "",
             "| task | R x N | variant | ms/step | vs raw | kernels/step | fusions | copies | custom calls | "
             "dus fusions | compile s |", "|---|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in doc["rows"]:
        ops = r.get("body_ops", {})
        lines.append(f"| {r['task']} | {r['runs']} x {r['num_envs']} | {r['variant']} | {r['ms_per_step']:.3f} | "
                     f"{r['vs_raw']:.2f} | {ops.get('kernels', '')} | {ops.get('fusion', '')} | "
                     f"{ops.get('copy', '')} | {ops.get('custom-call', '')} | {ops.get('dus_fusions', '')} | "
                     f"{r['compile_s']:.1f} |")
    lines += ["", "vs raw: ms/step over the raw variant's of the same task and shape (1.00 = as fast as raw)."]
    return "\n".join(lines) + "\n"


def write(doc: dict, out: str) -> None:
    from experiments import files

    stem = os.path.join(out, f"{doc['card']}-rollout-probe")
    files.atomic_write_text(stem + ".json", json.dumps(doc, indent=1))
    files.atomic_write_text(stem + ".md", markdown(doc))


def main(argv=None) -> None:
    flags = parse_flags(list(sys.argv[1:] if argv is None else argv))
    from experiments import bench
    from mmpo_jax import envs, xla_flags

    tasks = bench.task_list(flags["tasks"])
    bad = [t for t in tasks if t not in envs.NAMES + tuple(getattr(envs, "TOY_NAMES", ()))]
    if bad:
        raise SystemExit(f"unknown task(s) {bad}; choices: {list(envs.NAMES)} or all")
    if flags["command_buffers"] == "1":
        xla_flags.enable_loop_command_buffers()
    import jax

    steps, repeats = int(flags["steps"]), int(flags["repeats"])
    doc = {"device": jax.devices()[0].device_kind, "card": bench.card_name(), "jax": jax.__version__,
           "date": time.strftime("%Y-%m-%d"), "argv": list(sys.argv[1:] if argv is None else argv),
           "xla_flags": os.environ.get("XLA_FLAGS", ""), "steps": steps, "rows": []}
    os.makedirs(flags["out"], exist_ok=True)
    t_start, limit = time.perf_counter(), float(flags["max_seconds"])
    for task in tasks:
        for runs, num_envs in flags["shapes"]:
            if limit and time.perf_counter() - t_start > limit:
                print(f"max_seconds: skipping {task} {runs}x{num_envs}", flush=True)
                continue
            raw_ms = None
            for v, prog in build_programs(task, runs, num_envs, steps, flags["variants"], int(flags["train_iters"])):
                ms = time_program(prog, repeats) / steps * 1e3
                raw_ms = ms if v == "raw" else raw_ms
                text = prog["compiled"].as_text() or ""
                row = {"task": task, "runs": runs, "num_envs": num_envs, "variant": v, "ms_per_step": ms,
                       "train_iters": int(flags["train_iters"]),
                       "vs_raw": ms / raw_ms if raw_ms else float("nan"), "compile_s": prog["compile_s"],
                       "body_ops": body_op_counts(text, steps)}
                if flags["hlo"] == "1":
                    os.makedirs(os.path.join(flags["out"], "hlo"), exist_ok=True)
                    with gzip.open(os.path.join(flags["out"], "hlo", f"{task}-{runs}x{num_envs}-{v}.txt.gz"), "wt") as f:
                        f.write(text)
                doc["rows"].append(row)
                print(f"{task} {runs}x{num_envs} {v}: {ms:.3f} ms/step ({row['vs_raw']:.2f} x raw), "
                      f"kernels/step {row['body_ops'].get('kernels')}", flush=True)
                write(doc, flags["out"])
    write(doc, flags["out"])
    print(markdown(doc), flush=True)


def cli():
    from experiments.cli import run

    run(main)


if __name__ == "__main__":
    cli()
