"""Command line of the deployment: the virtual plant, the controller, users, certificates.

Usage:
    python -m packline.deploy plant (--trace T ... | --suite NAME) [--machine NAME_OR_FILE]
        [--endpoint URL]
        [--clock lockstep|realtime[:FACTOR]] [--deadline S|none] [--first-deadline S|none]
        [--fallback counterff|baseline] [--limit-accel] [--users FILE] [--cert-dir DIR]
        [--trust-dir DIR] [--log DIR] [--wait-for-controller] [--lease-steps N]
        [--live-port PORT] [machine options]
    python -m packline.deploy controller --policy P --endpoint URL [--shadow]
        [--user NAME] [--password-file F] [--cert-dir DIR] [--until-complete] [--log FILE]
    python -m packline.deploy adduser --users FILE --user NAME [--password-file F] [--observer]
    python -m packline.deploy certs --cert-dir DIR

Passwords come from a file or the environment variable PACKLINE_OPCUA_PASSWORD,
never from the command line. Only ``plant`` imports JAX.

Exit codes of ``controller``: 0 stopped or the plant completed; 2 a bad argument or
input file (a missing or damaged policy, no password); 3 the plant's layout (its
machine's lanes, robots, layers, patterns) or observation is not the policy's; 4 the
plant refused the user (credentials, or an observer); 5 the plant does not trust the
controller's certificate.
"""

from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from pathlib import Path

from packline.deploy import security as sec

DEFAULT_ENDPOINT = "opc.tcp://127.0.0.1:4840"


def _seconds_or_none(text: str) -> float | None:
    if text.lower() == "none":
        return None
    value = float(text)
    if not value >= 0:
        raise argparse.ArgumentTypeError(f"{text!r}: seconds >= 0 or none")
    return value


def _positive_int(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"{text!r}: a whole number >= 1")
    return value


def _port(text: str) -> int:
    value = int(text)
    if not 0 <= value <= 65535:
        raise argparse.ArgumentTypeError(f"{text!r}: a TCP port, 0 to 65535 (0: any free one)")
    return value


def _clock(text: str) -> float | None:
    """``lockstep`` -> None; ``realtime[:FACTOR]`` -> FACTOR."""
    kind, _, factor = text.partition(":")
    if kind == "lockstep" and not factor:
        return None
    if kind == "realtime":
        value = float(factor) if factor else 1.0
        if value > 0:
            return value
    raise argparse.ArgumentTypeError(f"{text!r}: lockstep or realtime[:FACTOR], FACTOR > 0")


