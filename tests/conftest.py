"""Tests run on the CPU backend with two host devices, so that the seed-sharding path is exercised.
The flags must be set before jax is imported."""
import os
import tempfile

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = ("--xla_force_host_platform_device_count=2 "
                           "--xla_cpu_enable_concurrency_optimized_scheduler=false")
# Identical programs (e.g. the learning test's and the CLI test's) compile once per session.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "gedisc_jax_test_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")

# Modules run in this order, not alphabetically: the tests that train the shared small configs first
# (they compile them), then the ones that reuse those programs — in this process (the CLI, checkpoint
# and NaN tests) or from the persistent cache (subprocesses, notebook kernels). Unlisted modules go first.
MODULE_ORDER = ["test_training", "test_cli", "test_compare", "test_sweep", "test_checkpoint", "test_faults",
                "test_notebooks"]


def pytest_collection_modifyitems(items):
    def rank(item):
        name = item.module.__name__.rpartition(".")[2]
        return MODULE_ORDER.index(name) + 1 if name in MODULE_ORDER else 0

    items.sort(key=rank)  # stable: the order within a module is kept


import pytest  # noqa: E402


@pytest.fixture(autouse=True, scope="module")
def _release_programs_of_unlisted_modules(request):
    """After a module outside MODULE_ORDER (nothing later reuses its programs in this process), drop its
    compiled programs: the runner's in-process cache holds up to 32 runs' programs and jax's caches more,
    and the suite's process otherwise grows by every program it ever compiled (gigabytes on XLA:CPU)."""
    yield
    if request.module.__name__.rpartition(".")[2] not in MODULE_ORDER:
        import gc

        import jax

        from gedisc_jax.host import runner

        runner._COMPILED.clear()
        jax.clear_caches()
        gc.collect()
