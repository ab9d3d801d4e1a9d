"""Who may command the plant: anonymous reads, authenticated calls, every refusal counted.

One plant server (the OPC UA face, without the simulator) for the module, on a free
loopback port, with certificates, a users file and passwords made in tmp_path.
"""

import asyncio
import logging
import os
import secrets
import stat
import threading

import numpy as np
import pytest
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

from packline import env
from packline.deploy import address_space as asp
from packline.deploy import local
from packline.deploy import security as sec
from packline.deploy import spec as dspec
from packline.deploy.safety import Reason, SpeedLimits
from packline.deploy.server import PlantServer, Security


class ServerThread:
    """A PlantServer on its own event loop in a daemon thread."""

    def __init__(self, server: PlantServer):
        self.server = server
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()

    def call(self, coro, timeout=60):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(timeout)

    def close(self):
        self.call(self.server.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)


@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    return local.make_credentials(tmp_path_factory.mktemp("security"))


@pytest.fixture(scope="module")
def others(creds):
    """A second operator and an observer in the users file: name -> password."""
    users = {"second": secrets.token_urlsafe(12), "watcher": secrets.token_urlsafe(12)}
    sec.add_user(creds.users, "second", users["second"])
    sec.add_user(creds.users, "watcher", users["watcher"], role="observer")
    return users


@pytest.fixture(scope="module")
def plant(creds, others):
    cert = sec.make_certificate(creds.cert_dir, "plant", sec.APP_URI_PLANT, True)
    spec = dspec.observation_spec(env.make_params())
    server = PlantServer(
        f"opc.tcp://127.0.0.1:{local.free_port()}",
        spec,
        SpeedLimits(0.0, 0.3, 0.05, 1.0),
        Security(sec.read_users(creds.users), cert),
    )
    thread = ServerThread(server)
    thread.call(server.start())
    yield thread
    thread.close()


def _client(plant) -> Client:
    c = Client(plant.server.endpoint)
    c.application_uri = sec.APP_URI_CONTROLLER
    c.session_timeout = 60_000
    return c


async def _secure(plant, creds, user, password) -> Client:
    c = _client(plant)
    ctl = creds.cert_dir / "controller"
    await c.set_security(
        SecurityPolicyBasic256Sha256,
        f"{ctl}.der",
        f"{ctl}.pem",
        mode=ua.MessageSecurityMode.SignAndEncrypt,
    )
    c.set_user(user)
    c.set_password(password)
    return c


def _args(step, speed):
    return ua.Variant(step, ua.VariantType.Int64), ua.Variant(speed, ua.VariantType.Double)


async def _call(c: Client, ns: int, *args, method="SetMachSpeed"):
    node = c.get_node(asp.node_id(ns, "Control"))
    return await node.call_method(asp.node_id(ns, f"Control/{method}"), *args)


def test_passwords_are_salted_hashes_and_the_users_file_is_private(tmp_path):
    a, b = sec.hash_password("same"), sec.hash_password("same")
    assert a != b and "same" not in a
    assert sec.verify_password("same", a) and not sec.verify_password("other", a)
    assert not sec.verify_password("same", "garbage")
    users = tmp_path / "users"
    sec.add_user(users, "op", "pw1")
    sec.add_user(users, "eng", "pw2")
    sec.add_user(users, "op", "pw3")  # replaced
    assert stat.S_IMODE(os.stat(users).st_mode) == 0o600
    got = sec.read_users(users)
    assert sorted(got) == ["eng", "op"] and sec.verify_password("pw3", got["op"])
    assert "pw" not in users.read_text()
    (tmp_path / "bad").write_text("op:plaintext\n")
    with pytest.raises(ValueError, match="line 1"):
        sec.read_users(tmp_path / "bad")
    with pytest.raises(ValueError, match="colon"):
        sec.add_user(users, "a:b", "x")