def _plant_args(sub) -> None:
    p = sub.add_parser("plant", help="serve the simulator as an OPC UA machine", allow_abbrev=False)
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--trace", nargs="+", metavar="FILE", help="CSV traces (time_s,lane)")
    src.add_argument("--suite", help="a packaged trace set of the machine: validation or stoppages")
    p.add_argument(
        "--machine",
        default="reference",
        metavar="NAME_OR_FILE",
        help="machine file (TOML) or a shipped machine (reference, tray, wide, tall) the plant "
        "simulates and publishes (Layout nodes); default reference (docs/machines.md)",
    )
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT)
    p.add_argument("--clock", type=_clock, default=None, help="lockstep | realtime[:FACTOR]")
    p.add_argument(
        "--deadline",
        type=_seconds_or_none,
        default=1.0,
        help="wall seconds to wait for a command (default 1; none: forever)",
    )
    p.add_argument(
        "--first-deadline",
        type=_seconds_or_none,
        default=None,
        help="lockstep: wait for the very first command (default none: Idle until it)",
    )
    p.add_argument("--fallback", choices=("counterff", "baseline"), default="counterff")
    p.add_argument("--limit-accel", action="store_true", help="hold commands within a_B,max")
    p.add_argument("--users", metavar="FILE", help="users file (adduser writes it)")
    p.add_argument(
        "--cert-dir",
        metavar="DIR",
        help="the plant's certificate plant.der/plant.pem (made if missing)",
    )
    p.add_argument("--trust-dir", metavar="DIR", help="trust only client certificates here")
    p.add_argument("--log", metavar="DIR", help="write NAME.profile.csv and NAME.run.json")
    p.add_argument("--linger", type=float, default=1.0, help="seconds to serve after the end")
    p.add_argument(
        "--wait-for-controller",
        action="store_true",
        help="realtime: stay Idle until the first command (up to --first-deadline)",
    )
    p.add_argument(
        "--lease-steps",
        type=_positive_int,
        default=3,
        help="steps without the holder's command after which its control lapses (default 3)",
    )
    p.add_argument(
        "--live-port",
        type=_port,
        default=None,
        help="serve the read-only live view on http://127.0.0.1:PORT/ (default: none)",
    )
    p.add_argument(
        "--gamma", type=float, help="control delay [s] (default: the machine's; 1 on reference)"
    )
    p.add_argument(
        "--delta", type=float, help="planned delay [s] (default: the machine's; 8 on reference)"
    )
    p.add_argument("--history", type=int, help="observation frames (default: the machine's, 30)")
    p.add_argument("--inflow-source", choices=("counter", "vision"), default="counter")
    p.add_argument(
        "--obs-imbalance",
        action="store_true",
        help="each frame ends with the box slots' balance (for a policy trained with it)",
    )
    p.add_argument("--no-obs-matching", action="store_true")
    p.add_argument("--dt", type=float, default=0.05)
    p.add_argument("--warmup", type=float, default=60.0)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--verbose", action="store_true", help="asyncua's own log too")


def _controller_args(sub) -> None:
    p = sub.add_parser("controller", help="run a policy against a plant", allow_abbrev=False)
    p.add_argument("--policy", required=True, help="policy file (msgpack)")
    p.add_argument("--endpoint", default=DEFAULT_ENDPOINT)
    p.add_argument("--shadow", action="store_true", help="compute and report, never command")
    p.add_argument("--user", help="user name (password from --password-file or "
                   f"{sec.PASSWORD_ENV})")  # fmt: skip
    p.add_argument("--password-file", metavar="F")
    p.add_argument(
        "--cert-dir",
        metavar="DIR",
        help="the controller's certificate controller.der/.pem (made if missing)",
    )
    p.add_argument(
        "--until-complete", action="store_true", help="exit when the plant reports Complete"
    )
    p.add_argument("--log", metavar="FILE", help="append the step log here (default stdout)")
    p.add_argument("--verbose", action="store_true")


def parser() -> argparse.ArgumentParser:
    doc = __doc__.split("\n")[0]
    p = argparse.ArgumentParser(
        prog="python -m packline.deploy", description=doc, allow_abbrev=False
    )
    sub = p.add_subparsers(dest="command", required=True)
    _plant_args(sub)
    _controller_args(sub)
    a = sub.add_parser("adduser", help="add or replace a user in a users file")
    a.add_argument("--users", required=True, metavar="FILE")
    a.add_argument("--user", required=True)
    a.add_argument("--password-file", metavar="F")
    a.add_argument("--observer", action="store_true", help="may read and subscribe, not command")
    c = sub.add_parser("certs", help="make the plant's and a controller's certificates")
    c.add_argument("--cert-dir", required=True, metavar="DIR")
    return p


def _logging(verbose: bool) -> None:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    logging.getLogger("asyncua").setLevel(logging.WARNING if verbose else logging.CRITICAL)


