"""A pytest plugin: per test file, CPU seconds (the process's and its finished children's)
and wall seconds, one JSON line each to ``$CPUPLUG_OUT`` (xdist workers append).

    PYTHONPATH=results CPUPLUG_OUT=/tmp/t.jsonl python -m pytest -p suite_cpu_plugin
    python results/suite_times.py /tmp/t.jsonl
"""

import json
import os
import time

import pytest

OUT = os.environ.get("CPUPLUG_OUT", "/tmp/cpu_times.jsonl")
_state = {"file": None, "cpu": 0.0, "wall": 0.0}


def _cpu():
    t = os.times()
    return t.user + t.system + t.children_user + t.children_system


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_protocol(item, nextitem):
    f = str(item.fspath)
    if _state["file"] != f:
        _state.update(file=f, cpu=_cpu(), wall=time.time())
    yield
    if nextitem is None or str(nextitem.fspath) != f:
        with open(OUT, "a") as fh:
            fh.write(
                json.dumps(
                    dict(
                        file=os.path.relpath(f),
                        cpu=_cpu() - _state["cpu"],
                        wall=time.time() - _state["wall"],
                        pid=os.getpid(),
                    )
                )
                + "\n"
            )
        _state["file"] = None
