"""The plant and the controller over OPC UA: exact replay, faults, rejections, shadow.

One compiled line for the module (the reference machine, traces of up to 512
products a lane); each test serves its own plant on a free loopback port from a
thread and runs the controller as a separate process (``python -m packline.deploy
controller``), with certificates, users and a password made in tmp_path.
"""

import asyncio
import itertools
import json
import math
import subprocess
import sys
import time

import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

from packline import trace_scenario as ts
from packline import traces as tr
from packline.deploy import address_space as asp
from packline.deploy import live, local
from packline.deploy import security as sec
from packline.deploy.plant import ClockOptions, Line, MachineOptions, Plant
from packline.deploy.runtime import PolicyRuntime
from packline.deploy.safety import Answer, Reason, Source
from packline.deploy.server import HEARTBEAT_S, Security

TRACE = tr.suite_trace_paths("validation")[0]  # scenario_1


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    return tmp_path_factory.mktemp("opcua")


@pytest.fixture(scope="module")
def traces(folder):
    return {s: local.truncated_trace(TRACE, s, folder / "traces") for s in (10, 40, 120)}


@pytest.fixture(scope="module")
def creds(folder):
    return local.make_credentials(folder / "creds")


@pytest.fixture(scope="module")
def line(traces):
    longest = max(int((traces[120].lanes == ln).sum()) for ln in (0, 1))
    options = MachineOptions.for_policy(PolicyRuntime.load(local.shipped_policy()).training)
    line = Line(options, ts.trace_capacity(longest))
    line.load(traces[120])
    line.compile()
    return line


def _plant(line, creds, traces, clock, log=None, endpoint=None) -> Plant:
    cert = sec.make_certificate(creds.cert_dir, "plant", sec.APP_URI_PLANT, True)
    endpoint = endpoint or f"opc.tcp://127.0.0.1:{local.free_port()}"
    return Plant(line, traces, endpoint, Security(sec.read_users(creds.users), cert), clock, log)


def _controller(endpoint, creds, out, *extra, policy=None):
    argv = local.controller_argv(policy or local.shipped_policy(), endpoint, creds, *extra)
    with open(out.with_suffix(".err"), "a") as err:
        return subprocess.Popen(argv, stdout=open(out, "a"), stderr=err)


def _eval_run(controller: str, trace, out) -> subprocess.Popen:
    argv = [sys.executable, "-m", "eval.run", "--controller", controller, "--trace",
            str(trace.path), "--repeats", "0", "--no-progress", "--json", str(out)]  # fmt: skip
    return subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def _scenario(proc: subprocess.Popen, out) -> dict:
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    return json.loads(out.read_text())["scenarios"][0]


def test_a_lockstep_run_replays_exactly_as_the_profile_of_its_commands(
    line, creds, traces, tmp_path
):
    trace = traces[120]
    rl = _eval_run("rl", trace, tmp_path / "rl.json")  # meanwhile: the policy in JAX
    plant = _plant(line, creds, [trace], ClockOptions(deadline_s=None), tmp_path / "log")
    thread = local.PlantThread(plant).start()
    ctl = _controller(plant.endpoint, creds, tmp_path / "ctl.log", "--until-complete")
    (row,) = thread.join(600)
    assert ctl.wait(60) == 0
    steps = ts.replay_steps(trace.times_s, line.params.cfg)
    assert (row["policy_steps"], row["fallback_steps"], row["shadow_steps"]) == (steps, 0, 0)
    assert row["rejected_commands"] == 0 and row["products_detected"] == len(trace)
    assert len((tmp_path / "ctl.log").read_text().splitlines()) == steps
    assert plant.records[0].round_trip_ms is None  # step 0 waited Idle: no round trip
    assert all(r.round_trip_ms is not None for r in plant.records[1:])
    (session,) = row["commanded_by"]  # one session commanded every step
    assert row["commanded_by"][session] == steps and session.startswith(local.USER + " (urn:")
    profile = tmp_path / "log" / f"{trace.name}.profile.csv"
    replay = _scenario(
        _eval_run(f"profile:{profile}", trace, tmp_path / "p.json"), tmp_path / "p.json"
    )
    for key in line.view["summary"]:
        assert row[key] == replay[key], key  # bit for bit
    ref = _scenario(rl, tmp_path / "rl.json")
    for key in ("boxes_out", "full_boxes_out", "lost_empty_boxes", "lost_partial_boxes"):
        assert row[key] == ref[key], key
    assert abs(row["products_lost"] - ref["products_lost"]) <= 1


