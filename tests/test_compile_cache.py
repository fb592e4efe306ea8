"""experiments.compile_cache (sweep key compile_cache): which folder a sweep caches its compiled
programs in, what its worker processes inherit, and that a rerun of a sweep loads every program
from that folder instead of compiling it again."""

import os
import subprocess
import sys

import pytest

from experiments import compile_cache, sweep

from tests import toy


def test_off_is_no_cache():
    assert compile_cache.resolve("off", {}) == (None, "off")
    assert compile_cache.exports(None) == {compile_cache.ENV_ENABLE: "false", compile_cache.ENV_DIR: None}


def test_auto_keeps_a_folder_already_chosen(tmp_path):
    env = {compile_cache.ENV_DIR: str(tmp_path / "from-env"), "XDG_CACHE_HOME": str(tmp_path / "xdg")}
    # JAX already pointed at a folder in this process (a script, or pytest's own cache) wins
    assert compile_cache.resolve("auto", env, configured="/some/dir")[0] == "/some/dir"
    assert compile_cache.resolve("auto", env) == (str(tmp_path / "from-env"), "$JAX_COMPILATION_CACHE_DIR")
    # JAX's own switch, turned off outside, wins over every folder
    assert compile_cache.resolve("auto", {**env, compile_cache.ENV_ENABLE: "false"}, "/some/dir")[0] is None


def test_auto_default_folder_and_none_where_it_cannot_be_made(tmp_path):
    folder, why = compile_cache.resolve("auto", {"XDG_CACHE_HOME": str(tmp_path)})
    assert folder == str(tmp_path / "mmpo_jax" / "xla") and why.startswith("the default")
    assert not (tmp_path / "mmpo_jax").exists()  # resolving creates nothing
    blocked = tmp_path / "file"
    blocked.write_text("")
    folder, why = compile_cache.resolve("auto", {"XDG_CACHE_HOME": str(blocked)})
    assert folder is None and why.startswith("off:") and "is not a directory" in why


def test_explicit_folder(tmp_path):
    assert compile_cache.resolve(str(tmp_path / "a" / "b"), {}) == (str(tmp_path / "a" / "b"), "given")
    assert compile_cache.exports("/x") == {compile_cache.ENV_ENABLE: None, compile_cache.ENV_DIR: "/x"}
    blocked = tmp_path / "file"
    blocked.write_text("")
    with pytest.raises(ValueError, match=r"compile_cache='.*file/c': .* is not a directory; valid choices: auto, off"):
        compile_cache.resolve(str(blocked / "c"), {})


def test_bad_folder_exit_2_nothing_on_disk(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "file").write_text("")
    with pytest.raises(SystemExit) as e:
        sweep.main(["env=point_mass", "compile_cache=file/xla", "out=run"])
    assert e.value.code == 2
    assert "compile_cache='file/xla'" in capsys.readouterr().err
    assert os.listdir(tmp_path) == ["file"]


def test_key_is_not_identity():
    a, b = sweep.parse(toy.TINY), sweep.parse(toy.TINY + ["compile_cache=off"])
    assert a.compile_cache == "auto" and b.compile_cache == "off" and a.identity() == b.identity()


@pytest.mark.slow
def test_rerun_loads_every_program_from_the_folder(tmp_path, child_env):
    folder = tmp_path / "xla"
    env = child_env()  # the test session's cache folder in $JAX_COMPILATION_CACHE_DIR: the key overrides it
    words = [*toy.SWEEP, "algo=mmpo", "seeds=1", "tensorboard=off", "progress=off", f"compile_cache={folder}"]

    def run(out):
        p = subprocess.run([sys.executable, "-m", "experiments.sweep", *words, f"out={tmp_path / out}"],
                           cwd=tmp_path, env=env, capture_output=True, text=True, timeout=600)
        assert p.returncode == 0, p.stdout[-2000:] + p.stderr[-3000:]
        assert f"compile cache: {folder} (given)" in p.stdout
        return sorted(os.listdir(folder))

    first = run("a")
    assert len([f for f in first if f.endswith("-cache")]) >= 3  # random baseline, training chunk, evaluation
    assert run("b") == first  # another run of the same programs compiled none of them again
