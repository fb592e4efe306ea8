"""Solver and Cholesky agreement: one setting's trajectory against a baseline's over the same actions.

`solver` mode: per task, brax's solver setting (the baseline) and every other combination of
solver_iterations x ls_iterations roll out the same fixed actions from the same reset states;
each row gets the step latency and, against the baseline, max |dq| over the rollout, max |d return|
(absolute and relative), whether q is bit-identical and the first step where |dq| > 1e-6. The
actions are uniform random draws, or (`solver_actions=policy`) those an MMPO policy took
closed-loop after a few training iterations, replayed open-loop: the states a learning policy
reaches.

`cholesky` mode: the library's solver defaults with `cholesky=jax` (the baseline), `unrolled`, and
`jax` again with every action moved by `perturb`: the yardstick of how far a rounding-sized change
carries in that task (chaotic tasks drift apart under either).

`integrator` mode: the same comparison for `integrator=euler` (the baseline, brax's models), `rk4`,
and `euler` under `perturb`.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from experiments.bench.common import block, env_opt, first_and_steady, make_env, raw_key
from experiments.bench.flags import settings, task_list
from experiments.bench.raw import setting_label
from mmpo_jax import envs


def fixed_actions(env, batch, steps, seed, perturb=0.0, actions=None):
    """[T, B, A] float32 actions: `actions` if given, else uniform draws of `seed`; every action moved
    by +perturb, then clipped to [-1, 1]."""
    if actions is None:
        actions = np.random.default_rng(seed).uniform(-1, 1, (steps, batch, env.action_size))
    return jnp.asarray(np.clip(np.asarray(actions) + perturb, -1.0, 1.0), jnp.float32)


def rollout_q(env):
    """jit((keys [B], actions [T, B, A]) -> (q [T, B, nq], rewards [T, B])) from vmapped resets."""
    @jax.jit
    def run(keys, actions):
        def body(s, a):
            s, res = jax.vmap(env.step)(s, a)
            return s, (s.inner.pipeline_state.q, res.reward)

        return jax.lax.scan(body, jax.vmap(env.reset)(keys), actions)[1]

    return run


def agreement(q, ret, base=None):
    """The comparison columns of one rollout (q [T, B, nq], returns [B]) against base = (q, returns)
    of the baseline (None: the baseline itself): max_abs_dq, max_abs_dreturn, max_rel_dreturn,
    bit_identical and first_step_diverging (the first step with |dq| > 1e-6, None if none)."""
    if base is None:
        return {"max_abs_dq": 0.0, "max_abs_dreturn": 0.0}
    dq = np.abs(q - base[0])
    dret = np.abs(ret - base[1])
    worst = dq.reshape(q.shape[0], -1).max(1)
    return {"max_abs_dreturn": float(dret.max()),
            "max_rel_dreturn": float((dret / np.maximum(np.abs(base[1]), 1e-6)).max()),
            "max_abs_dq": float(dq.max()), "bit_identical": bool(np.array_equal(q, base[0])),
            "first_step_diverging": int(np.argmax(worst > 1e-6)) if dq.max() > 1e-6 else None}


def compare_row(env, batch, steps, seed, repeats, base=None, perturb=0.0, actions=None):
    """Roll `env` over the fixed actions; (row, (q, returns)). The episode limit (1000) exceeds
    `steps` unless the task's is shorter (reacher: 50), whose auto-resets then fall inside the
    window for both sides alike."""
    run, keys = rollout_q(env), jax.random.split(raw_key(seed), batch)
    acts = fixed_actions(env, batch, steps, seed, perturb, actions)
    first, times, out = first_and_steady(lambda: run(keys, acts), repeats)
    q, rew = (np.asarray(x) for x in out)
    ret = rew.sum(0)
    row = {"batch": batch, "steps": steps, "first_call_s": first, "best_s": min(times),
           "step_latency_ms": 1e3 * min(times) / steps, "opt": env_opt(env), "mean_return": float(ret.mean()),
           **agreement(q, ret, base)}
    return row, (q, ret)


def policy_actions(task, batch, steps, seed, train_iters):
    """[steps, batch, A] actions of an MMPO policy (Table 3.4's first point, library defaults, one run
    of `batch` envs) after `train_iters` iterations, recorded closed-loop from the reset states the
    comparison starts from: sampled, clipped to [-1, 1], the observation statistics frozen."""
    from mmpo_jax import normalization as norm
    from mmpo_jax.config import default_hparams, default_static
    from mmpo_jax.networks import gaussian_sample
    from mmpo_jax.train import make_trainer

    static = default_static("mmpo", task, num_envs=batch, total_steps=int(1e6))
    env = make_env(task)
    trainer = make_trainer(static, env)
    hp = default_hparams("mmpo", eps=0.015, beta=None).as_arrays()
    state = jax.jit(trainer.init)(hp, jax.random.PRNGKey(seed))
    if train_iters > 0:
        state = block(jax.jit(lambda st: trainer.run(st, hp, train_iters)[0])(state))
    policy, rms = state.algo.policy, state.collector.obs_rms

    @jax.jit
    def record(keys, key):
        def body(s, k):
            obs = norm.rms_normalize(rms, s.obs) if static.normalize_obs else s.obs
            mean, log_std = trainer.nets.policy(policy, obs)
            a = jnp.clip(gaussian_sample(k, mean, log_std), -1.0, 1.0)
            return jax.vmap(env.step)(s, a)[0], a

        return jax.lax.scan(body, jax.vmap(env.reset)(keys), jax.random.split(key, steps))[1]

    return np.asarray(record(jax.random.split(raw_key(seed), batch), jax.random.PRNGKey(seed + 1)))


def _sizes(flags):
    return int(flags["batch"]), int(flags["steps"]), int(flags["seed"]), int(flags["repeats"])


def run_solver(flags, rec):
    """Every solver setting against brax's on the same actions and initial states."""
    batch, steps, seed, repeats = _sizes(flags)
    variants = [s for s in itertools.product(settings(flags["solver_iterations"], "solver_iterations"),
                                             settings(flags["ls_iterations"])) if s != (None, None)]
    if not flags["solver_train_iters"].isdigit():
        raise SystemExit(f"bad solver_train_iters={flags['solver_train_iters']!r}; an integer >= 0")
    train_iters = int(flags["solver_train_iters"])
    for task in task_list(flags["tasks"]):
        base, actions = None, None
        if flags["solver_actions"] == "policy":
            actions = policy_actions(task, batch, steps, seed, train_iters)
        for it, ls in [(None, None)] + variants:
            row, out = compare_row(make_env(task, ls, it), batch, steps, seed, repeats, base, actions=actions)
            base = out if base is None else base
            row.update(task=task, ls_iterations=ls, solver_iterations=it, actions=flags["solver_actions"],
                       train_iters=train_iters if actions is not None else None)
            rec.add(row)
            print(f"{task:26s} {setting_label(row):14s} {row['step_latency_ms']:8.3f} ms/step  "
                  f"max|dq| {row['max_abs_dq']:.3g}", flush=True)


