"""The line controller: a policy beside the machine, over OPC UA, without JAX.

It connects to the plant, reads the machine's layout (``Layout/Json``) and the
observation spec, and refuses a plant of another layout than the policy's
(``PolicyRuntime.check_layout``, naming the difference) or a policy trained on
another observation (``PolicyRuntime.check_spec``), subscribes to the control
step and the observation (paired by their common SourceTimestamp), computes each
action with the numpy runtime and calls ``SetMachSpeed(step, speed)``; with
``shadow`` it calls ``ReportShadowSpeed`` instead, which the plant logs and never
executes. Before commanding it takes control (``RequestControl``); while another
session holds it the controller stands by (each step logged ``standby``) and asks
again when ``Status/ControlOwner`` is empty. Each step is logged (step, action,
speed, round trip in ms). When the plant goes away it reconnects with exponential
backoff; a refused identity or certificate ends it.

Imports: numpy, asyncua and :mod:`packline.deploy.runtime` (no jax, flax, train, eval).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import logging
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import TextIO

import numpy as np
from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

from packline.deploy import address_space as asp
from packline.deploy import security as sec

_log = logging.getLogger("packline.deploy.controller")
PACKML_COMPLETE = 17


class SpecMismatch(RuntimeError):
    """The plant's layout or observation is not the policy's: the controller must not run."""


class AccessDenied(RuntimeError):
    """The plant refused the controller's identity: retrying would not help."""


class CertificateRefused(RuntimeError):
    """The plant does not trust the controller's certificate: retrying would not help."""


_CERTIFICATE_ERRORS = tuple(
    getattr(ua.uaerrors, name)
    for name in (
        "BadCertificateUntrusted", "BadCertificateInvalid", "BadCertificateRevoked",
        "BadCertificateTimeInvalid", "BadCertificateUriInvalid", "BadCertificateUseNotAllowed",
        "BadSecurityChecksFailed",
    )
)  # fmt: skip
_NOT_IN_CONTROL = (ua.uaerrors.BadLocked, ua.uaerrors.BadRequestNotAllowed)


@dataclasses.dataclass(frozen=True)
class ControllerOptions:
    """How the controller reaches the plant.

    Attributes:
        endpoint: ``opc.tcp://HOST:PORT``.
        shadow: compute and report, never command.
        user: user name; None for an anonymous session (which may not call).
        password: the user's password (from a file or the environment).
        certificate: the controller's application certificate (a secured session
            needs one; ``security.make_certificate``).
        backoff_s: first and largest wait between reconnection attempts.
        until_complete: return when the plant reports PackML Complete.
        timeout_s: per-request timeout.
    """

    endpoint: str
    shadow: bool = False
    user: str | None = None
    password: str | None = dataclasses.field(default=None, repr=False)
    certificate: sec.CertificatePair | None = None
    backoff_s: tuple[float, float] = (0.2, 5.0)
    until_complete: bool = False
    timeout_s: float = 4.0


class _Pairing:
    """Subscription handler: pairs ControlStep and Observation by SourceTimestamp."""

    def __init__(self, nodes: dict, queue: asyncio.Queue):
        self.nodes = nodes  # NodeId -> role ("step", "obs", "state")
        self.queue = queue
        self.pending: dict[str, dict] = {"step": {}, "obs": {}}
        self.done: set = set()
        self.state: int | None = None
        self.owner: str | None = None  # Status/ControlOwner: "" when nobody holds control
        self.state_changed = asyncio.Event()

    def datachange_notification(self, node, val, data) -> None:
        role = self.nodes.get(node.nodeid)
        if role == "state":
            self.state = val
            self.state_changed.set()
            return
        if role == "owner":
            self.owner = val
            return
        ts = data.monitored_item.Value.SourceTimestamp
        if role not in ("step", "obs") or ts is None or ts in self.done:
            return
        self.pending[role][ts] = val
        other = self.pending["obs" if role == "step" else "step"]
        if ts in other:
            step, obs = (val, other[ts]) if role == "step" else (other[ts], val)
            self.done.add(ts)
            self.pending = {"step": {}, "obs": {}}  # older halves are stale now
            if self.queue.full():
                self.queue.get_nowait()
            self.queue.put_nowait((int(step), np.asarray(obs, np.float32), time.perf_counter()))