def test_password_from_a_file_or_the_environment_never_elsewhere(tmp_path, monkeypatch):
    f = tmp_path / "pw"
    f.write_text("from-file\n")
    monkeypatch.setenv(sec.PASSWORD_ENV, "from-env")
    assert sec.read_password(f) == "from-file"
    assert sec.read_password(None) == "from-env"
    monkeypatch.delenv(sec.PASSWORD_ENV)
    with pytest.raises(ValueError, match=sec.PASSWORD_ENV):
        sec.read_password(None)
    (tmp_path / "empty").write_text("")
    with pytest.raises(ValueError, match="empty"):
        sec.read_password(tmp_path / "empty")


def test_anonymous_sessions_read_and_browse_but_may_not_call_or_write(plant):
    async def scenario():
        refused0 = plant.server.refusals.total
        async with _client(plant) as c:
            ns = await c.get_namespace_index(asp.NAMESPACE)
            text = await c.get_node(asp.node_id(ns, "Control/ObservationSpec/Json")).read_value()
            assert '"obs_dim": 300' in text
            children = await c.get_node(asp.node_id(ns, "Status")).get_children()
            assert len(children) >= 10
            plant.call(plant.server.publish(0, np.zeros(300, np.float32), {}))
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                await _call(c, ns, *_args(0, 0.14))
            node = c.get_node(asp.node_id(ns, "Status/BeltSpeed"))
            with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                await node.write_value(ua.Variant(0.2, ua.VariantType.Double))
        assert plant.server.refusals.total == refused0 + 2
        assert plant.server.refusals.counts["anonymous"] >= 2
        gate = plant.server.gate
        assert gate.is_open and gate.rejected_total == 0  # the machine never saw them
        gate.close()

    asyncio.run(scenario())


@pytest.mark.parametrize("user, which", [("commissioning", "wrong"), ("nobody", "any")])
def test_bad_credentials_fail_at_session_activation(plant, creds, user, which):
    async def scenario():
        password = creds.password if which == "right" else secrets.token_hex(8)
        before = plant.server.refusals.counts["auth"]
        c = await _secure(plant, creds, user, password)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await c.connect()
        assert plant.server.refusals.counts["auth"] == before + 1

    asyncio.run(scenario())


def test_the_controller_gives_up_at_once_on_refused_credentials(plant, creds, tmp_path):
    import subprocess

    wrong = tmp_path / "wrong"
    wrong.write_text(secrets.token_hex(8))
    argv = local.controller_argv(local.shipped_policy(), plant.server.endpoint, creds)
    argv[argv.index("--password-file") + 1] = str(wrong)
    before = plant.server.refusals.counts["auth"]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert out.returncode == 4 and "BadUserAccessDenied" in out.stderr
    assert plant.server.refusals.counts["auth"] == before + 1  # tried once, not again


def test_a_user_token_over_the_unsecured_endpoint_is_refused(plant, creds):
    async def scenario():
        before = plant.server.refusals.counts["insecure"]
        c = _client(plant)  # SecurityPolicy None, even with the right password
        c.set_user(creds.user)
        c.set_password(creds.password)
        with pytest.raises(ua.uaerrors.BadUserAccessDenied):
            await c.connect()
        assert plant.server.refusals.counts["insecure"] == before + 1

    asyncio.run(scenario())


def test_only_an_authenticated_user_reaches_the_machine(plant, creds):
    async def scenario():
        c = await _secure(plant, creds, creds.user, creds.password)
        async with c:
            ns = await c.get_namespace_index(asp.NAMESPACE)
            gate = plant.server.gate
            plant.call(plant.server.publish(7, np.zeros(300, np.float32), {}))
            waiting = asyncio.run_coroutine_threadsafe(gate.wait(5.0), plant.loop)
            assert await _call(c, ns, method="RequestControl") is None
            assert await _call(c, ns, *_args(7, 0.14)) is None  # Good, no outputs
            answer = waiting.result(5)
            assert (answer.step, answer.speed) == (7, 0.14)
            with pytest.raises(ua.uaerrors.BadInvalidState):  # step 7 is done
                await _call(c, ns, *_args(7, 0.14))
            with pytest.raises(ua.uaerrors.BadTypeMismatch):
                await _call(c, ns, ua.Variant(8, ua.VariantType.Int32), _args(8, 0.1)[1])
            assert gate.rejected[Reason.LATE] >= 1 and gate.rejected[Reason.TYPE] >= 1
            assert await _call(c, ns, method="ReleaseControl") is None

    asyncio.run(scenario())


