"""A pytest plugin: per test, wall and CPU seconds and JAX's compile work, one JSON line
each to ``$PROFPLUG_OUT`` (xdist workers append).

    PYTHONPATH=results PROFPLUG_OUT=/tmp/p.jsonl python -m pytest -p suite_profile_plugin
    python results/suite_profile.py /tmp/p.jsonl

Compile work is what JAX's monitoring reports in this process: tracing to a jaxpr,
lowering to MLIR, the backend's compile (a persistent-cache hit skips the last), and
the number of backend compiles and cache hits, and each backend compile of at least
``_HEAVY_S`` by the name of the function compiled (``heavy``: ``[name, s]``). CLIs a
test starts count in its CPU seconds (finished children) but not in its compile columns.
"""

import json
import os
import time

import pytest
from jax import monitoring

OUT = os.environ.get("PROFPLUG_OUT", "/tmp/prof_times.jsonl")
_EVENTS = {
    "/jax/core/compile/jaxpr_trace_duration": "trace_s",
    "/jax/core/compile/jaxpr_to_mlir_module_duration": "lower_s",
    "/jax/core/compile/backend_compile_duration": "compile_s",
}
_acc = {"trace_s": 0.0, "lower_s": 0.0, "compile_s": 0.0, "compiles": 0, "hits": 0}
_HEAVY_S = 1.0  # backend compiles at least this long are listed by name, per test
_heavy: list = []


def _on_duration(event, duration, **kwargs):
    key = _EVENTS.get(event)
    if key:
        _acc[key] += duration
        if key == "compile_s":
            _acc["compiles"] += 1
            if duration >= _HEAVY_S:
                _heavy.append([str(kwargs.get("fun_name", "?")), round(duration, 2)])


def _on_event(event, **_):
    if event == "/jax/compilation_cache/cache_hits":
        _acc["hits"] += 1


monitoring.register_event_duration_secs_listener(_on_duration)
monitoring.register_event_listener(_on_event)


def _cpu():
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    before = dict(_acc)
    _heavy.clear()
    cpu, wall = _cpu(), time.time()
    yield
    row = {k: _acc[k] - before[k] for k in _acc}
    row.update(
        test=item.nodeid,
        file=os.path.relpath(str(item.fspath)),
        cpu=_cpu() - cpu,
        wall=time.time() - wall,
        pid=os.getpid(),
        heavy=list(_heavy),
    )
    with open(OUT, "a") as fh:
        fh.write(json.dumps(row) + "\n")
