"""A plant and a controller on this host: credentials, a plant thread, the round trip.

What commissioning and the tests share: :func:`make_credentials` (certificates, a
users file and a random password in a folder), :class:`PlantThread` (a plant served
from a background thread, so a caller can watch it, stop it and start another on
the same compiled line), :func:`controller_argv` (the controller's command line)
and :func:`round_trip_ms` (the lockstep round trip of one control step over
loopback).
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import secrets
import socket
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

from packline.deploy import security as sec

USER = "commissioning"


@dataclasses.dataclass(frozen=True)
class Credentials:
    """What a secured plant and its controller need (all files in one folder)."""

    folder: Path
    users: Path
    password_file: Path
    cert_dir: Path
    user: str = USER

    @property
    def password(self) -> str:
        return self.password_file.read_text().strip()


def make_credentials(folder: str | os.PathLike, user: str = USER) -> Credentials:
    """Certificates, a users file and a fresh random password (file mode 0600) in ``folder``."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    password_file = folder / "password"
    fd = os.open(password_file, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as f:
        f.write(secrets.token_urlsafe(24))
    creds = Credentials(folder, folder / "users", password_file, folder / "certs", user)
    sec.add_user(creds.users, user, creds.password)
    sec.make_certificates(creds.cert_dir)
    return creds


def free_port() -> int:
    """A TCP port on 127.0.0.1 that is free now."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def controller_argv(policy: str | os.PathLike, endpoint: str, creds: Credentials | None,
                    *extra: str) -> list[str]:  # fmt: skip
    """``python -m packline.deploy controller ...`` for a subprocess (password by file)."""
    argv = [sys.executable, "-m", "packline.deploy", "controller", "--policy", str(policy),
            "--endpoint", endpoint]  # fmt: skip
    if creds is not None:
        argv += ["--user", creds.user, "--password-file", str(creds.password_file),
                 "--cert-dir", str(creds.cert_dir)]  # fmt: skip
    return argv + list(extra)


class PlantThread:
    """A :class:`~packline.deploy.plant.Plant` served from a background thread.

    Args:
        plant: the plant to serve (its line compiled or not).
    """

    def __init__(self, plant):
        self.plant = plant
        self.error: BaseException | None = None
        self._loop: asyncio.AbstractEventLoop | None = None
        self._task: asyncio.Task | None = None
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._main, daemon=True)

    def _main(self) -> None:
        async def serve():
            self._loop = asyncio.get_running_loop()
            self._task = asyncio.current_task()
            self._ready.set()
            return await self.plant.serve()

        try:
            asyncio.run(serve())
        except asyncio.CancelledError:
            pass
        except BaseException as err:  # reported by join()
            self.error = err
        finally:
            self._ready.set()

    def start(self) -> PlantThread:
        self._thread.start()
        self._ready.wait()
        return self

    def serving(self) -> bool:
        """Whether the plant's server is listening."""
        server = self.plant.server
        return server is not None and server.listening

    def stop(self) -> None:
        """Cancel the plant (its server stops; clients see it go)."""
        if self._loop is not None and self._task is not None:
            self._loop.call_soon_threadsafe(self._task.cancel)

    def join(self, timeout: float | None = None) -> list[dict]:
        """Wait for the plant to finish; its rows (re-raises the plant's error)."""
        self._thread.join(timeout)
        if self._thread.is_alive():
            raise TimeoutError(f"plant still running after {timeout} s")
        if self.error is not None:
            raise self.error
        return self.plant.results

    def wait_for(self, condition, timeout: float, what: str) -> None:
        """Poll ``condition()`` every 10 ms until true (TimeoutError naming ``what``)."""
        end = time.monotonic() + timeout
        while not condition():
            if not self._thread.is_alive():
                self.join(0)
                raise RuntimeError(f"plant ended before {what}")
            if time.monotonic() > end:
                raise TimeoutError(f"no {what} within {timeout} s")
            time.sleep(0.01)


def round_trip_ms(n_steps: int = 200, policy: str | os.PathLike | None = None,
                  line=None) -> dict:  # fmt: skip
    """The lockstep round trip of one control step over loopback, in ms.

    A plant serves the first ``n_steps`` seconds of validation trace scenario_1
    (lockstep, no deadline, secured session) to the shipped policy's controller in
    a subprocess; the round trip of step k runs from the plant publishing k to its
    accepting the command for k. The first 5 steps (connection warm-up) are left out.
    ``line`` reuses a compiled :class:`~packline.deploy.plant.Line` of the reference
    machine whose capacity holds the trace and whose frame is the policy's; None makes
    one (``MachineOptions.for_policy``; about 30 s of compiling).

    Returns:
        ``{"n", "median", "p99", "max", "target_median", "target_p99"}`` (ms).
    """
    import tempfile

    from packline import trace_scenario as ts
    from packline import traces as tr
    from packline.deploy.plant import ClockOptions, Line, MachineOptions, Plant
    from packline.deploy.runtime import PolicyRuntime
    from packline.deploy.server import Security

    policy = policy or shipped_policy()
    with tempfile.TemporaryDirectory() as tmp:
        base = Path(tmp)
        trace = truncated_trace(tr.suite_trace_paths("validation")[0], n_steps + 5, base)
        creds = make_credentials(base / "creds")
        if line is None:
            longest = int(np.bincount(trace.lanes).max())  # the busiest lane's products
            options = MachineOptions.for_policy(PolicyRuntime.load(policy).training)
            line = Line(options, ts.trace_capacity(longest))
        endpoint = f"opc.tcp://127.0.0.1:{free_port()}"
        cert = sec.make_certificate(creds.cert_dir, "plant", sec.APP_URI_PLANT, True)
        security = Security(sec.read_users(creds.users), cert)
        clock = ClockOptions(deadline_s=None, linger_s=0.5)
        plant = Plant(line, [trace], endpoint, security, clock)
        argv = controller_argv(policy, endpoint, creds, "--until-complete")
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            asyncio.run(asyncio.wait_for(plant.serve(), 600))  # in this thread, as the CLI
        finally:
            if proc.poll() is None:
                proc.terminate()
            proc.wait(30)
    rtts = [r.round_trip_ms for r in plant.records[5:] if r.round_trip_ms is not None]
    return dict(
        n=len(rtts),
        median=statistics.median(rtts),
        p99=float(np.percentile(rtts, 99)),
        max=max(rtts),
        target_median=5.0,
        target_p99=20.0,
    )


def shipped_policy() -> Path:
    """The policy shipped with the package (``packline/data/policies/ppo_default.msgpack``)."""
    from importlib import resources

    return Path(str(resources.files("packline") / "data" / "policies" / "ppo_default.msgpack"))


def truncated_trace(path: str | os.PathLike, seconds: float, folder: str | os.PathLike):
    """The detections of a trace before ``seconds``, written to ``folder`` and loaded."""
    from packline import traces as tr

    trace = tr.load_trace(path)
    keep = trace.times_s < seconds
    out = Path(folder) / f"{Path(path).stem}_{seconds:g}s.csv"
    out.parent.mkdir(parents=True, exist_ok=True)
    times, lanes = trace.times_s[keep].tolist(), trace.lanes[keep].tolist()
    rows = "".join(f"{t!r},{ln}\n" for t, ln in zip(times, lanes))
    out.write_text("time_s,lane\n" + rows)
    return tr.load_trace(out)