def _fallback_runs(src: list[str]) -> list[tuple[int, int]]:
    """The [start, end) index ranges of consecutive ``fallback`` steps."""
    runs, start = [], 0
    for source, group in itertools.groupby(src):
        end = start + len(list(group))
        if source == "fallback":
            runs.append((start, end))
        start = end
    return runs


def test_one_controller_commands_a_second_stands_by_and_takes_over_when_the_lease_lapses(
    line, creds, traces, tmp_path
):
    trace = traces[120]
    clock = ClockOptions(realtime=10.0, wait_for_controller=True, lease_steps=3, linger_s=0.2)
    plant = _plant(line, creds, [trace], clock)
    thread = local.PlantThread(plant).start()
    first = _controller(plant.endpoint, creds, tmp_path / "a.log")
    thread.wait_for(lambda: plant._counts["policy"] >= 1, 300, "the first in control")
    second = _controller(plant.endpoint, creds, tmp_path / "b.log")
    thread.wait_for(lambda: plant.server.refusals.counts["control"] >= 1, 300, "a refusal")
    step = plant.current_step + 5
    thread.wait_for(lambda: plant.current_step >= step, 300, f"step {step}")
    first.kill()
    first.wait(10)
    killed_at = plant.current_step
    (row,) = thread.join(600)
    second.terminate()
    assert second.wait(30) == 0
    src = [r.source.value for r in plant.records]
    assert len(src) == ts.replay_steps(trace.times_s, line.params.cfg)  # the run completed
    assert set(src) == {"policy", "fallback"}
    runs = _fallback_runs(src)
    # On a loaded host (2 cores, two test workers) a live controller may miss one
    # 0.1 s tick now and then: the fallback covers it, fewer than lease_steps in a
    # row, and the lease holds. The kill is the one run long enough to lapse it.
    (lapse,) = [(a, b) for a, b in runs if b - a >= clock.lease_steps]
    assert killed_at <= lapse[0] <= killed_at + 2  # the next steps had no command
    assert 3 <= lapse[1] - lapse[0] <= 5  # lapsed after 3 missed steps, the second took over
    by = [r.by for r in plant.records]
    before, after = set(by[: lapse[0]]) - {""}, set(by[lapse[1] :]) - {""}
    assert len(before) == 1 and len(after) == 1 and before != after
    assert row["lease_lapses"] == 1 and len(row["commanded_by"]) == 2
    assert "standby" in (tmp_path / "b.log").read_text()  # it never commanded meanwhile
    assert row["refused_by_reason"]["control"] >= 1 and row["rejected_commands"] == 0
    assert row["fallback_steps"] == src.count("fallback")
    assert row["policy_steps"] == src.count("policy")
    assert row["products_detected"] == len(trace)
    assert row["conservation_products"] == [0, 0] and row["conservation_boxes"] == [0, 0]
    decided = row["products_packed"] + row["products_lost"] + row["products_in_machine"]
    assert decided == row["products_detected"]


def test_the_controller_reconnects_when_the_plant_restarts(line, creds, traces, tmp_path):
    endpoint = f"opc.tcp://127.0.0.1:{local.free_port()}"
    ctl = _controller(endpoint, creds, tmp_path / "ctl.log")
    first = _plant(line, creds, [traces[40]], ClockOptions(deadline_s=None), endpoint=endpoint)
    thread = local.PlantThread(first).start()
    thread.wait_for(lambda: first.current_step >= 10, 300, "step 10")
    thread.stop()
    thread.join(60)
    assert ctl.poll() is None  # still running, retrying
    second = _plant(line, creds, [traces[40]], ClockOptions(deadline_s=None), endpoint=endpoint)
    (row,) = local.PlantThread(second).start().join(600)
    ctl.terminate()
    assert ctl.wait(30) == 0
    assert row["policy_steps"] == len(second.records) and row["fallback_steps"] == 0
    log = (tmp_path / "ctl.err").read_text()
    assert log.count("controlling") == 2 and "retrying" in log


