"""The thesis' experiments as sweep presets, with the thesis' own numbers.

A preset is a list of *groups*; a group is one algorithm with a list of grid points (hyperparameter
overrides of that algorithm's defaults). All points x seeds of one group and task run as one vmapped,
once-compiled program. Every value not named here is the algorithm's default from `mmpo_jax.config`
(the thesis' Tables A.1/A.2 for MMPO and f-PPO, OpenAI baselines' for TRPO and PPO).

`reference` holds what the thesis reports, keyed by the point labels the sweep gives those points
(`point_label`), so the report can print thesis and reproduction side by side:
  reference["final"][task][label] = [mean, std]   (Table 3.4: final return over 6 seeds x 20 episodes)
  reference["normalized"][label] = score           (Table 3.3: normalised score averaged over 7 tasks)
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

# The seven tasks, in the order of Table 3.4, by brax name.
THESIS_TASKS = ("inverted_pendulum", "inverted_double_pendulum", "reacher", "hopper", "swimmer",
                "halfcheetah", "walker2d")
THESIS_IDS = {
    "inverted_pendulum": "InvertedPendulum-v2",
    "inverted_double_pendulum": "InvertedDoublePendulum-v2",
    "reacher": "Reacher-v2",
    "hopper": "Hopper-v2",
    "swimmer": "Swimmer-v2",
    "halfcheetah": "HalfCheetah-v2",
    "walker2d": "Walker2d-v2",
}

ALGO_DISPLAY = {"mmpo": "MMPO", "fppo": "f-PPO", "trpo": "TRPO", "ppo": "PPO-clip", "ppo_kl": "PPO-KL"}
# hyperparameters always shown in a point's label (besides the ones a grid varies or a user sets)
LABEL_KEYS = {"mmpo": ("eps", "beta"), "fppo": ("alpha",), "trpo": (), "ppo": (), "ppo_kl": ()}


def fmt_value(v: Any, key: str | None = None) -> str:
    """A hyperparameter value as the CLI spells it (`none` for beta=+inf, a selector's name)."""
    from mmpo_jax.config import SELECTORS

    if key in SELECTORS and v in (0, 1):
        return SELECTORS[key][int(v)]
    if isinstance(v, float):
        if math.isinf(v) and v > 0:
            return "none"
        return f"{v:g}"
    return str(v)


def point_label(algo: str, hparams: dict[str, Any], shown: tuple[str, ...] = ()) -> str:
    """A readable, unique-within-a-run name of a grid point, e.g. 'MMPO+Ent (eps=0.02, beta=-0.003)'.

    `hparams` holds the point's overrides (the values that differ from or were set over the
    defaults); `shown` adds keys to show in the given order. MMPO with a finite beta is MMPO+Ent.
    """
    name = ALGO_DISPLAY.get(algo, algo)
    beta = hparams.get("beta", math.inf)
    if algo == "mmpo" and not (isinstance(beta, float) and math.isinf(beta)):
        name = "MMPO+Ent"
    keys = [k for k in LABEL_KEYS.get(algo, ()) if k in hparams]
    keys += [k for k in shown if k not in keys and k in hparams]
    keys += [k for k in hparams if k not in keys]
    parts = [f"{k}={fmt_value(hparams[k], k)}" for k in keys
             if not (k == "beta" and fmt_value(hparams[k]) == "none")]
    return f"{name} ({', '.join(parts)})" if parts else name


@dataclasses.dataclass(frozen=True)
class Group:
    """One algorithm and its grid points (each a dict of hyperparameter overrides)."""
    name: str
    algo: str
    points: tuple[dict[str, Any], ...] = ({},)
    static: dict[str, Any] = dataclasses.field(default_factory=dict)


@dataclasses.dataclass(frozen=True)
class Preset:
    name: str
    description: str
    groups: tuple[Group, ...]
    tasks: tuple[str, ...] = THESIS_TASKS
    seeds: int = 6
    total_steps: int = 1_000_000
    reference: dict[str, Any] = dataclasses.field(default_factory=dict)


NONE = math.inf  # beta=none

# Table 3.3 (normalised score, averaged over 7 tasks x 6 seeds).
_TABLE_3_3 = [
    (0.01, NONE, 0.904), (0.01, -0.002, 0.890), (0.01, -0.004, 0.849), (0.01, -0.01, 0.861),
    (0.015, NONE, 0.913), (0.015, -0.002, 0.901), (0.015, -0.005, 0.898), (0.015, -0.01, 0.874),
    (0.02, NONE, 0.87), (0.02, -0.003, 0.916), (0.02, -0.004, 0.866), (0.02, -0.01, 0.873),
]

# Table 3.4 (mean +- std over 6 seeds of the 20-episode return of the final policy).
_T34_MMPO = point_label("mmpo", {"eps": 0.015, "beta": NONE})
_T34_ENT = point_label("mmpo", {"eps": 0.02, "beta": -0.003})
_TABLE_3_4 = {
    "inverted_pendulum": {_T34_MMPO: [1000.00, 0.00], _T34_ENT: [1000.00, 0.00]},
    "inverted_double_pendulum": {_T34_MMPO: [9128.91, 505.38], _T34_ENT: [8156.99, 1915.10]},
    "reacher": {_T34_MMPO: [-8.05, 1.45], _T34_ENT: [-7.66, 1.62]},
    "hopper": {_T34_MMPO: [3143.46, 710.90], _T34_ENT: [2163.49, 868.79]},
    "swimmer": {_T34_MMPO: [83.7, 24.33], _T34_ENT: [93.7, 18.28]},
    "halfcheetah": {_T34_MMPO: [1238.43, 64.87], _T34_ENT: [1769.00, 770.39]},
    "walker2d": {_T34_MMPO: [3441.81, 548.96], _T34_ENT: [3130.32, 985.00]},
}

# Fig. 3.6's baselines as the thesis ran them, OpenAI baselines' MuJoCo scripts (docs/DESIGN_CHOICES.md):
# trpo_mpi `run_mujoco` (32-32 tanh MlpPolicy; max_kl 0.01, cg_iters 10, cg_damping 0.1, vf_stepsize 1e-3,
# vf_iters 5, T=1024, gamma 0.99, lambda 0.98: the trpo defaults of mmpo_jax.config) and ppo1 `run_mujoco`
# (64-64 tanh; T=2048, 10 epochs of 64, lr 3e-4 and clip 0.2 linearly annealed, one Adam over the policy
# and value losses with the plain value loss unweighted and no gradient clipping). Both used ppo1's observation
# filter (clipped at +-5), raw rewards and advantages standardised per batch.
BASELINES_TRPO = {"hidden": [32, 32], "activation": "tanh", "data": "ppo1"}
BASELINES_PPO = {"activation": "tanh", "data": "ppo1", "anneal": True, "value_clip": False}
BASELINES_PPO_HP = {"value_coef": 1.0, "max_grad_norm": math.inf}

FPPO_ALPHAS = (-4.0, 5.0, -1.0, 2.0, 0.0, 1.0, 0.5)  # the order of Fig. 4.2's panels

PRESETS: dict[str, Preset] = {
    "table3.3": Preset(
        name="table3.3",
        description="MMPO eps x beta grid (12 points), normalised score per point (Table 3.3)",
        groups=(Group("mmpo", "mmpo", tuple({"eps": e, "beta": b} for e, b, _ in _TABLE_3_3)),),
        reference={"title": "Table 3.3 (thesis): normalised score over 7 tasks",
                   "normalized": {point_label("mmpo", {"eps": e, "beta": b}): s for e, b, s in _TABLE_3_3}},
    ),
    "table3.4": Preset(
        name="table3.4",
        description="MMPO (eps=0.015) vs MMPO+Ent (eps=0.02, beta=-0.003), final returns (Table 3.4, Figs. 3.3-3.5)",
        groups=(Group("mmpo", "mmpo", ({"eps": 0.015, "beta": NONE}, {"eps": 0.02, "beta": -0.003})),),
        reference={"title": "Table 3.4 (thesis): final return, mean +- std over 6 seeds", "final": _TABLE_3_4},
    ),
    "fig3.6": Preset(
        name="fig3.6",
        description="MMPO+Ent (eps=0.02, beta=-0.003) vs TRPO vs PPO-clip: returns, entropy, KL (Figs. 3.6-3.8)",
        groups=(Group("mmpo", "mmpo", ({"eps": 0.02, "beta": -0.003},)),
                Group("trpo", "trpo", ({},), static=dict(BASELINES_TRPO)),
                Group("ppo", "ppo", (dict(BASELINES_PPO_HP),), static=dict(BASELINES_PPO))),
    ),
    "fig4.2": Preset(
        name="fig4.2",
        description="f-PPO over seven alphas, six tasks (no Swimmer): returns and entropy (Figs. 4.2, 4.3)",
        groups=(Group("fppo", "fppo", tuple({"alpha": a} for a in FPPO_ALPHAS)),),
        tasks=tuple(t for t in THESIS_TASKS if t != "swimmer"),
    ),
}
