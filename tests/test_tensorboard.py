"""experiments.tensorboard: one TensorBoard run per grid point x seed, written as each chunk
finishes, each iteration once even across an interruption, switchable with tensorboard=off."""

import os

import numpy as np
import pytest

from experiments import runner, sweep, tensorboard
from experiments.files import load_npz

from tests import toy

# the shared tiny sweep (tests/toy.py): 4 iterations of 128 steps in chunks of 2; two configurations
# x two seeds (its programs come from conftest's compilation cache)
TINY = toy.TINY + ["progress=off"]
LABELS = ["MMPO_eps=0.01", "MMPO_eps=0.02"]


def test_slugs_and_run_dirs():
    assert tensorboard.slug("MMPO+Ent (eps=0.01, beta=-0.003)") == "MMPO+Ent_eps=0.01_beta=-0.003"
    assert tensorboard.slug("a/b [num_envs=16]") == "a_b_num_envs=16"
    dirs = tensorboard.run_dirs("o", "t", ["x (1)", "x [1]"], [0, 0, 1], [3, 4, 3])
    assert dirs == [os.path.join("o", "tensorboard", "t", n) for n in ("x_1_0/seed3", "x_1_0/seed4", "x_1_1/seed3")]


def test_writer_skips_non_finite_values_and_starts_over(tmp_path):
    d = str(tmp_path / "run")
    m = {"env_steps": np.array([[100.0, 200.0]]), "episode_return": np.array([[np.nan, 5.0]]),
         "kl": np.array([[0.1, 0.2]])}
    w = tensorboard.JobWriter([d], ["config text"])
    w.write(m)
    w.close()
    (tags,) = tensorboard.read_scalars(str(tmp_path)).values()
    assert sorted(tags) == ["train/episode_return", "train/kl"]
    np.testing.assert_array_equal(tags["train/episode_return"][0], [200])
    np.testing.assert_allclose(tags["train/kl"][1], [0.1, 0.2], rtol=1e-6)
    w = tensorboard.JobWriter([d], ["config text"])  # a new writer of the same run replaces the old files
    w.write({k: v[:, 1:] for k, v in m.items()})
    w.close()
    (tags,) = tensorboard.read_scalars(str(tmp_path)).values()
    np.testing.assert_array_equal(tags["train/kl"][0], [200])


def _events(out):
    return tensorboard.read_scalars(os.path.join(out, "tensorboard"))


@pytest.mark.slow
def test_sweep_writes_one_run_per_point_and_seed_and_resumes_without_duplicates(tmp_path, monkeypatch):
    full = str(tmp_path / "full")
    old = os.umask(0o027)
    try:
        assert sweep.main(TINY + [f"out={full}"]) == 0
    finally:
        os.umask(old)
    modes = {os.path.relpath(os.path.join(d, f), full): oct(os.stat(os.path.join(d, f)).st_mode & 0o777)
             for d, _, fs in os.walk(full) for f in fs}
    assert {p: m for p, m in modes.items() if m != oct(0o640)} == {}  # every file follows the umask
    ev = _events(full)
    assert sorted(ev) == [os.path.join("point_mass", lab, f"seed{s}") for lab in LABELS for s in (0, 1)]
    m = load_npz(os.path.join(full, "metrics.npz"))
    for c, lab in enumerate(LABELS):
        for s in (0, 1):
            tags = ev[os.path.join("point_mass", lab, f"seed{s}")]
            steps, kl = tags["train/kl"]
            np.testing.assert_array_equal(steps, [128, 256, 384, 512])
            np.testing.assert_allclose(kl, m["point_mass/mmpo/kl"][c, s], rtol=1e-6)
            assert "train/entropy" in tags and "train/nan" in tags

    # interrupted after the first chunk with tensorboard=off (no files), resumed with it on: every
    # iteration once, equal to the uninterrupted run's
    part = str(tmp_path / "part")
    monkeypatch.setenv(runner.STOP_ENV, "1")
    assert sweep.main(TINY + [f"out={part}", "tensorboard=off"]) == 130
    assert not os.path.exists(os.path.join(part, "tensorboard"))
    monkeypatch.delenv(runner.STOP_ENV)
    assert sweep.main(TINY + [f"out={part}"]) == 0
    ev2 = _events(part)
    assert sorted(ev2) == sorted(ev)
    for run, tags in ev.items():
        assert sorted(ev2[run]) == sorted(tags)
        for tag, (steps, values) in tags.items():
            np.testing.assert_array_equal(ev2[run][tag][0], steps, err_msg=f"{run} {tag}")
            np.testing.assert_array_equal(ev2[run][tag][1], values, err_msg=f"{run} {tag}")


def test_tensorboard_key_is_validated(tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        sweep.main(TINY + ["tensorboard=maybe", f"out={tmp_path / 'x'}"])
    assert e.value.code == 2 and "tensorboard='maybe' is not valid; valid choices: on, off" in capsys.readouterr().err
    assert sweep.parse(TINY).tensorboard and not sweep.parse(TINY + ["tensorboard=off"]).tensorboard