async def _secure_client(endpoint, creds) -> Client:
    c = Client(endpoint)
    c.application_uri = sec.APP_URI_CONTROLLER
    ctl = creds.cert_dir / "controller"
    await c.set_security(SecurityPolicyBasic256Sha256, f"{ctl}.der", f"{ctl}.pem",
                         mode=ua.MessageSecurityMode.SignAndEncrypt)  # fmt: skip
    c.set_user(creds.user)
    c.set_password(creds.password)
    await c.connect()
    return c


def test_late_nan_out_of_range_and_other_step_commands_are_rejected_and_counted(
    line, creds, traces
):
    plant = _plant(line, creds, [traces[10]], ClockOptions(deadline_s=0.5))
    thread = local.PlantThread(plant).start()
    thread.wait_for(thread.serving, 120, "the plant serving")
    gate_of = lambda: plant.server.gate  # noqa: E731

    async def when_open(k):
        while not (plant.current_step == k and gate_of().is_open):
            await asyncio.sleep(0.002)

    async def idle_counters():
        async with Client(plant.endpoint) as anonymous:
            ns = await anonymous.get_namespace_index(asp.NAMESPACE)
            control = anonymous.get_node(asp.node_id(ns, "Control"))
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                await control.call_method(asp.node_id(ns, "Control/RequestControl"))
            await asyncio.sleep(3 * HEARTBEAT_S)
            node = anonymous.get_node(asp.node_id(ns, "Admin/RefusedRequests"))
            return await node.read_value()

    async def scenario():
        assert await idle_counters() == plant.server.refusals.total >= 1
        assert not plant.started  # published while Idle, with no step
        c = await _secure_client(plant.endpoint, creds)
        ns = await c.get_namespace_index(asp.NAMESPACE)
        control = c.get_node(asp.node_id(ns, "Control"))
        method = asp.node_id(ns, "Control/SetMachSpeed")
        await control.call_method(asp.node_id(ns, "Control/RequestControl"))

        async def call(step, speed, step_type=ua.VariantType.Int64):
            args = ua.Variant(step, step_type), ua.Variant(speed, ua.VariantType.Double)
            return await control.call_method(method, *args)

        await when_open(0)
        with pytest.raises(ua.uaerrors.BadInvalidArgument):
            await call(0, math.nan)
        await when_open(1)
        with pytest.raises(ua.uaerrors.BadOutOfRange):
            await call(1, 0.31)
        await when_open(2)
        with pytest.raises(ua.uaerrors.BadInvalidState):
            await call(7, 0.1)  # a command for another step
        assert await call(2, 0.14) is None  # still open: the valid one is taken
        await when_open(3)
        await when_open(4)  # step 3's deadline passed
        with pytest.raises(ua.uaerrors.BadInvalidState):
            await call(3, 0.14)  # late
        with pytest.raises(ua.uaerrors.BadTypeMismatch):
            await call(4, 0.14, ua.VariantType.Int32)
        await c.disconnect()

    asyncio.run(scenario())
    (row,) = thread.join(120)
    gate = plant.server.gate
    assert dict(gate.rejected) == {
        Reason.NOT_FINITE: 1, Reason.OUT_OF_RANGE: 1, Reason.AHEAD: 1, Reason.LATE: 1,
        Reason.TYPE: 1,
    }  # fmt: skip
    assert row["rejected_commands"] == 5
    src = [r.source.value for r in plant.records]
    assert src[:4] == ["fallback", "fallback", "policy", "fallback"] and "policy" not in src[3:]
    assert plant.records[2].command == 0.14
    # by the step each was for: step 7's came at step 2, step 3's late one at step 4
    assert [r.rejected for r in plant.records[:8]] == [1, 1, 0, 1, 1, 0, 0, 1]
    assert row["fallback_steps"] == len(src) - 1


