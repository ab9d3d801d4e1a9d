"""The controller without a plant: pairing, imports, credentials on its command line."""

import asyncio
import datetime
import os
import subprocess
import sys
from types import SimpleNamespace

import numpy as np

from packline.deploy import controller as dc
from packline.deploy import local
from packline.deploy import security as sec


def _note(nodeid, ts):
    value = SimpleNamespace(SourceTimestamp=ts)
    return SimpleNamespace(nodeid=nodeid), SimpleNamespace(
        monitored_item=SimpleNamespace(Value=value)
    )


def test_step_and_observation_are_paired_by_their_timestamp_whatever_their_order():
    async def scenario():
        queue = asyncio.Queue(maxsize=1)
        roles = {"s": "step", "o": "obs", "st": "state", "b": "beat"}
        pairing = dc._Pairing(roles, queue)
        t = [datetime.datetime(2026, 1, 1, 0, 0, i) for i in range(4)]
        obs = [np.full(3, i, np.float32) for i in range(4)]

        def send(role, ts, val):
            node, data = _note(role, ts)
            pairing.datachange_notification(node, val, data)

        send("o", t[0], obs[0].tolist())
        send("b", t[0], 5)  # the heartbeat only keeps the subscription alive
        assert queue.empty()
        send("s", t[0], 0)
        step, got, _ = queue.get_nowait()
        assert step == 0 and got.dtype == np.float32 and got.tolist() == [0, 0, 0]
        send("s", t[1], 1)  # the step first this time
        send("o", t[2], obs[2].tolist())  # another instant: no pair
        assert queue.empty()
        send("o", t[1], obs[1].tolist())
        assert queue.get_nowait()[0] == 1
        send("s", t[1], 1)  # the same instant again (a re-sent initial value): ignored
        send("o", t[1], obs[1].tolist())
        assert queue.empty()
        send("o", t[3], obs[3].tolist())
        send("s", t[3], 3)
        send("st", t[3], 17)
        assert queue.get_nowait()[0] == 3 and pairing.state == 17

    asyncio.run(scenario())


def test_the_controller_loads_no_jax_flax_train_or_eval():
    code = (
        "import sys, packline.deploy.controller as c, packline.deploy.__main__;"
        "rt = c.load_runtime(sys.argv[1]);"
        "bad = [m for m in sys.modules if m.split('.')[0] in ('jax', 'flax', 'train', 'eval')];"
        "print(rt.obs_dim, bad)"
    )
    out = subprocess.run([sys.executable, "-c", code, str(local.shipped_policy())],
                         capture_output=True, text=True, check=True)  # fmt: skip
    assert out.stdout.split() == ["330", "[]"]  # 30 frames of 11: the slot balance


def test_a_user_without_a_password_is_refused_before_connecting(tmp_path):
    env = {k: v for k, v in os.environ.items() if k != sec.PASSWORD_ENV}
    argv = local.controller_argv(local.shipped_policy(), "opc.tcp://127.0.0.1:9", None,
                                 "--user", "op")  # fmt: skip
    out = subprocess.run(argv, capture_output=True, text=True, env=env, timeout=60)
    assert out.returncode == 2 and sec.PASSWORD_ENV in out.stderr


def test_a_damaged_policy_is_refused(tmp_path):
    bad = tmp_path / "bad.msgpack"
    bad.write_bytes(b"not a policy")
    argv = local.controller_argv(bad, "opc.tcp://127.0.0.1:9", None)
    out = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "bad.msgpack" in out.stderr


def test_a_missing_policy_file_ends_the_controller_with_a_message(tmp_path):
    argv = local.controller_argv(tmp_path / "missing.msgpack", "opc.tcp://127.0.0.1:9", None)
    out = subprocess.run(argv, capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and "Traceback" not in out.stderr
    assert out.stderr.startswith("error: policy file") and "No such file" in out.stderr


def test_a_plant_publishes_its_layout_and_refuses_a_policy_of_another(tmp_path):
    """A tray plant's OPC UA face (no simulator): its Layout nodes are tray's; the
    reference's policy is refused by the controller process (exit 3) with the
    difference; tray's own policy passes the layout and the spec (in process)."""
    from asyncua import Client

    from packline import env
    from packline.deploy import address_space as asp
    from packline.deploy import spec as dspec
    from packline.deploy.runtime import PolicyRuntime
    from packline.deploy.safety import SpeedLimits
    from packline.deploy.server import PlantServer, Security
    from packline.machine import load_machine

    tray = load_machine("tray")
    tray_policy = local.shipped_policy().with_name("ppo_tray.msgpack")

    async def scenario():
        server = PlantServer(
            f"opc.tcp://127.0.0.1:{local.free_port()}",
            dspec.observation_spec(env.make_params(machine="tray")),
            SpeedLimits(0.0, 0.3, 0.05, 1.0),
            Security({}),
            machine=tray.record(),
        )
        await server.start()
        try:
            async with Client(server.endpoint) as c:
                ns = await c.get_namespace_index(asp.NAMESPACE)
                read = lambda path: c.get_node(asp.node_id(ns, path)).read_value()  # noqa: E731
                assert await read("Layout/MachineName") == "tray"
                assert await read("Layout/MachineSha256") == tray.digest()
                assert [await read(f"Layout/{k}") for k in ("Lanes", "Robots", "Layers")] == [
                    1, 2, 1,
                ]  # fmt: skip
                assert await read("Layout/RobotPattern") == [0, 1]
                assert await dc.plant_machine(c, ns) == tray.record()
                names = await read("Control/ObservationSpec/FeatureNames")
                assert len(names) == 9 and names[2] == "inflow_lane0"
                ctl = dc.Controller(PolicyRuntime.load(tray_policy), dc.ControllerOptions("x"))
                prior = await ctl._check_spec(c, ns)  # tray's policy: accepted
                assert (prior.n_lanes, prior.n_layers, ctl.machine["name"]) == (1, 1, "tray")
            argv = local.controller_argv(local.shipped_policy(), server.endpoint, None)
            proc = await asyncio.create_subprocess_exec(
                *argv, stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE
            )
            _, err = await asyncio.wait_for(proc.communicate(), 120)
            return proc.returncode, err.decode()
        finally:
            await server.stop()

    code, err = asyncio.run(scenario())
    assert code == 3 and "Traceback" not in err, err
    assert "refusing to control this plant" in err and "plant's machine 'tray'" in err
    assert "(reference vs tray): n_lanes 2 vs 1; n_layers 2 vs 1; n_robots 4 vs 2" in err
