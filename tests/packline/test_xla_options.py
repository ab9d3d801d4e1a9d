"""The XLA CPU option set on import: when it applies, and what it compiles one line to."""

from __future__ import annotations

import os
import re
import subprocess
import sys

import jax
import jax.numpy as jnp
import pytest

from packline import xla_options as xo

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


def _unhoisted_loops(text: str) -> list[str]:
    """op_names of the ``while`` loops XLA left to the thunk runtime (not a small call's
    root: a hoisted loop is the root of the computation its ``xla_cpu_small_call`` calls)."""
    lines = [ln for ln in text.split("\n") if " while(" in ln and "ROOT" not in ln]
    return [re.search(r'op_name="([^"]+)"', ln).group(1) for ln in lines]


def test_one_line_compiles_its_ticks_as_one_kernel_and_keeps_the_policy_out():
    """The shipped policy's single-line replay (``eval.run``'s timed path): every env
    loop (ticks, warm-up) is hoisted into a small call, only the episode loop, which
    holds the policy's dots, stays with the runtime (so its bits stay: test_golden)."""
    from eval import controller_specs as ec
    from eval import replay
    from packline import trace_scenario as ts
    from packline import traces as tr

    assert xo.SMALL_LOOP_OPTION in os.environ.get("XLA_FLAGS", ""), "packline did not set it"
    trace = tr.load_trace(str(tr.suite_trace_paths("validation")[0]))
    spec, opts = ec.parse("rl"), replay.ReplayOptions(repeats=0)
    over = replay.controller_overrides(spec, opts)
    cfg, over, cap = replay.replay_setup([trace], over, opts.dt, opts.warmup_s)
    n = ts.replay_steps(trace.times_s, cfg)
    params = replay.trace_params(trace, cfg, cap, **over)
    runner = replay.make_runner(spec.make, n)
    text = runner.lower(params, n, jax.random.PRNGKey(0)).compile().as_text()
    assert "scatter(" not in text  # a scatter keeps its loop from being hoisted
    assert _unhoisted_loops(text) == ["jit(run)/while"]
    assert text.count('xla_cpu_small_call="true"') >= 4