def test_shadow_mode_reports_and_never_commands_and_every_node_is_typed(
    line, creds, traces, tmp_path
):
    plant = _plant(line, creds, [traces[40]], ClockOptions(deadline_s=None))
    thread = local.PlantThread(plant).start()
    thread.wait_for(thread.serving, 120, "the plant serving")

    async def browse():
        async with Client(plant.endpoint) as c:  # anonymous
            ns = await c.get_namespace_index(asp.NAMESPACE)
            for d in asp.VARIABLES + tuple(v for v, _ in asp.spec_variables(line.spec())):
                node = c.get_node(asp.node_id(ns, d.path))
                dv = await node.read_data_value()
                assert dv.Value.VariantType == d.vtype, d.path
                assert await node.read_data_type() == ua.NodeId(d.vtype.value), d.path
                eu = await (await node.get_child(["0:EngineeringUnits"])).read_value()
                assert isinstance(eu, ua.EUInformation) and eu.UnitId == d.unit.unit_id, d.path
            obs = await c.get_node(asp.node_id(ns, "Control/Observation")).read_value()
            assert len(obs) == line.spec()["obs_dim"]

    asyncio.run(browse())
    ctl = _controller(plant.endpoint, creds, tmp_path / "ctl.log", "--shadow", "--until-complete")
    (row,) = thread.join(600)
    assert ctl.wait(60) == 0
    n = len(plant.records)
    assert (row["shadow_steps"], row["policy_steps"], row["fallback_steps"]) == (n, 0, 0)
    assert all(r.shadow is not None and 0.0 <= r.shadow <= 0.3 for r in plant.records)
    logged = [float(ln.split("speed=")[1].split()[0]) for ln in (tmp_path / "ctl.log").open()]
    assert logged == pytest.approx([r.shadow for r in plant.records], abs=1e-6)
    assert all(ln.rstrip().endswith("shadow") for ln in (tmp_path / "ctl.log").open())


def test_a_mismatched_policy_is_refused_with_the_reason(line, creds, traces, tmp_path):
    vision = local.shipped_policy().with_name("ppo_vision.msgpack")
    plant = _plant(line, creds, [traces[10]], ClockOptions(deadline_s=None, linger_s=0.0))
    thread = local.PlantThread(plant).start()
    thread.wait_for(thread.serving, 120, "the plant serving")
    ctl = _controller(plant.endpoint, creds, tmp_path / "ctl.log", policy=vision)
    assert ctl.wait(120) == 3
    err = (tmp_path / "ctl.err").read_text()
    assert "refusing" in err and "inflow_source: plant 'counter', policy 'vision'" in err
    assert plant.current_step == 0 and not plant.started  # nothing was commanded
    thread.stop()
    thread.join(60)


def test_realtime_steps_on_the_wall_clock_whatever_comes(line, creds, traces, tmp_path):

    plant = _plant(line, creds, [traces[10]], ClockOptions(realtime=10.0, linger_s=0.0))
    ctl = _controller(plant.endpoint, creds, tmp_path / "ctl.log")
    t0 = time.monotonic()
    (row,) = local.PlantThread(plant).start().join(300)
    ctl.terminate()
    assert ctl.wait(30) == 0
    n = len(plant.records)
    assert n == 10 and row["policy_steps"] + row["fallback_steps"] == n
    assert time.monotonic() - t0 >= (n - 1) * 0.1  # one step every 0.1 s at most
    assert row["clock"] == "realtime:10" and row["products_detected"] == len(traces[10])


