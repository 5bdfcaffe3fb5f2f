"""Tests run on the CPU backend with two host devices, so that the seed-sharding path is exercised.
The flags must be set before jax is imported.

Compiled programs that several modules use come from the session-scoped fixtures below: the first test
that asks for one compiles it (and trains it once), the runner's in-process cache keeps it for the rest of
the session, and subprocesses or notebook kernels that run the same config load it from the persistent
compilation cache it was written to. Modules may run in any order. After each module every other
compiled program is dropped (``_release_unshared_programs``)."""
import os
import sys
import tempfile
from pathlib import Path

os.environ["JAX_PLATFORMS"] = "cpu"
os.environ["XLA_FLAGS"] = ("--xla_force_host_platform_device_count=2 "
                           "--xla_cpu_enable_concurrency_optimized_scheduler=false")
# Identical programs (e.g. the learning test's and the CLI test's) compile once per session.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(tempfile.gettempdir(), "gedisc_jax_test_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
sys.path.insert(0, str(Path(__file__).parent))  # helpers.py

import pytest  # noqa: E402

from helpers import CHECKPOINT_ARGS, GEDISC_SMALL, PPO_SMALL, config_from_overrides  # noqa: E402

_SHARED: set = set()  # keys of runner._COMPILED that a session fixture compiled: kept between modules


def _run_shared(overrides, seeds: int):
    """Train ``overrides`` on ``seeds`` seeds with the runner, keeping its compiled program for the session."""
    from gedisc_jax.host import runner

    cfg, hp, opts = config_from_overrides(overrides)
    before = set(runner._COMPILED)
    result = runner.run(cfg, hp, seeds=seeds, seed=opts["seed"], chunks=opts["chunks"])
    _SHARED.update(set(runner._COMPILED) - before)
    return result


@pytest.fixture(scope="session")
def gedisc_small_run():
    """GeDISC on GEDISC_SMALL, 2 seeds (RunResult). Its program is the one test_training checks, test_cli's
    experiments.run and test_compare's GeDISC program."""
    return _run_shared(GEDISC_SMALL + ["seeds=2"], seeds=2)


@pytest.fixture(scope="session")
def ppo_small_run():
    """PPO on PPO_SMALL, 2 seeds (RunResult): test_training's and test_compare's PPO program."""
    return _run_shared(PPO_SMALL + ["seeds=2"], seeds=2)


@pytest.fixture(scope="session")
def checkpoint_reference(tmp_path_factory):
    """The run directory of an uninterrupted experiments.run of CHECKPOINT_ARGS (tiny CartPole, a checkpoint
    after each of 8 chunks): the reference of test_checkpoint's and test_faults' resume tests, whose
    program they reuse (in this process and, for their subprocesses, from the persistent cache). Its init
    and chunk programs are also those of test_runner's grouping and cut-run tests, test_lr_horizon's cut
    run and test_checkpoint's NaN test, and the quickstart notebook's kernel loads them from the
    persistent cache."""
    from experiments.run import main
    from gedisc_jax.host import runner

    out = tmp_path_factory.mktemp("checkpoint_reference")
    before = set(runner._COMPILED)
    main(CHECKPOINT_ARGS + [f"out={out}"])
    _SHARED.update(set(runner._COMPILED) - before)
    (run_dir,) = out.iterdir()
    return run_dir


@pytest.fixture(autouse=True, scope="module")
def _release_unshared_programs():
    """After each module, drop the compiled programs no session fixture holds: the runner's in-process
    cache keeps up to 32 runs' programs and jax's caches more, and the suite's process otherwise grows by
    every program it ever compiled (gigabytes on XLA:CPU; it once aborted serialising a program)."""
    yield
    import gc

    import jax

    from gedisc_jax.host import runner

    for key in [k for k in runner._COMPILED if k not in _SHARED]:
        del runner._COMPILED[key]
    jax.clear_caches()
    gc.collect()


SESSION_FIXTURES = ("gedisc_small_run", "ppo_small_run", "checkpoint_reference")


def pytest_configure(config):
    config.addinivalue_line("markers", "xdist_group(name): the pytest-xdist worker group (set in conftest)")
    config.pluginmanager.register(_XdistGroupNodeIds(), "xdist_group_node_ids")


def pytest_collection_modifyitems(config, items):
    """Under pytest-xdist (README's ``-n 2 --dist loadgroup``) a module runs in one worker, so its module
    fixtures are built once; modules that use the same session fixture are joined into one group, so that
    fixture trains once in the suite (each worker would otherwise build its own, compiling the same program
    twice on the two cores)."""
    parent = {}

    def find(x):
        while parent.setdefault(x, x) != x:
            x = parent[x]
        return x

    for item in items:
        module = item.path.name
        for name in SESSION_FIXTURES:
            if name in item.fixturenames:
                parent[find(module)] = find(name)
    groups = {}
    for item in items:
        groups.setdefault(find(item.path.name), set()).add(item.path.name)
    for item in items:
        members = groups[find(item.path.name)]
        item.add_marker(pytest.mark.xdist_group("+".join(sorted(members))))


class _XdistGroupNodeIds:
    """pytest-xdist 3.8 tells the controller an item's group by appending ``@group`` to ``item._nodeid``,
    which pytest 9.2's structured node ids no longer read (pytest-xdist#1386: ``--dist loadgroup`` then
    spreads the tests of a group over the workers, and each worker builds the session fixtures it meets).
    Also, xdist's hook runs before conftest's grouping hook above (pluggy calls later-registered hooks first), so
    it never sees these markers. On a loadgroup worker, after both, an item whose id lacks the suffix gets it."""

    @pytest.hookimpl(trylast=True)
    def pytest_collection_modifyitems(self, config, items):
        if not getattr(config.option, "loadgroup", False):  # set on the workers of --dist loadgroup
            return
        for item in items:  # the group name as xdist writes it
            names = sorted({str(m.args[0] if m.args else m.kwargs.get("name", "default"))
                            for m in item.iter_markers("xdist_group")})
            if names and not item.nodeid.endswith("@" + "_".join(names)):
                from _pytest.nodeid import NodeId  # pytest >= 9.2 (the pinned 9.2.0)

                item._id = NodeId.parse(f"{item.nodeid}@{'_'.join(names)}")
