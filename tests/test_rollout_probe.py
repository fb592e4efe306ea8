"""experiments.rollout_probe: flag errors, the HLO body counts, and a small CPU run of its variants."""

import json
import os

import pytest

from experiments import rollout_probe


def test_bad_flags_name_the_choices():
    with pytest.raises(SystemExit, match=r"bad variant\(s\) \['nope'\].*choices: all or .*library"):
        rollout_probe.parse_flags(["variants=raw,nope"])
    with pytest.raises(SystemExit, match="bad shape '12by16'"):
        rollout_probe.parse_flags(["shapes=12by16"])
    with pytest.raises(SystemExit, match="bad flag 'speed=3'"):
        rollout_probe.parse_flags(["speed=3"])
    with pytest.raises(SystemExit, match=r"bad steps='0'; an integer >= 1"):
        rollout_probe.parse_flags(["steps=0"])
    with pytest.raises(SystemExit, match=r"bad train_iters='x'"):
        rollout_probe.parse_flags(["train_iters=x"])
    with pytest.raises(SystemExit, match="unknown task"):
        rollout_probe.main(["tasks=ant", "out=/nonexistent"])


def test_shapes_default_to_runs_and_envs():
    assert rollout_probe.parse_flags(["runs=3", "num_envs=5"])["shapes"] == [(3, 5)]
    assert rollout_probe.parse_flags(["shapes=12x16,48x4"])["shapes"] == [(12, 16), (48, 4)]


def test_small_run_times_and_counts_each_variant(tmp_path):
    variants = ["raw", "runs_raw", "policy_flat", "library"]
    rollout_probe.main(["tasks=point_mass", "shapes=2x4", "steps=6", "repeats=1", "hlo=1",
                        f"variants={','.join(variants)}", f"out={tmp_path}"])
    doc = json.loads((tmp_path / "cpu-rollout-probe.json").read_text())
    rows = {r["variant"]: r for r in doc["rows"]}
    assert list(rows) == variants
    for r in rows.values():
        assert r["ms_per_step"] > 0 and r["body_ops"]["kernels"] > 0, r
        assert os.path.exists(tmp_path / "hlo" / f"point_mass-2x4-{r['variant']}.txt.gz")
    assert rows["raw"]["vs_raw"] == 1.0
    # the library's step loop holds the env step and more (policy, statistics, stacked outputs)
    assert rows["library"]["body_ops"]["kernels"] > rows["raw"]["body_ops"]["kernels"]
    assert "| point_mass | 2 x 4 | library |" in (tmp_path / "cpu-rollout-probe.md").read_text()


def test_body_op_counts_finds_the_loop_by_trips():
    text = """HloModule m

%body (p: (s32[], f32[4])) -> (s32[], f32[4]) {
  %p = (s32[], f32[4]) parameter(0)
  %a = f32[4]{0} fusion(%x), kind=kLoop, calls=%f
  %b = f32[4]{0} copy(%a)
  %c = f32[4]{0} custom-call(%b), custom_call_target="x"
  %d = f32[4]{0} bitcast(%c)
  ROOT %t = (s32[], f32[4]) tuple(%i, %d)
}

ENTRY %main () -> f32[4] {
  %w = (s32[], f32[4]) while(%init), condition=%cond, body=%body, backend_config={"known_trip_count":{"n":"7"}}
}
"""
    ops = rollout_probe.body_op_counts(text, 7)
    assert ops["fusion"] == 1 and ops["copy"] == 1 and ops["custom-call"] == 1 and ops["bitcast"] == 1
    assert ops["kernels"] == 3  # parameter, bitcast and tuple launch nothing
    assert rollout_probe.body_op_counts(text, 8) == {}


def test_from_trained_states(tmp_path):
    """train_iters=1: the variants step from the states and policies one training iteration reached."""
    rollout_probe.main(["tasks=point_mass", "shapes=2x4", "steps=6", "repeats=1", "variants=raw,library",
                        "train_iters=1", f"out={tmp_path}"])
    doc = json.loads((tmp_path / "cpu-rollout-probe.json").read_text())
    assert [r["variant"] for r in doc["rows"]] == ["raw", "library"]
    assert all(r["train_iters"] == 1 and r["ms_per_step"] > 0 for r in doc["rows"])
