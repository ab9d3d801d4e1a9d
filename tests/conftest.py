"""Test-session hygiene: compiled executables do not pile up across test modules.

The suite compiles a few hundred XLA programs in one process. Clearing JAX's
caches after each module frees the executables (and their JIT code mappings)
that no later module uses; within a module, caches (and the compile-count tests
that read them) are untouched.
"""

import jax
import pytest


@pytest.fixture(autouse=True, scope="module")
def _clear_jax_caches():
    yield
    jax.clear_caches()