def _plant(args) -> int:
    from packline import trace_scenario as ts
    from packline import traces as tr
    from packline.deploy.plant import ClockOptions, Line, MachineOptions, Plant, run_plant
    from packline.deploy.server import Security
    from packline.machine import load_machine

    try:  # a bad machine file, trace or users file: its message, no traceback
        m = load_machine(args.machine)
        if args.trace:
            traces = [tr.load_trace(t, m.n_lanes) for t in args.trace]
        else:
            traces = tr.load_suite(args.suite, m.name, m.n_lanes)
        users = sec.read_users(args.users) if args.users else {}
    except (ValueError, FileNotFoundError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cert = None
    if args.cert_dir:
        cert = sec.make_certificate(Path(args.cert_dir), "plant", sec.APP_URI_PLANT, True)
    security = Security(users, cert, Path(args.trust_dir) if args.trust_dir else None)
    machine = MachineOptions(
        dt=args.dt, warmup_s=args.warmup, history=args.history, gamma_s=args.gamma,
        delta_s=args.delta, obs_matching=not args.no_obs_matching,
        inflow_source=args.inflow_source, obs_imbalance=args.obs_imbalance, seed=args.seed,
        fallback=args.fallback, machine=args.machine,
    )  # fmt: skip
    clock = ClockOptions(args.clock, args.deadline, args.first_deadline, args.limit_accel,
                         args.linger, args.wait_for_controller, args.lease_steps)  # fmt: skip
    longest = max(max(int((t.lanes == ln).sum()) for ln in range(m.n_lanes)) for t in traces)
    line = Line(machine, ts.trace_capacity(longest))
    log = Path(args.log) if args.log else None
    plant = Plant(line, traces, args.endpoint, security, clock, log, args.live_port)
    rows = run_plant(plant)
    for r in rows:
        print(f"{r['name']}: packed {r['products_packed']}, lost {r['products_lost']}, "
              f"boxes out {r['boxes_out']} (partial {r['lost_partial_boxes']}, empty "
              f"{r['lost_empty_boxes']}), policy {r['policy_steps']}, fallback "
              f"{r['fallback_steps']}, shadow {r['shadow_steps']}, rejected "
              f"{r['rejected_commands']}, refused {r['refused_requests']}")  # fmt: skip
    return 0


def _controller(args) -> int:
    from packline.deploy.controller import (
        AccessDenied,
        CertificateRefused,
        ControllerOptions,
        SpecMismatch,
        load_runtime,
        run_controller,
    )

    try:
        runtime = load_runtime(args.policy)
        password = sec.read_password(args.password_file) if args.user else None
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    cert = None
    if args.user is not None:
        folder = Path(args.cert_dir) if args.cert_dir else Path.home() / ".packline" / "certs"
        cert = sec.make_certificate(folder, "controller", sec.APP_URI_CONTROLLER, False)
    options = ControllerOptions(args.endpoint, args.shadow, args.user, password, cert,
                                until_complete=args.until_complete)  # fmt: skip
    out = open(args.log, "a") if args.log else sys.stdout  # noqa: SIM115

    def stop(ctl) -> None:
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        asyncio.get_running_loop().add_signal_handler(signal.SIGTERM, ctl.stop)

    try:
        run_controller(runtime, options, out, on_start=stop)
    except SpecMismatch as err:
        print(f"error: refusing to control this plant: {err}", file=sys.stderr)
        return 3
    except AccessDenied as err:
        print(f"error: {err}", file=sys.stderr)
        return 4
    except CertificateRefused as err:
        print(f"error: {err}", file=sys.stderr)
        return 5
    except KeyboardInterrupt:
        pass
    return 0


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    if args.command in ("plant", "controller"):
        _logging(args.verbose)
    if args.command == "plant":
        return _plant(args)
    if args.command == "controller":
        return _controller(args)
    if args.command == "adduser":
        try:
            role = "observer" if args.observer else "operator"
            sec.add_user(args.users, args.user, sec.read_password(args.password_file), role)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
        return 0
    plant, ctl = sec.make_certificates(args.cert_dir)
    print(f"plant: {plant.cert} {plant.key}\ncontroller: {ctl.cert} {ctl.key}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