class Controller:
    """Runs a policy against a plant until stopped (or the plant completes).

    Args:
        runtime: a ``packline.deploy.runtime.PolicyRuntime`` (or anything with
            ``check_layout(record)``, ``check_spec(spec)`` and ``act(obs, prior) -> float``).
        options: endpoint, identity, shadow mode.
        out: where the per-step log lines go.
    """

    def __init__(self, runtime, options: ControllerOptions, out: TextIO | None = None):
        self.runtime = runtime
        self.options = options
        self.out = out or sys.stdout
        self.steps = 0  # steps answered (commanded or reported)
        self.rejected = 0  # answers the plant refused
        self.sessions = 0  # sessions opened (1 + reconnections)
        self.in_control = False  # holds the plant's control lease now
        self._stop = asyncio.Event()

    def stop(self) -> None:
        """Ask :meth:`run` to return."""
        self._stop.set()

    async def run(self) -> None:
        """Serve the plant, reconnecting with exponential backoff when it goes away.

        Raises:
            SpecMismatch: the plant's layout or observation spec does not match the policy.
            AccessDenied: the plant refused the identity (bad credentials, or an
                observer, who may not command).
            CertificateRefused: the plant does not trust the certificate.
        """
        first, cap = self.options.backoff_s
        delay = first
        while not self._stop.is_set():
            try:
                complete = await self._session()
                delay = first
                if complete:
                    return
            except (SpecMismatch, AccessDenied, CertificateRefused):
                raise
            except (TimeoutError, OSError, ua.UaError, ConnectionError) as err:
                _log.warning("plant %s: %r; retrying in %.1f s", self.options.endpoint, err, delay)
                with contextlib.suppress(asyncio.TimeoutError):
                    await asyncio.wait_for(self._stop.wait(), delay)
                delay = min(2.0 * delay, cap)

    async def _client(self) -> Client:
        o = self.options
        client = Client(o.endpoint, timeout=o.timeout_s)
        client.application_uri = sec.APP_URI_CONTROLLER
        client.session_timeout = 60_000
        if o.user is not None:
            if o.certificate is None:
                raise ValueError("a user session needs the controller's certificate")
            await client.set_security(
                SecurityPolicyBasic256Sha256,
                str(o.certificate.cert),
                str(o.certificate.key),
                mode=ua.MessageSecurityMode.SignAndEncrypt,
            )
            client.set_user(o.user)
            client.set_password(o.password or "")
        return client

    async def _session(self) -> bool:
        """One connection: check the spec, subscribe, answer steps until it drops.

        Returns:
            True when the plant reported Complete (and ``until_complete`` is set).
        """
        client = await self._client()
        lost = asyncio.Event()

        async def on_lost(_exc):
            lost.set()

        client.connection_lost_callback = on_lost
        try:
            await client.connect()
        except (ua.uaerrors.BadUserAccessDenied, ua.uaerrors.BadIdentityTokenRejected) as err:
            raise AccessDenied(f"{self.options.endpoint} refused user {self.options.user!r}: "
                               f"{type(err).__name__}") from None  # fmt: skip
        except _CERTIFICATE_ERRORS as err:
            cert = self.options.certificate.cert if self.options.certificate else None
            raise CertificateRefused(
                f"{self.options.endpoint} refused the controller's certificate {cert}: "
                f"{type(err).__name__} (add it to the plant's --trust-dir)"
            ) from None
        self.sessions += 1
        try:
            ns = await client.get_namespace_index(asp.NAMESPACE)
            prior = await self._check_spec(client, ns)
            queue: asyncio.Queue = asyncio.Queue(maxsize=1)
            nodes = {
                asp.node_id(ns, "Control/ControlStep"): "step",
                asp.node_id(ns, "Control/Observation"): "obs",
                asp.node_id(ns, "Status/StateCurrent"): "state",
                asp.node_id(ns, "Status/ControlOwner"): "owner",
                asp.node_id(ns, "Status/Heartbeat"): "beat",  # keeps the subscription fresh
            }
            handler = _Pairing(nodes, queue)
            sub = await client.create_subscription(_immediate(), handler)
            await sub.create_monitored_items(_monitored_items(nodes))
            mode = "shadow" if self.options.shadow else "command"
            _log.info("controlling %s (%s)", self.options.endpoint, mode)
            return await self._serve(client, ns, prior, queue, handler, lost)
        finally:
            if self.in_control:  # stopped or done: hand control back at once
                self.in_control = False
                release = asp.node_id(ns, "Control/ReleaseControl")
                with contextlib.suppress(Exception):
                    control = client.get_node(asp.node_id(ns, "Control"))
                    await asyncio.wait_for(control.call_method(release), 1.0)
            with contextlib.suppress(Exception):
                await client.disconnect()

    async def _check_spec(self, client: Client, ns: int):
        """The plant's prior constants, after the runtime accepted its layout and spec."""
        from packline.deploy.runtime import PriorConstants

        record = await plant_machine(client, ns)
        text = await client.get_node(asp.node_id(ns, "Control/ObservationSpec/Json")).read_value()
        spec = json.loads(text)
        try:
            self.runtime.check_layout(record)
            self.runtime.check_spec(spec)
        except ValueError as err:
            raise SpecMismatch(str(err)) from None
        self.machine, self.spec = record, spec
        return PriorConstants.from_dict(spec["prior"])

    async def _serve(self, client, ns, prior, queue, handler, lost) -> bool:
        """Answer each paired step until the connection drops or the plant completes."""
        control = client.get_node(asp.node_id(ns, "Control"))
        name = "ReportShadowSpeed" if self.options.shadow else "SetMachSpeed"
        method = asp.node_id(ns, f"Control/{name}")
        request = asp.node_id(ns, "Control/RequestControl")
        v_min, v_max = float(prior.v_min), float(prior.v_max)
        can_call = self.options.user is not None
        commanding = can_call and not self.options.shadow
        self.in_control = commanding and await self._take_control(control, request)
        while not (lost.is_set() or self._stop.is_set()):
            if self.options.until_complete and handler.state == PACKML_COMPLETE:
                return True
            item = await _next(queue, lost, self._stop, handler.state_changed)
            if item is None:
                continue
            step, obs, seen = item
            if commanding and not self.in_control and handler.owner == "":
                self.in_control = await self._take_control(control, request)
            if commanding and not self.in_control:
                self.out.write(f"step={step} standby (control held by {handler.owner!r})\n")
                self.out.flush()
                continue
            try:
                action = self.runtime.act(obs, prior)
            except ValueError as err:  # e.g. a non-finite observation: the plant falls back
                _log.warning("step %d: no action (%s)", step, err)
                self.out.write(f"step={step} skipped\n")
                if self.in_control:  # the heartbeat that keeps the lease
                    self.in_control = await self._take_control(control, request)
                continue
            speed = v_min + (action + 1.0) * 0.5 * (v_max - v_min)
            status = "shadow" if self.options.shadow else "ok"
            if can_call:
                status = await self._call(control, method, step, speed, status)
            if status.startswith("refused:"):  # the lease lapsed (or was never granted)
                self.in_control = False
                if status == "refused:BadRequestNotAllowed":  # nobody holds it: ask at once
                    handler.owner = ""
            ms = 1000.0 * (time.perf_counter() - seen)
            self.steps += 1
            self.out.write(
                f"step={step} action={action:.6f} speed={speed:.6f} rtt_ms={ms:.3f} {status}\n"
            )
            self.out.flush()
        return False

    async def _take_control(self, control, request) -> bool:
        """RequestControl: True when granted, False while another session holds control.

        Raises:
            AccessDenied: the user may not command (an observer).
        """
        try:
            await control.call_method(request)
        except _NOT_IN_CONTROL as err:
            _log.info("standing by: %s", type(err).__name__)
            return False
        except ua.uaerrors.BadUserAccessDenied:
            raise AccessDenied(f"{self.options.endpoint}: user {self.options.user!r} may not "
                               "command (an observer)") from None  # fmt: skip
        _log.info("in control of %s", self.options.endpoint)
        return True

    async def _call(self, control, method, step: int, speed: float, status: str) -> str:
        args = (ua.Variant(step, ua.VariantType.Int64), ua.Variant(speed, ua.VariantType.Double))
        try:
            await control.call_method(method, *args)
        except _NOT_IN_CONTROL as err:
            return f"refused:{type(err).__name__}"
        except ua.UaStatusCodeError as err:
            self.rejected += 1
            return f"rejected:{type(err).__name__}"
        return status


