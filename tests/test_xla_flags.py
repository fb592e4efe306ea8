"""The XLA_FLAGS edits the experiments make before JAX starts (pure string work on a dict)."""

from mmpo_jax import xla_flags


def test_loop_command_buffers_are_appended_once_and_an_explicit_choice_is_kept():
    env = {"XLA_FLAGS": "--xla_foo=1"}
    assert xla_flags.enable_loop_command_buffers(env)
    assert env["XLA_FLAGS"] == f"--xla_foo=1 {xla_flags.LOOP_COMMAND_BUFFERS}"
    xla_flags.enable_loop_command_buffers(env)
    assert env["XLA_FLAGS"].count("xla_gpu_enable_command_buffer") == 1
    mine = {"XLA_FLAGS": "--xla_gpu_enable_command_buffer="}
    assert not xla_flags.enable_loop_command_buffers(mine)
    assert mine["XLA_FLAGS"] == "--xla_gpu_enable_command_buffer="
    off = {xla_flags.OPT_OUT: "0"}
    assert not xla_flags.enable_loop_command_buffers(off) and "XLA_FLAGS" not in off


def test_disable_async_copies_creates_or_extends_the_pass_list_without_repeats():
    env = {}
    xla_flags.disable_async_copies(env)
    xla_flags.disable_async_copies(env)
    assert env["XLA_FLAGS"] == xla_flags.NO_ASYNC_COPIES
    env = {"XLA_FLAGS": "--xla_a=1 --xla_disable_hlo_passes=my-pass,gpu-copy-async-wrapper"}
    xla_flags.disable_async_copies(env)
    assert env["XLA_FLAGS"] == ("--xla_a=1 --xla_disable_hlo_passes=my-pass,gpu-copy-async-wrapper,"
                                "dynamic-slice-copy-fusion-async-wrapper")


def test_with_flags_appends_only_flags_not_set_and_keeps_explicit_values():
    both = xla_flags.with_flags("", xla_flags.FAST_CPU_COMPILE)
    assert both.split() == list(xla_flags.FAST_CPU_COMPILE)
    assert xla_flags.with_flags(both, xla_flags.FAST_CPU_COMPILE) == both
    mine = "--xla_backend_optimization_level=2 --xla_foo=1"
    assert xla_flags.with_flags(mine, xla_flags.FAST_CPU_COMPILE) == f"{mine} --xla_cpu_use_fusion_emitters=false"
