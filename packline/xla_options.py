"""The XLA CPU option the line is compiled with: one line's loops as single kernels.

XLA's CPU runtime runs a program as a sequence of thunks, one per fused kernel,
at about 70-130 ns of dispatch each. One line's tick is about 250 tiny kernels
(a few hundred bytes each), so dispatch, not arithmetic, set one line's speed:
0.37 ms per simulated second, against SimPy's 0.52. XLA hoists a ``while`` loop
whose one iteration reads and writes fewer than
``xla_cpu_small_while_loop_byte_threshold`` bytes into one call compiled as a
single function, with no dispatch inside; its default, 1,024 bytes, leaves the
tick (about 65 KB an iteration) out. At :data:`SMALL_LOOP_BYTES` the tick loop,
the warm-up and a rule's whole episode loop of one line are single kernels
(0.04-0.09 ms per simulated second, from 0.37), while batched lines (tens of KB
per line) and the trainer keep the multi-threaded thunk runtime, where they are
faster.

Bits: the env's integer and float arithmetic gives the same bits either way (the
golden replays and the one-by-one against batched hash check it). A matrix-vector
``dot`` does not: inside a hoisted loop XLA emits its own GEMV, which sums in
another order than the runtime's. A policy's episode loop therefore stays out:
the shipped policy's (its actor's weights alone are about 94 KB) accesses
180-210 KB an iteration, above the threshold, so its dots run as before and its
replays keep their bits. ``tests/packline/test_xla_options.py`` checks which
loops are hoisted.

The option is process-wide and read when JAX starts its CPU backend, so
:func:`apply` runs when ``packline`` is imported, before any computation. It
does nothing when ``XLA_FLAGS`` already sets ``xla_backend_extra_options`` (a
user's choice is kept), when ``PACKLINE_XLA_OPTIONS=off``, or when a backend has
already started (then it is too late, and one line runs at the thunk runtime's
speed, with the same bits).
"""

from __future__ import annotations

import os
import re
import sys
from collections.abc import MutableMapping

__all__ = [
    "SMALL_LOOP_OPTION",
    "SMALL_LOOP_BYTES",
    "FLAG",
    "DEVICE_COUNT_OPTION",
    "add_host_devices",
    "apply",
    "backend_started",
    "unhoisted_loops",
]

SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
# Between one line's tick loop (60-70 KB an iteration) and a shipped policy's
# episode loop (180-210 KB); measured with tests/packline/test_xla_options.py.
SMALL_LOOP_BYTES = 100_000
FLAG = f"--xla_backend_extra_options={SMALL_LOOP_OPTION}={SMALL_LOOP_BYTES}"
OFF_VARIABLE = "PACKLINE_XLA_OPTIONS"
DEVICE_COUNT_OPTION = "xla_force_host_platform_device_count"


def backend_started() -> bool:
    """Whether JAX has already started a backend (XLA has read its flags)."""
    if "jax" not in sys.modules:
        return False
    try:
        from jax._src import xla_bridge
    except ImportError:  # another JAX layout: assume the worst, change nothing
        return True
    started = getattr(xla_bridge, "backends_are_initialized", None)
    return True if started is None else bool(started())


def apply(environ: MutableMapping[str, str] | None = None) -> bool:
    """Add :data:`FLAG` to ``XLA_FLAGS`` unless the user set backend options.

    Args:
        environ: the environment to edit (``os.environ`` when None).

    Returns:
        True when the flag was added; False when it was already there, the user's
        ``XLA_FLAGS`` sets ``xla_backend_extra_options``, ``PACKLINE_XLA_OPTIONS``
        is ``off``, or a JAX backend has already started.
    """
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    if environ.get(OFF_VARIABLE, "").lower() == "off" or "xla_backend_extra_options" in flags:
        return False
    if backend_started():
        return False
    environ["XLA_FLAGS"] = f"{flags} {FLAG}".strip()
    return True


def add_host_devices(n: int, environ: MutableMapping[str, str] | None = None) -> bool:
    """Ask XLA for ``n`` CPU host devices unless ``XLA_FLAGS`` already names a count.

    The CLIs that split their lines over one host device per core (``train.ppo``,
    ``eval.bench``, the brax peer) call this before JAX starts. Other flags in
    ``XLA_FLAGS`` (a dump directory, a compile option) are kept beside it: only a
    count the user chose is left alone.

    Args:
        n: the number of host devices (>= 1).
        environ: the environment to edit (``os.environ`` when None).

    Returns:
        True when the flag was added; False when ``XLA_FLAGS`` already had a count.
    """
    if n < 1:
        raise ValueError(f"host devices must be >= 1, got {n}")
    environ = os.environ if environ is None else environ
    flags = environ.get("XLA_FLAGS", "")
    if DEVICE_COUNT_OPTION in flags:
        return False
    environ["XLA_FLAGS"] = f"{flags} --{DEVICE_COUNT_OPTION}={n}".strip()
    return True


def unhoisted_loops(hlo_text: str) -> list[str]:
    """The op names of the ``while`` loops a compiled program leaves to the thunk runtime.

    Args:
        hlo_text: a compiled program's optimized HLO (``jit(f).lower(...).compile().as_text()``).

    Returns:
        One op name per loop not hoisted: a hoisted loop is the root of the computation
        its ``xla_cpu_small_call`` calls, so every ``while`` that is not a root is left.
    """
    lines = [ln for ln in hlo_text.split("\n") if " while(" in ln and "ROOT" not in ln]
    return [re.search(r'op_name="([^"]+)"', ln).group(1) for ln in lines]
