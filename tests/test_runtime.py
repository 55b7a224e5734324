"""vinejax.runtime: the XLA flags a quick-compile process adds."""

from vinejax import runtime


def test_quick_compile_flags_fill_in_only_what_xla_flags_leaves_unset():
    defaults = ("--xla_backend_optimization_level=0", "--xla_cpu_enable_fast_math=false")
    assert runtime.with_xla_flags("", defaults) == " ".join(defaults)
    mine = "--xla_force_host_platform_device_count=8  --xla_backend_optimization_level=2"
    assert runtime.with_xla_flags(mine, defaults) == (
        "--xla_force_host_platform_device_count=8 --xla_backend_optimization_level=2"
        " --xla_cpu_enable_fast_math=false"
    )
