"""The suite's compile options: the same bits as the shipped options, compiled faster.

The suite's CPU time is XLA's: about 70 % of it compiles programs (most of them a
line's ticks), and tracing and lowering take another 20 % (``results/suite_times.md``).
These options cut the compiling by about a third on a 2-core machine, and none
changes a bit the golden files hold (``tests/test_golden.py`` runs under them):

* ``--xla_llvm_disable_expensive_passes=true``: LLVM's vectorisers and other costly
  loop passes are skipped. Kernels may run slower; they compute the same values
  (no fast-math, no reassociation).
* ``--xla_cpu_use_fusion_emitters=false``: fused kernels are emitted by XLA's
  elemental LLVM IR emitters, not by its MLIR fusion emitters, whose pipeline is
  slower to compile; the same operations in the same order.
* ``PACKLINE_XLA_OPTIONS=off``: one line's loops are not hoisted into single kernels
  (:mod:`packline.xla_options`), so they run on the thunk runtime, which gives the
  same bits (the module's docstring and its tests) at a tenth of the speed, and
  compile in about two thirds of the time.
* ``PACKLINE_PLAN_LOOP=1``: the scheduler's planning attempts are one rolled loop
  (:mod:`packline.scheduler`), not three unrolled copies: the same bits, a tick
  compiled in about 70 % of the time, one line run slower.

What a user runs is still checked at the shipped options: the golden replays
(``tests/test_golden.py``) and the hoisting checks (``tests/packline/test_xla_options.py``)
start their processes with :func:`shipped_environ`. ``PACKLINE_TEST_FAST_COMPILE=off``
runs the whole suite at the shipped options.
"""

from __future__ import annotations

import json
import os
from collections.abc import Mapping, MutableMapping

SWITCH = "PACKLINE_TEST_FAST_COMPILE"
FAST_FLAGS = "--xla_llvm_disable_expensive_passes=true --xla_cpu_use_fusion_emitters=false"
# packline.xla_options.OFF_VARIABLE, not imported: importing packline sets its flag.
HOIST_VARIABLE = "PACKLINE_XLA_OPTIONS"
# packline.scheduler.LOOP_VARIABLE, not imported for the same reason.
PLAN_LOOP_VARIABLE = "PACKLINE_PLAN_LOOP"
_ORIGINAL = "_PACKLINE_TEST_ORIGINAL_ENV"  # what the run started with, for shipped_environ


def enable(environ: MutableMapping[str, str] | None = None) -> bool:
    """Set the fast options in ``environ`` (``os.environ``) before JAX starts a backend.

    Inherited by xdist workers and by every process a test starts. Does nothing when
    ``PACKLINE_TEST_FAST_COMPILE=off`` or when it already ran in this environment.

    Returns:
        True when the options are in effect.
    """
    environ = os.environ if environ is None else environ
    if environ.get(SWITCH, "").lower() == "off":
        return False
    if _ORIGINAL not in environ:
        keep = {k: environ.get(k) for k in ("XLA_FLAGS", HOIST_VARIABLE, PLAN_LOOP_VARIABLE)}
        environ[_ORIGINAL] = json.dumps(keep)
        flags = environ.get("XLA_FLAGS", "")
        environ["XLA_FLAGS"] = f"{flags} {FAST_FLAGS}".strip()
        environ[HOIST_VARIABLE] = "off"
        environ[PLAN_LOOP_VARIABLE] = "1"
    return True


def shipped_environ(environ: Mapping[str, str] | None = None) -> dict[str, str]:
    """A copy of ``environ`` (``os.environ``) with the options the run started with: a
    process started with it compiles as a user's does (``packline`` sets its own flag)."""
    environ = dict(os.environ if environ is None else environ)
    original = environ.pop(_ORIGINAL, None)
    if original is None:
        return environ
    for key, value in json.loads(original).items():
        if value is None:
            environ.pop(key, None)
        else:
            environ[key] = value
    return environ
