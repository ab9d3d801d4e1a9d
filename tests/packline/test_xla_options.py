"""The XLA CPU option set on import: when it applies, and what it compiles one line to."""

from __future__ import annotations

import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from packline import scheduler
from packline import xla_options as xo
from tests import compile_flags

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


@pytest.fixture
def no_backend(monkeypatch):
    monkeypatch.setattr(xo, "backend_started", lambda: False)


def test_apply_adds_the_flag_and_keeps_other_flags(no_backend):
    env = {"XLA_FLAGS": "--xla_force_host_platform_device_count=2"}
    assert xo.apply(env)
    assert env["XLA_FLAGS"] == f"--xla_force_host_platform_device_count=2 {xo.FLAG}"
    assert not xo.apply(env)  # once only
    assert env["XLA_FLAGS"].count(xo.SMALL_LOOP_OPTION) == 1
    empty: dict = {}
    assert xo.apply(empty) and empty["XLA_FLAGS"] == xo.FLAG


def test_apply_keeps_a_users_backend_options_and_can_be_turned_off(no_backend):
    mine = {"XLA_FLAGS": "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=0"}
    assert not xo.apply(mine)
    assert mine["XLA_FLAGS"].endswith("=0")
    off = {"PACKLINE_XLA_OPTIONS": "off"}
    assert not xo.apply(off) and "XLA_FLAGS" not in off


def test_apply_after_the_backend_started_changes_nothing():
    jax.block_until_ready(jnp.ones(2) + 1)  # this process's backend is up
    assert xo.backend_started()
    env: dict = {}
    assert not xo.apply(env) and env == {}


def test_importing_packline_sets_the_flag_before_jax_starts():
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_FLAGS", "PACKLINE_XLA_OPTIONS")}
    code = "import os, packline; print(os.environ.get('XLA_FLAGS'))"
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == xo.FLAG


_COMPILE_RL_REPLAY = """
import os, sys
import jax
from eval import controller_specs as ec
from eval import replay
from packline import trace_scenario as ts
from packline import traces as tr
from packline import xla_options as xo

assert xo.SMALL_LOOP_OPTION in os.environ.get("XLA_FLAGS", ""), "packline did not set it"
trace = tr.load_trace(str(tr.suite_trace_paths("validation")[0]))
spec, opts = ec.parse("rl"), replay.ReplayOptions(repeats=0)
over = replay.controller_overrides(spec, opts)
cfg, over, cap = replay.replay_setup([trace], over, opts.dt, opts.warmup_s)
n = ts.replay_steps(trace.times_s, cfg)
params = replay.trace_params(trace, cfg, cap, **over)
runner = replay.make_runner(spec.make, n)
text = runner.lower(params, n, jax.random.PRNGKey(0)).compile().as_text()
open(sys.argv[1], "w").write(text)
"""


def test_one_line_compiles_its_ticks_as_one_kernel_and_keeps_the_policy_out(tmp_path):
    """The shipped policy's single-line replay (``eval.run``'s timed path): every env
    loop (ticks, warm-up) is hoisted into a small call, only the episode loop, which
    holds the policy's dots, stays with the runtime (so its bits stay: test_golden).

    Compiled in a process at the shipped options (the suite's own skip the hoisting:
    ``tests/compile_flags.py``)."""
    out = tmp_path / "compiled.txt"
    subprocess.run(
        [sys.executable, "-c", _COMPILE_RL_REPLAY, str(out)],
        cwd=ROOT,
        env=compile_flags.shipped_environ(),
        check=True,
        capture_output=True,
        text=True,
    )
    text = out.read_text()
    assert "scatter(" not in text  # a scatter keeps its loop from being hoisted
    assert xo.unhoisted_loops(text) == ["jit(run)/while"]
    assert text.count('xla_cpu_small_call="true"') >= 4


def test_the_suite_compiles_without_hoisting_and_its_subprocesses_can_ship():
    """The suite's options (tests/compile_flags.py) are in effect here, and
    shipped_environ gives back what the run started with."""
    if os.environ.get(compile_flags.SWITCH, "").lower() == "off":
        pytest.skip("the suite runs at the shipped options")
    assert compile_flags.FAST_FLAGS in os.environ["XLA_FLAGS"]
    assert xo.SMALL_LOOP_OPTION not in os.environ["XLA_FLAGS"]
    shipped = compile_flags.shipped_environ()
    assert compile_flags.FAST_FLAGS not in shipped.get("XLA_FLAGS", "")


def test_shipped_environ_restores_what_was_there():
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/d", "PATH": "/bin"}
    assert compile_flags.enable(env)
    assert env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/d {compile_flags.FAST_FLAGS}"
    assert env[xo.OFF_VARIABLE] == "off"
    assert env[scheduler.LOOP_VARIABLE] == "1" and scheduler.attempts_as_loop(env)
    assert not scheduler.attempts_as_loop({}) and not scheduler.attempts_as_loop({"X": "1"})
    assert compile_flags.enable(env) and env["XLA_FLAGS"].count(compile_flags.FAST_FLAGS) == 1
    back = compile_flags.shipped_environ(env)
    assert back == {"XLA_FLAGS": "--xla_dump_to=/tmp/d", "PATH": "/bin"}
    off = {compile_flags.SWITCH: "off"}
    assert not compile_flags.enable(off) and "XLA_FLAGS" not in off


def test_add_host_devices_keeps_other_flags_and_a_users_count():
    env = {"XLA_FLAGS": "--xla_dump_to=/tmp/d"}
    assert xo.add_host_devices(2, env)
    assert env["XLA_FLAGS"] == f"--xla_dump_to=/tmp/d --{xo.DEVICE_COUNT_OPTION}=2"
    assert not xo.add_host_devices(4, env) and env["XLA_FLAGS"].endswith("=2")
    empty: dict = {}
    assert xo.add_host_devices(3, empty) and empty["XLA_FLAGS"] == f"--{xo.DEVICE_COUNT_OPTION}=3"
    with pytest.raises(ValueError, match=">= 1"):
        xo.add_host_devices(0, {})
