"""Test-session hygiene: faster compile options, one compilation cache for the run, and
no pile-up of executables.

The compile options (``tests/compile_flags.py``) give the shipped options' bits in
about three quarters of the compile time; the golden replays and the hoisting checks
run at the shipped options.

The suite compiles a few hundred XLA programs, many of them the same program in
another module, worker or subprocess (the reference line at the default shapes).
A persistent compilation cache shared by the whole run (both xdist workers and
every CLI the tests start, through ``JAX_COMPILATION_CACHE_DIR``) compiles each
once. It is a fresh directory per run, removed at the end, so a run never reads
another run's programs; set ``PACKLINE_TEST_JAX_CACHE`` to a directory to keep
one across runs, or to ``off`` to compile everything afresh. The cache has a size
cap, which makes JAX lock it around each read and write (two workers share it).

Clearing JAX's in-memory caches after each module frees the executables (and
their JIT code mappings) that no later module uses; within a module, caches (and
the compile-count tests that read them) are untouched.
"""

import os
import shutil
import tempfile

from tests import compile_flags

compile_flags.enable()  # before JAX starts: see tests/compile_flags.py

import jax  # noqa: E402
import pytest  # noqa: E402

_ENV = "JAX_COMPILATION_CACHE_DIR"
_MADE = "_PACKLINE_TEST_CACHE_MADE"  # set when this run made (and removes) the dir


def _cache_dir() -> str | None:
    """The run's cache directory, made by the first process that asks (the controller)."""
    asked = os.environ.get("PACKLINE_TEST_JAX_CACHE", "")
    if asked.lower() == "off":
        return None
    if os.environ.get(_ENV):
        return os.environ[_ENV]
    path = asked or tempfile.mkdtemp(prefix="packline-jax-cache-")
    os.environ[_ENV] = path  # inherited by xdist workers and the CLIs tests start
    if not asked:
        os.environ[_MADE] = path
    return path


_DIR = _cache_dir()
if _DIR is not None:
    _SETTINGS = {  # through the environment too, for the processes tests start
        "jax_compilation_cache_dir": _DIR,
        "jax_persistent_cache_min_compile_time_secs": 0.5,
        "jax_compilation_cache_max_size": 8 * 2**30,
    }
    for _name, _value in _SETTINGS.items():
        os.environ[_name.upper()] = str(_value)
        jax.config.update(_name, _value)


# The files that take longest, slowest first (wall seconds on 2 cores in the profile of
# results/suite_profile_3691889.jsonl). With `--dist loadfile --no-loadscope-reorder`
# (pyproject.toml) xdist hands the files to its two workers in collection order, the next
# one to whichever worker is free: starting with the longest evens the workers' ends
# (in that profile one worker ended 100 s after the other, with tests/train's longest
# file collected last). Only the order changes; every file not named keeps its place,
# after these. A stale list costs balance, never a result.
SLOWEST_FIRST = (
    "tests/eval/test_bench.py",
    "tests/packline/test_env.py",
    "tests/packline/deploy/test_opcua.py",
    "tests/packline/test_machines.py",
    "tests/test_golden.py",
    "tests/train/test_train_packline.py",
    "tests/eval/test_sweeps.py",
    "tests/train/test_recordings.py",
    "tests/eval/peers/test_simpy_line.py",
    "tests/packline/deploy/test_runtime.py",
    "tests/packline/test_machines_calibration.py",
    "tests/eval/peers/test_brax_ppo.py",
    "tests/train/test_train_ppo.py",
    "tests/eval/test_profile_search.py",
    "tests/packline/test_conservation.py",
    "tests/eval/test_replay.py",
    "tests/packline/test_scenarios.py",
    "tests/test_repo.py",
    "tests/eval/test_run_cli.py",
    "tests/train/test_distributed.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {path: i for i, path in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))


def pytest_unconfigure(config):
    if not hasattr(config, "workerinput") and os.environ.get(_MADE) == _DIR and _DIR:
        shutil.rmtree(_DIR, ignore_errors=True)


@pytest.fixture(autouse=True, scope="module")
def _clear_jax_caches():
    yield
    jax.clear_caches()