def _compare_choices(flags, rec, key, choices, default_of):
    """Rows for `key` = each of `choices` (the first is the baseline), then the baseline with every
    action moved by `perturb`, on the same actions and initial states (library solver defaults)."""
    batch, steps, seed, repeats = _sizes(flags)
    perturb = float(flags["perturb"])
    for task in task_list(flags["tasks"]):  # MJX tasks: parse_flags refuses the toy (flags.COMPARE_MODES)
        base = None
        for value, dx in [(c, 0.0) for c in choices] + [(choices[0], perturb)]:
            row, out = compare_row(make_env(task, **{key: value}), batch, steps, seed, repeats, base, dx)
            base = out if base is None else base
            row.update(task=task, perturb=dx, default=default_of(task), **{key: value})
            rec.add(row)
            print(f"{task:26s} {value:9s} perturb {dx:<7g} {row['step_latency_ms']:8.3f} ms/step  "
                  f"max|dq| {row['max_abs_dq']:.3g}  max|dR| {row['max_abs_dreturn']:.3g}", flush=True)


def run_cholesky(flags, rec):
    """envs.make's two Cholesky choices, and `jax` under a `perturb`-sized change of the actions as
    the yardstick."""
    _compare_choices(flags, rec, "cholesky", ("jax", "unrolled"), envs.DEFAULT_CHOLESKY.get)


def run_integrator(flags, rec):
    """envs.make's integrators (Euler, brax's models, the baseline; RK4, what gym's -v2
    XMLs of every task but HalfCheetah set), and Euler under a `perturb`-sized change of the actions as the yardstick."""
    _compare_choices(flags, rec, "integrator", envs.INTEGRATORS, envs.resolve_integrator)


def run_contacts(flags, rec):
    """envs.make's contact sets (brax's, the baseline; gym's -v2, `envs.GYM_CONTACTS`), and brax's under a
    `perturb`-sized change of the actions as the yardstick: what gym's set costs per step."""
    _compare_choices(flags, rec, "contacts", envs.CONTACTS, lambda task: "brax")


def contacts_table(rows):
    return choices_table(rows, "contacts")


def choices_table(rows, key):
    base = rows[0][key] if rows else ""
    lines = [f"| task | {key} | actions | ms/step | mean return | max abs dq vs {base} | max abs d(return) "
             "| max rel d(return) | first step with dq > 1e-6 | default |",
             "|---|---|---|---:|---:|---:|---:|---:|---:|---|"]
    for r in rows:
        acts = "same" if not r["perturb"] else f"+{r['perturb']:g}"
        rel, first = r.get("max_rel_dreturn"), r.get("first_step_diverging")
        lines.append(f"| {r['task']} | {r[key]} | {acts} | {r['step_latency_ms']:.3f} | "
                     f"{r['mean_return']:.3f} | {r['max_abs_dq']:.3g} | {r['max_abs_dreturn']:.3g} | "
                     f"{'(baseline)' if rel is None else f'{rel:.3g}'} | {'' if first is None else first} | "
                     f"{r['default']} |")
    return "\n".join(lines)


def cholesky_table(rows):
    return choices_table(rows, "cholesky")


def integrator_table(rows):
    return choices_table(rows, "integrator")


def solver_table(rows):
    lines = ["| task | actions | solver (opt) | ms/step | max abs dq vs brax's | max abs d(return) | bit-identical |",
             "|---|---|---|---:|---:|---:|---|"]
    for r in rows:
        o, dret = r["opt"], r.get("max_abs_dreturn")
        acts = "uniform" if r.get("actions", "uniform") == "uniform" else f"policy ({r['train_iters']} it.)"
        lines.append(f"| {r['task']} | {acts} | it={o['iterations']} ls={o['ls_iterations']} | "
                     f"{r['step_latency_ms']:.3f} | {r['max_abs_dq']:.3g} | "
                     f"{'' if dret is None else f'{dret:.3g}'} | {r.get('bit_identical', '(baseline)')} |")
    return "\n".join(lines)