def test_limit_accel_holds_a_command_within_a_max_of_the_last(line, creds, traces):
    line.load(traces[10])
    last = float(line.view["last_command"])
    limited = _plant(line, creds, [traces[10]], ClockOptions(limit_accel=True))
    action, speed, source = limited._decide(Answer(0, 0.3, False, 1.0))
    assert source is Source.POLICY and speed == pytest.approx(last + 0.05)
    assert action == line.action_of_speed(speed) and limited._counts["limited"] == 1
    free = _plant(line, creds, [traces[10]], ClockOptions())
    assert free._decide(Answer(0, 0.3, False, 1.0))[1] == 0.3  # a_B,max reported, not clamped
    action, _, source = free._decide(None)
    assert source is Source.FALLBACK and action == line.view["fallback"]  # counterff's action


def test_round_trip_of_one_lockstep_step(line):
    got = local.round_trip_ms(30, line=line)
    assert got["n"] >= 25 and 0.0 < got["median"] <= got["p99"] <= got["max"] < 1000.0
    assert (got["target_median"], got["target_p99"]) == (5.0, 20.0)


class _Poller:
    """Polls the live view's data endpoint from a thread while a plant runs."""

    def __init__(self, plant, thread):
        import threading

        self.plant, self.bodies, self.errors = plant, [], []
        thread.wait_for(lambda: plant.live_url is not None, 120, "the live view")
        self._done = threading.Event()
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()

    def _poll(self):
        import urllib.request

        plant = self.plant
        while not self._done.is_set() and len(self.bodies) < 2000:  # bounded
            if len(plant.results) == len(plant.traces):
                break  # the run is over: the view goes with the plant
            try:
                with urllib.request.urlopen(self.plant.live_url + "data.json", timeout=5) as r:
                    self.bodies.append(json.loads(r.read()))
            except OSError as err:
                self.errors.append(err)
            self._done.wait(0.05)

    def stop(self) -> list[dict]:
        self._done.set()
        self._thread.join(10)
        return self.bodies


def _logged(path) -> list[tuple[int, float | None, str]]:
    """(step, speed, status) of each controller log line that answered a step (sent a call)."""
    out = []
    for ln in path.read_text().splitlines():
        if "speed=" not in ln:
            continue  # standby or skipped: nothing sent
        fields = dict(f.split("=", 1) for f in ln.split() if "=" in f)
        status = ln.split()[-1]
        speed = float(fields["speed"]) if "speed" in fields else None
        out.append((int(fields["step"]), speed, status))
    return out


@pytest.mark.parametrize(
    "clock",
    [
        ClockOptions(deadline_s=0.001, linger_s=0.5),
        ClockOptions(realtime=200.0, wait_for_controller=True, linger_s=0.5),
    ],
    ids=["lockstep-1ms", "realtime-200"],
)
def test_every_command_answered_good_is_executed_at_the_deadline(
    line, creds, traces, tmp_path, clock
):
    """Issue 37 item 1: hammer the deadline, with the live view polled meanwhile."""
    trace = traces[120]
    plant = _plant(line, creds, [trace], clock)
    plant.live_port = 0
    thread = local.PlantThread(plant).start()
    poller = _Poller(plant, thread)
    ctl = _controller(plant.endpoint, creds, tmp_path / "ctl.log", "--until-complete")
    (row,) = thread.join(600)
    assert ctl.wait(60) == 0
    bodies = poller.stop()
    logged = _logged(tmp_path / "ctl.log")
    good = [(k, v) for k, v, status in logged if status == "ok"]
    bad = [k for k, _, status in logged if status.startswith("rejected:")]
    # a controller too slow for every step lets its lease lapse: refused until it asks again
    refused = [k for k, _, status in logged if status.startswith("refused:")]
    assert len(good) + len(bad) + len(refused) == len(logged)  # every answer is Good or Bad
    assert plant.server.refusals.counts["control"] == len(refused)  # and every Bad counted
    for k, speed in good:  # answered Good: executed, as commanded, by this session
        r = plant.records[k]
        assert r.source is Source.POLICY and r.command == pytest.approx(speed, abs=1e-6), k
    assert row["policy_steps"] == len(good)  # and nothing else was executed as the policy's
    gate = plant.server.gate
    assert gate.rejected_total == len(bad) and set(gate.rejected) <= {Reason.LATE, Reason.IDLE}
    late = sum(r.rejected for r in plant.records)  # by the step each was for
    assert late == row["rejected_commands"] <= len(bad)  # the rest came after the last step
    assert row["fallback_steps"] == len(plant.records) - len(good)
    assert plant.records[0].source is Source.POLICY  # it waited for the controller
    print(f"{plant.clock.label}: {len(good)} ok, all executed; {len(bad)} rejected late, "
          f"{len(refused)} refused")  # fmt: skip
    assert not poller.errors and len(bodies) >= 3
    steps = [b["step"] for b in bodies]
    assert steps == sorted(steps) and steps[-1] > steps[0]  # it followed the run
    for body in bodies:
        series = body["series"]
        assert len(series["t"]) == len(series["executed"]) == len(series["commanded"])
        assert body["counters"]["policy_steps"] + body["counters"]["fallback_steps"] == len(
            series["t"]
        )
    final = live.live_data(plant)  # what the endpoint sends now, the run done
    assert final["trace"] == trace.name and len(final["series"]["t"]) == len(plant.records)
    for key in ("rejected_commands", "fallback_steps", "boxes_out", "policy_steps"):
        assert final["counters"][key] == row[key], key