async def plant_machine(client: Client, ns: int) -> dict:
    """The machine record a plant publishes (``Layout/Json``: name, layout, sha256); a
    plant without the node (one before machines) serves the reference line."""
    try:
        text = await client.get_node(asp.node_id(ns, "Layout/Json")).read_value()
    except ua.uaerrors.BadNodeIdUnknown:
        from packline.machine import load_machine

        return load_machine().record()
    return json.loads(text)


def _immediate() -> ua.CreateSubscriptionParameters:
    """A subscription the plant publishes on every change, at once (interval 0)."""
    params = ua.CreateSubscriptionParameters()
    params.RequestedPublishingInterval = 0.0
    params.RequestedLifetimeCount = 10_000
    params.RequestedMaxKeepAliveCount = 0
    params.MaxNotificationsPerPublish = 0
    params.PublishingEnabled = True
    params.Priority = 0
    return params


def _monitored_items(nodes: dict) -> list[ua.MonitoredItemCreateRequest]:
    """Monitored items reporting every write, also of an unchanged value (its timestamp)."""
    items = []
    for handle, nodeid in enumerate(nodes, start=1001):
        flt = ua.DataChangeFilter(Trigger=ua.DataChangeTrigger.StatusValueTimestamp)
        params = ua.MonitoringParameters(
            ClientHandle=handle, SamplingInterval=0.0, QueueSize=1, DiscardOldest=True, Filter=flt
        )
        read = ua.ReadValueId(NodeId=nodeid, AttributeId=ua.AttributeIds.Value)
        items.append(
            ua.MonitoredItemCreateRequest(
                ItemToMonitor=read,
                MonitoringMode=ua.MonitoringMode.Reporting,
                RequestedParameters=params,
            )  # fmt: skip
        )
    return items


async def _next(queue: asyncio.Queue, *events: asyncio.Event):
    """The next queued item, or None as soon as one of ``events`` is set."""
    get = asyncio.ensure_future(queue.get())
    waits = [asyncio.ensure_future(e.wait()) for e in events]
    done, pending = await asyncio.wait([get, *waits], return_when=asyncio.FIRST_COMPLETED)
    for task in pending:
        task.cancel()
    events[-1].clear()  # the state-change event is a wake-up, not a condition
    if get in done:
        return get.result()
    return None


def load_runtime(path: str | Path):
    """The numpy policy runtime of a policy file (``PolicyRuntime.load``)."""
    from packline.deploy.runtime import PolicyRuntime

    return PolicyRuntime.load(path)


def run_controller(runtime, options: ControllerOptions, out: TextIO | None = None,
                   on_start: Callable[[Controller], None] | None = None) -> Controller:  # fmt: skip
    """Run a :class:`Controller` in a new event loop until it returns; the controller."""
    ctl = Controller(runtime, options, out)

    async def main():
        if on_start is not None:
            on_start(ctl)
        await ctl.run()

    asyncio.run(main())
    return ctl