def test_a_plant_without_a_certificate_offers_no_user_session(creds):
    async def scenario():
        spec = dspec.observation_spec(env.make_params())
        server = PlantServer(
            f"opc.tcp://127.0.0.1:{local.free_port()}",
            spec,
            SpeedLimits(0.0, 0.3, 0.05, 1.0),
            Security(sec.read_users(creds.users)),
        )
        await server.start()
        try:
            async with Client(server.endpoint) as c:
                endpoints = await c.get_endpoints()
            tokens = {t.TokenType for e in endpoints for t in e.UserIdentityTokens}
            modes = {e.SecurityMode for e in endpoints}
            assert tokens == {ua.UserTokenType.Anonymous}
            assert modes == {ua.MessageSecurityMode.None_}
        finally:
            await server.stop()

    asyncio.run(scenario())


def _open(plant, step):
    """Publish ``step`` and start the plant's wait on it (2 s); the wait's future."""
    plant.call(plant.server.publish(step, np.zeros(300, np.float32), {}))
    return asyncio.run_coroutine_threadsafe(plant.server.gate.wait(2.0), plant.loop)


def test_one_session_in_control_a_second_is_refused_and_counted(plant, creds, others):
    async def scenario():
        server = plant.server
        a = await _secure(plant, creds, creds.user, creds.password)
        b = await _secure(plant, creds, "second", others["second"])
        async with a, b:
            ns = await a.get_namespace_index(asp.NAMESPACE)
            waiting = _open(plant, 20)
            with pytest.raises(ua.uaerrors.BadRequestNotAllowed):  # control not taken
                await _call(a, ns, *_args(20, 0.1))
            assert await _call(a, ns, method="RequestControl") is None
            assert await _call(a, ns, method="RequestControl") is None  # a renewal
            control0, rejected0 = server.refusals.counts["control"], server.gate.rejected_total
            with pytest.raises(ua.uaerrors.BadLocked):
                await _call(b, ns, method="RequestControl")
            with pytest.raises(ua.uaerrors.BadLocked):
                await _call(b, ns, *_args(20, 0.2))
            with pytest.raises(ua.uaerrors.BadLocked):  # b holds nothing: a does
                await _call(b, ns, method="ReleaseControl")
            assert await _call(b, ns, *_args(20, 0.25), method="ReportShadowSpeed") is None
            assert not waiting.done()  # a shadow report does not answer a held step
            assert await _call(a, ns, *_args(20, 0.1)) is None
            answer = waiting.result(5)
            assert (answer.speed, answer.shadow) == (0.1, False)
            assert answer.by.startswith(f"{creds.user} ({sec.APP_URI_CONTROLLER})")
            assert server.gate.shadow_report.speed == 0.25
            assert server.refusals.counts["control"] == control0 + 3
            assert server.gate.rejected_total == rejected0  # refusals are not rejections
            owner = a.get_node(asp.node_id(ns, "Status/ControlOwner"))
            assert (await owner.read_value()) == answer.by
            assert await _call(a, ns, method="ReleaseControl") is None
            assert (await owner.read_value()) == ""
            assert await _call(b, ns, method="RequestControl") is None  # b takes over
            with pytest.raises(ua.uaerrors.BadLocked):
                await _call(a, ns, method="RequestControl")
            for _ in range(server.lease.lapse_steps - 1):
                assert server.end_step(False) is None
            assert server.end_step(False).startswith("second")  # lapsed after missed steps
            assert await _call(a, ns, method="RequestControl") is None  # a may take it now
            assert await _call(a, ns, method="ReleaseControl") is None

    asyncio.run(scenario())