def test_the_live_view_serves_its_page_and_library_and_nothing_else(line, creds, traces):
    import urllib.error
    import urllib.request

    plant = _plant(line, creds, [traces[10]], ClockOptions(deadline_s=None, linger_s=0.0))
    plant.live_port = 0
    thread = local.PlantThread(plant).start()
    thread.wait_for(lambda: plant.live_url is not None, 120, "the live view")
    page = urllib.request.urlopen(plant.live_url, timeout=10).read().decode()
    assert (
        "/uPlot.iife.min.js" in page
        and "/data.json" in page
        and "http" not in page.split("<body>")[1]
    )  # nothing fetched from elsewhere
    js = urllib.request.urlopen(plant.live_url + "uPlot.iife.min.js", timeout=10).read()
    assert js.startswith(b"/*! https://github.com/leeoniya/uPlot (v1.6.32) */")
    data = json.loads(urllib.request.urlopen(plant.live_url + "data.json", timeout=10).read())
    assert data["state"] == "Idle" and data["control_owner"] == "" and data["series"]["t"] == []
    req = urllib.request.Request(plant.live_url + "data.json", data=b"{}", method="POST")
    with pytest.raises(urllib.error.HTTPError) as err:
        urllib.request.urlopen(req, timeout=10)
    assert err.value.code == 405  # read-only
    assert plant.live_url.startswith("http://127.0.0.1:")
    thread.stop()
    thread.join(60)


def test_sigterm_writes_the_profile_and_run_file_of_the_trace_in_progress(
    line, creds, traces, tmp_path
):
    import os
    import signal
    import threading

    from packline.deploy.plant import run_plant

    clock = ClockOptions(deadline_s=0.02, first_deadline_s=0.02)  # no controller: fallback
    plant = _plant(line, creds, [traces[40]], clock, tmp_path / "log")

    def kill():
        end = time.monotonic() + 120
        while plant.current_step < 10 and time.monotonic() < end:
            time.sleep(0.01)
        os.kill(os.getpid(), signal.SIGTERM)

    killer = threading.Thread(target=kill, daemon=True)
    killer.start()
    rows = run_plant(plant)  # in this thread, as the command line runs it
    killer.join(10)
    (row,) = rows
    assert row["interrupted"] and 10 <= row["replayed_s"] < 40
    profile = (tmp_path / "log" / f"{traces[40].name}.profile.csv").read_text().splitlines()
    assert profile[0].endswith(",rejected,commanded_by") and len(profile) == len(plant.records) + 1
    saved = json.loads((tmp_path / "log" / f"{traces[40].name}.run.json").read_text())
    assert saved["interrupted"] and saved["fallback_steps"] == len(plant.records)
