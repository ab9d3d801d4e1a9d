"""The OPC UA face of the plant: server, security, address space and command gate.

:class:`PlantServer` knows nothing of the simulator: the plant (:mod:`.plant`) tells
it what to publish at each control step and awaits its :class:`~.safety.CommandGate`,
which the ``SetMachSpeed`` and ``ReportShadowSpeed`` methods feed. It runs an
unsecured endpoint (anonymous browse, read, subscribe) and, with a certificate, a
Basic256Sha256 SignAndEncrypt endpoint for username sessions, the only ones that may
call a method (:mod:`.security`). One session at a time holds control
(``RequestControl`` / ``ReleaseControl``, a :class:`~.safety.ControlLease`): only its
commands reach the gate; shadow reports need no lease.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import datetime
import logging
from collections.abc import Callable
from pathlib import Path

import numpy as np
from asyncua import Server, ua

from packline.deploy import address_space as asp
from packline.deploy import security as sec
from packline.deploy.safety import CommandGate, ControlLease, Reason, SpeedLimits

_log = logging.getLogger("packline.deploy.plant")
HEARTBEAT_S = 0.25
PACKML_IDLE, PACKML_EXECUTE, PACKML_COMPLETE = 4, 6, 17
PRODUCTION_MODE = 1

_STATUS_OF = {
    Reason.LATE: ua.StatusCodes.BadInvalidState,
    Reason.AHEAD: ua.StatusCodes.BadInvalidState,
    Reason.IDLE: ua.StatusCodes.BadInvalidState,
    Reason.NOT_FINITE: ua.StatusCodes.BadInvalidArgument,
    Reason.OUT_OF_RANGE: ua.StatusCodes.BadOutOfRange,
    Reason.TYPE: ua.StatusCodes.BadTypeMismatch,
}


@dataclasses.dataclass(frozen=True)
class Security:
    """The plant's security setup.

    Attributes:
        users: name -> scrypt record (:func:`security.read_users`); empty: nobody
            may command.
        certificate: the plant's application certificate; None: no secured
            endpoint, so no username session (and so no command) at all.
        trust_dir: folder of client certificates to trust; None: any client
            certificate opens a secured channel (the password still decides).
    """

    users: dict
    certificate: sec.CertificatePair | None = None
    trust_dir: Path | None = None


class PlantServer:
    """The plant's OPC UA server.

    Args:
        endpoint: ``opc.tcp://HOST:PORT``.
        spec: the observation spec (``packline.deploy.spec.observation_spec``).
        limits: the speed range and accel limit commands are checked against.
        security: users and certificates.
        on_reject: called with the step a rejected command was for (the open step
            when it names none of this trace).
        lease_steps: missed steps in a row after which the holder loses control.
        on_beat: called every heartbeat; the variables it returns are published
            (those changed since the last beat), so counters move while Idle too.
        machine: the machine's record (``packline.machine.Machine.record``: name,
            layout, sha256), published under ``Layout``; None: the reference line's.
    """

    def __init__(
        self,
        endpoint: str,
        spec: dict,
        limits: SpeedLimits,
        security: Security,
        on_reject: Callable[[int], None] | None = None,
        lease_steps: int = 3,
        on_beat: Callable[[], dict] | None = None,
        machine: dict | None = None,
    ):
        self.endpoint = endpoint
        self.spec = spec
        self.machine = machine
        self.security = security
        self.refusals = sec.Refusals()
        self.gate = CommandGate(limits, _log.info)
        self.nodes: asp.MachineNodes | None = None
        self.listening = False
        self._server: Server | None = None
        self._heartbeat: asyncio.Task | None = None
        self._on_reject = on_reject or (lambda step: None)
        self._on_beat = on_beat or dict
        self._beat_values: dict = {}
        self.lease = ControlLease(lease_steps)

    async def start(self) -> None:
        """Build the address space and listen."""
        users = sec.PasswordUserManager(self.security.users, self.refusals)
        self.users = users
        server = Server(user_manager=users)
        await server.init()
        server.set_endpoint(self.endpoint)
        server.set_server_name("packline virtual plant")
        await server.set_application_uri(sec.APP_URI_PLANT)
        policies = [ua.SecurityPolicyType.NoSecurity]
        tokens: list[type] = [ua.AnonymousIdentityToken]
        cert = self.security.certificate
        if cert is not None:
            await server.load_certificate(str(cert.cert))
            await server.load_private_key(str(cert.key))
            policies.append(ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt)
            tokens.append(ua.UserNameIdentityToken)
        server.set_security_policy(policies, permission_ruleset=sec.CommandRuleset(self.refusals))
        server.set_identity_tokens(tokens)
        if self.security.trust_dir is not None:
            server.set_certificate_validator(sec.TrustList(self.security.trust_dir, self.refusals))
        methods = {
            "SetMachSpeed": self._set_speed, "ReportShadowSpeed": self._report_shadow,
            "RequestControl": self._request_control, "ReleaseControl": self._release_control,
        }  # fmt: skip
        obs_dim = int(self.spec["obs_dim"])
        self.nodes = await asp.build(server, obs_dim, self.spec, methods, self.machine)
        await self.write({"Status/StateCurrent": PACKML_IDLE, "Status/UnitModeCurrent": 1})
        await server.start()
        self._server = server
        self.listening = True
        self._heartbeat = asyncio.create_task(self._beat())
        _log.info("plant serving on %s", self.endpoint)

    async def stop(self) -> None:
        """Stop listening (clients see the connection go)."""
        if self._heartbeat is not None:
            self._heartbeat.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._heartbeat
        self.listening = False
        if self._server is not None:
            await self._server.stop()
            self._server = None

    async def _beat(self) -> None:
        n = 0
        while True:
            await asyncio.sleep(HEARTBEAT_S)
            n += 1
            values = self._on_beat()
            changed = {k: v for k, v in values.items() if self._beat_values.get(k) != v}
            self._beat_values.update(values)
            await self.write({"Status/Heartbeat": n, **changed})

    @property
    def owner(self) -> str:
        """The label of the session holding control ("" when none does)."""
        holder = self.lease.holder
        return "" if holder is None else holder.label

    def end_step(self, commanded_by_holder: bool) -> str | None:
        """Count an executed step against the lease; the lapsed holder's label, if it lapsed."""
        lapsed = self.lease.step_done(commanded_by_holder)
        if lapsed is None:
            return None
        _log.info("control of %s lapsed after %d steps without its command",
                  lapsed.label, self.lease.lapse_steps)  # fmt: skip
        return lapsed.label

    async def write(self, values: dict, when: datetime.datetime | None = None) -> None:
        """Write variables by path, each with its declared type (TypeError otherwise)."""
        when = when or datetime.datetime.now(datetime.UTC)
        for path, value in values.items():
            await self.nodes[path].write(value, when)

    async def publish(self, step: int, obs: np.ndarray, status: dict) -> None:
        """Open ``step``, publish its observation and the step (one timestamp), then status.

        The gate opens first, so an answer faster than the writes is not early.
        The observation and the step carry the same SourceTimestamp: a client pairs
        them by it. The status variables follow, while the controller computes.
        """
        self.gate.open(step)
        when = datetime.datetime.now(datetime.UTC)
        await self.write({"Control/Observation": obs}, when)
        await self.write({"Control/ControlStep": step}, when)
        await self.write(status, when)

    def _refuse_control(self, caller, what: str) -> ua.StatusCode:
        """Count and log a control refusal: BadLocked while another session holds control."""
        self.refusals.add("control")
        who = getattr(caller, "label", repr(caller))
        held = self.lease.holder is not None
        _log.info("refused %s by %s: control %s", what, who,
                  f"held by {self.owner}" if held else "not taken")  # fmt: skip
        code = ua.StatusCodes.BadLocked if held else ua.StatusCodes.BadRequestNotAllowed
        return ua.StatusCode(code)

    def _answer(self, args: tuple, shadow: bool):
        """A method call's inputs offered to the gate: [] if taken, else a Bad status."""
        caller = sec.CALLER.get()
        if not shadow and not self.lease.holds(caller):
            return self._refuse_control(caller, "a command")
        if not shadow:
            self.lease.request(caller)  # any command of the holder renews its lease, late too
        by = getattr(caller, "label", "")
        ok = (
            len(args) == 2
            and isinstance(args[0], ua.Variant)
            and args[0].VariantType == ua.VariantType.Int64
            and isinstance(args[1], ua.Variant)
            and args[1].VariantType == ua.VariantType.Double
        )
        step = self.gate.step
        if not ok:
            got = [getattr(a, "VariantType", type(a)).name for a in args]
            value = getattr(args[0], "Value", None) if args else None
            if isinstance(value, int) and not isinstance(value, bool):
                step = value
            reason = self.gate.reject(Reason.TYPE, f"arguments {got}, expected [Int64, Double]")
        else:
            step = int(args[0].Value)
            ends = not shadow or self.lease.holder is None
            reason = self.gate.offer(step, float(args[1].Value), shadow, by, ends)
        if reason is None:
            return []
        self._on_reject(step)
        return ua.StatusCode(_STATUS_OF[reason])

    async def _set_speed(self, parent, *args):
        return self._answer(args, shadow=False)

    async def _report_shadow(self, parent, *args):
        return self._answer(args, shadow=True)

    async def _request_control(self, parent, *args):
        caller = sec.CALLER.get()
        renewal = self.lease.holds(caller)
        if not isinstance(caller, sec.Identity) or not self.lease.request(caller):
            return self._refuse_control(caller, "a control request")
        if not renewal:
            _log.info("control taken by %s", caller.label)
            await self.write({"Status/ControlOwner": caller.label})
        return []

    async def _release_control(self, parent, *args):
        caller = sec.CALLER.get()
        if not self.lease.release(caller):
            return self._refuse_control(caller, "a control release")
        _log.info("control released by %s", caller.label)
        await self.write({"Status/ControlOwner": ""})
        return []