def test_an_observer_reads_but_never_commands(plant, creds, others):
    async def scenario():
        before = plant.server.refusals.counts["observer"]
        c = await _secure(plant, creds, "watcher", others["watcher"])
        async with c:
            ns = await c.get_namespace_index(asp.NAMESPACE)
            assert await c.get_node(asp.node_id(ns, "Status/ControlOwner")).read_value() == ""
            for method, args in (("RequestControl", ()), ("SetMachSpeed", _args(0, 0.1)),
                                 ("ReportShadowSpeed", _args(0, 0.1))):  # fmt: skip
                with pytest.raises(ua.uaerrors.BadUserAccessDenied):
                    await _call(c, ns, *args, method=method)
        assert plant.server.refusals.counts["observer"] == before + 3
        assert plant.server.lease.holder is None

    asyncio.run(scenario())


def test_the_users_file_marks_observers():
    record = sec.hash_password("x") + ":observer"
    assert sec.split_record(record)[1] == "observer"
    assert sec.split_record(sec.hash_password("x"))[1] == "operator"


@pytest.fixture(scope="module")
def trusting(creds, tmp_path_factory):
    """A plant server trusting one certificate only, not the controller's."""
    folder = tmp_path_factory.mktemp("trust")
    other = sec.make_certificate(folder / "other", "controller", sec.APP_URI_CONTROLLER, False)
    (folder / "list").mkdir()
    (folder / "list" / "other.der").write_bytes(other.cert.read_bytes())
    cert = sec.make_certificate(creds.cert_dir, "plant", sec.APP_URI_PLANT, True)
    server = PlantServer(
        f"opc.tcp://127.0.0.1:{local.free_port()}",
        dspec.observation_spec(env.make_params()),
        SpeedLimits(0.0, 0.3, 0.05, 1.0),
        Security(sec.read_users(creds.users), cert, folder / "list"),
    )
    thread = ServerThread(server)
    thread.call(server.start())
    yield thread, folder
    thread.close()


def test_an_untrusted_certificate_is_refused_counted_and_logged_in_one_line(
    trusting, creds, caplog
):
    plant, _ = trusting

    async def scenario():
        c = await _secure(plant, creds, creds.user, creds.password)
        with pytest.raises(ua.uaerrors.BadCertificateUntrusted):
            await c.connect()

    with caplog.at_level(logging.DEBUG):
        asyncio.run(scenario())
    assert plant.server.refusals.counts["certificate"] == 1
    assert not [r for r in caplog.records if r.exc_info]  # no traceback
    assert any("refused client certificate" in r.getMessage() for r in caplog.records)


def test_the_controller_ends_on_an_untrusted_certificate(trusting, creds):
    import subprocess

    plant, _ = trusting
    before = plant.server.refusals.counts["certificate"]
    argv = local.controller_argv(local.shipped_policy(), plant.server.endpoint, creds)
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120)
    assert out.returncode == 5 and "BadCertificateUntrusted" in out.stderr, out.stderr
    assert "trust-dir" in out.stderr and "Traceback" not in out.stderr
    assert plant.server.refusals.counts["certificate"] == before + 1  # once, no retries


def test_a_trusted_certificate_opens_a_session(trusting, creds):
    plant, folder = trusting
    (folder / "list" / "controller.der").write_bytes(
        (creds.cert_dir / "controller.der").read_bytes()
    )
    plant.server._server.iserver.certificate_validator = sec.TrustList(
        folder / "list", plant.server.refusals
    )

    async def scenario():
        c = await _secure(plant, creds, creds.user, creds.password)
        async with c:
            assert await c.get_namespace_index(asp.NAMESPACE) >= 1

    asyncio.run(scenario())
