"""Virtual commissioning: the policy's controller against the plant, two processes, OPC UA.

Usage:
    python -m eval.commission [--machine NAME_OR_FILE] [--policy P]
        [--suite validation | --trace FILE ...] [--deadline S|none]
        [--fallback counterff|baseline] [--shadow] [--log DIR]
        [--json OUT] [--against RUN.json] [--timeout S] [--live-port PORT] [--no-checks]

For the traces it starts ``python -m packline.deploy plant`` (lockstep, a secured
endpoint, fresh certificates and a random password in a temporary folder) and
``python -m packline.deploy controller`` with the policy (by default the one shipped
for ``--machine``: ``ppo_default.msgpack`` on the reference, ``ppo_NAME.msgpack`` on
another shipped machine), waits for the plant to
replay every trace, and prints Table I of the run (``eval.run``'s format) and, per
trace, who commanded how many steps, the rejected commands and refused requests,
the round trip and the conservation of products. ``--against`` compares with an
``eval.run --json`` of the same traces: boxes equal and lost products within 1.

Before its controller starts, it checks who may command the plant (:func:`checks`,
unless ``--no-checks``): an anonymous call and an observer's control request are
refused, one operator takes control, a second is refused while it holds it (its
request and its command: BadLocked), the first releases it, and every refusal is
counted in ``Admin/RefusedRequests``. ``--live-port`` serves the plant's live view.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import secrets
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from eval import tables
from eval.cli import add_machine_arg
from packline.deploy import address_space as asp
from packline.deploy import local
from packline.deploy import security as sec


def plant_argv(args, endpoint: str, creds: local.Credentials, log: Path) -> list[str]:
    """The plant's command line for ``args``."""
    argv = [sys.executable, "-m", "packline.deploy", "plant", "--endpoint", endpoint,
            "--users", str(creds.users), "--cert-dir", str(creds.cert_dir), "--log", str(log),
            "--deadline", args.deadline, "--fallback", args.fallback,
            "--machine", args.machine]  # fmt: skip
    if args.live_port is not None:
        argv += ["--live-port", str(args.live_port)]
    argv += plant_frame_flags(args.training)
    return argv + (["--trace", *args.trace] if args.trace else ["--suite", args.suite])


def plant_frame_flags(training: dict) -> list[str]:
    """The plant's flags that make its observation the policy's (``PolicyRuntime.training``):
    the delays, the history, the matching, the inflow source and the slot balance."""
    flags = ["--gamma", str(training["gamma_s"]), "--delta", str(training["delta_s"]),
             "--history", str(training["history"]),
             "--inflow-source", training["inflow_source"]]  # fmt: skip
    if not training["obs_matching"]:
        flags.append("--no-obs-matching")
    if training.get("obs_imbalance", False):
        flags.append("--obs-imbalance")
    return flags


# Who the checks connect as: (name, role); each gets its own random password.
CHECK_USERS = (("standby", "operator"), ("watcher", "observer"))


def add_check_users(creds: local.Credentials) -> dict[str, str]:
    """A second operator and an observer in the users file; name -> password (kept here)."""
    passwords = {}
    for name, role in CHECK_USERS:
        passwords[name] = secrets.token_urlsafe(24)
        sec.add_user(creds.users, name, passwords[name], role)
    return passwords


async def _session(endpoint: str, creds: local.Credentials, user=None, password=None):
    """An asyncua client (secured with the controller's certificate when ``user`` is given)."""
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256

    c = Client(endpoint, timeout=10)
    c.application_uri = sec.APP_URI_CONTROLLER
    if user is not None:
        ctl = creds.cert_dir / "controller"
        await c.set_security(SecurityPolicyBasic256Sha256, f"{ctl}.der", f"{ctl}.pem",
                             mode=ua.MessageSecurityMode.SignAndEncrypt)  # fmt: skip
        c.set_user(user)
        c.set_password(password)
    await c.connect()
    return c


async def _outcome(coro) -> str:
    """``Good`` or the Bad status's name a call ended with."""
    from asyncua import ua

    try:
        await coro
    except ua.UaStatusCodeError as err:
        return type(err).__name__
    return "Good"


async def checks(endpoint: str, creds: local.Credentials, passwords: dict[str, str],
                 wait_s: float = 120.0) -> list[tuple[str, str, str]]:  # fmt: skip
    """Who may command the plant, tried on the running plant: (check, expected, got) rows.

    Waits up to ``wait_s`` for the plant to listen. Leaves nobody in control.
    """
    from asyncua import ua

    end = time.monotonic() + wait_s
    while True:
        try:
            anon = await _session(endpoint, creds)
            break
        except (TimeoutError, OSError, ua.UaError):
            if time.monotonic() > end:
                raise RuntimeError(f"no plant listening on {endpoint} within {wait_s} s") from None
            await asyncio.sleep(0.5)
    ns = await anon.get_namespace_index(asp.NAMESPACE)
    first = await _session(endpoint, creds, creds.user, creds.password)
    second = await _session(endpoint, creds, "standby", passwords["standby"])
    observer = await _session(endpoint, creds, "watcher", passwords["watcher"])
    rows = []
    try:
        node = lambda c, path: c.get_node(asp.node_id(ns, path))  # noqa: E731
        call = lambda c, name, *a: node(c, "Control").call_method(  # noqa: E731
            asp.node_id(ns, f"Control/{name}"), *a
        )
        step = ua.Variant(0, ua.VariantType.Int64), ua.Variant(0.1, ua.VariantType.Double)
        refused0 = await node(anon, "Admin/RefusedRequests").read_value()
        rows.append(("anonymous RequestControl", "BadUserAccessDenied",
                     await _outcome(call(anon, "RequestControl"))))  # fmt: skip
        rows.append(("observer RequestControl", "BadUserAccessDenied",
                     await _outcome(call(observer, "RequestControl"))))  # fmt: skip
        rows.append(("operator RequestControl", "Good",
                     await _outcome(call(first, "RequestControl"))))  # fmt: skip
        owner = await node(anon, "Status/ControlOwner").read_value()
        rows.append(("Status/ControlOwner names it", creds.user, owner.split(" ")[0]))
        rows.append(("second operator RequestControl", "BadLocked",
                     await _outcome(call(second, "RequestControl"))))  # fmt: skip
        rows.append(("second operator SetMachSpeed", "BadLocked",
                     await _outcome(call(second, "SetMachSpeed", *step))))  # fmt: skip
        rows.append(("operator ReleaseControl", "Good",
                     await _outcome(call(first, "ReleaseControl"))))  # fmt: skip
        await asyncio.sleep(0.6)  # the plant publishes its counters every 0.25 s, Idle too
        refused = await node(anon, "Admin/RefusedRequests").read_value()
        rows.append(("Admin/RefusedRequests counted them", "+4", f"+{refused - refused0}"))
    finally:
        for c in (observer, second, first, anon):
            await c.disconnect()
    return rows


def checks_table(rows: list[tuple[str, str, str]]) -> tuple[str, bool]:
    """The checks as a table, and whether every one got what it expected."""
    lines = [[c, e, g, "yes" if e == g else "x"] for c, e, g in rows]
    ok = all(e == g for _, e, g in rows)
    return "\n".join(tables.aligned(["check", "expected", "got", "ok"], lines)), ok


def run(args, folder: Path) -> tuple[list[dict], list[tuple[str, str, str]]]:
    """Run the plant, the checks and the controller; each trace's run.json row, the checks."""
    creds = local.make_credentials(folder / "credentials")
    passwords = add_check_users(creds)
    log = Path(args.log) if args.log else folder / "log"
    endpoint = f"opc.tcp://127.0.0.1:{local.free_port()}"
    extra = ["--until-complete", "--log", str(log / "controller.log")]
    if args.shadow:
        extra.append("--shadow")
    log.mkdir(parents=True, exist_ok=True)
    with open(log / "plant.err", "w") as plant_err, open(log / "controller.err", "w") as ctl_err:
        plant = subprocess.Popen(plant_argv(args, endpoint, creds, log), stdout=plant_err,
                                 stderr=subprocess.STDOUT)  # fmt: skip
        ctl = None
        try:
            rows = [] if args.no_checks else asyncio.run(checks(endpoint, creds, passwords))
            ctl = subprocess.Popen(local.controller_argv(args.policy, endpoint, creds, *extra),
                                   stdout=ctl_err, stderr=subprocess.STDOUT)  # fmt: skip
            code = plant.wait(args.timeout)
        finally:
            for proc in (plant, ctl):
                if proc is not None and proc.poll() is None:
                    proc.terminate()
            if ctl is not None:
                ctl.wait(30)
            plant.wait(30)
    if code != 0:
        raise RuntimeError(f"plant exited with {code}; see {log / 'plant.err'}")
    if ctl.returncode not in (0, -15):
        raise RuntimeError(f"controller exited with {ctl.returncode}; see {log / 'controller.err'}")
    names = _trace_names(args)
    return [json.loads((log / f"{n}.run.json").read_text()) for n in names], rows


def _trace_names(args) -> list[str]:
    from packline import traces as tr

    if args.trace:
        return [Path(t).stem for t in args.trace]
    return [p.stem for p in tr.suite_trace_paths(args.suite, args.machine_name)]


def rows_with_checks(rows: list[dict]) -> list[dict]:
    """The plant's rows with Table I's constraint checks (at the plant's a_B,max)."""
    return [{**r, **tables.constraint_checks(r, r["a_max"])} for r in rows]


def commission_table(rows: list[dict]) -> str:
    """Per trace: steps by who commanded, rejections, refusals, round trip, conservation."""
    head = ["scenario", "policy", "fallback", "shadow", "rejected", "refused",
            "rtt med ms", "rtt p99 ms", "unaccounted"]  # fmt: skip
    lines = []
    for r in rows:
        med, p99 = r["round_trip_ms_median"], r["round_trip_ms_p99"]
        lines.append([
            r["name"], r["policy_steps"], r["fallback_steps"], r["shadow_steps"],
            r["rejected_commands"], r["refused_requests"],
            "n/a" if med is None else f"{med:.2f}", "n/a" if p99 is None else f"{p99:.2f}",
            r["conservation_products"][0],
        ])  # fmt: skip
    return "\n".join(tables.aligned(head, lines))


def compare(rows: list[dict], reference: dict) -> tuple[str, bool]:
    """Per trace against an ``eval.run --json``: the same boxes entered, empty and
    partly filled boxes, boxes out within 1 and lost products within 1.

    The numpy runtime's actions differ from JAX's in the last float32 bits (3e-6 at
    most on the validation set), so a full box at the checkout's edge at the last tick
    may have left in one run and not yet in the other (scenario_1, 2026-12-25).
    """
    ref = {r["name"]: r for r in reference["scenarios"]}
    keys = ("boxes_entered", "lost_empty_boxes", "lost_partial_boxes")
    head = ["scenario", "boxes out", "ref", "empty+partial", "ref", "lost", "ref", "ok"]
    lines, all_ok = [], True
    for r in rows:
        e = ref.get(r["name"])
        if e is None:
            lines.append([r["name"], *["n/a"] * 6, "x"])
            all_ok = False
            continue
        ok = all(r[k] == e[k] for k in keys) and abs(r["boxes_out"] - e["boxes_out"]) <= 1
        ok &= abs(r["products_lost"] - e["products_lost"]) <= 1
        all_ok &= ok
        lines.append([
            r["name"], r["boxes_out"], e["boxes_out"],
            r["lost_empty_boxes"] + r["lost_partial_boxes"],
            e["lost_empty_boxes"] + e["lost_partial_boxes"],
            r["products_lost"], e["products_lost"], "yes" if ok else "x",
        ])  # fmt: skip
    return "\n".join(tables.aligned(head, lines)), all_ok


def parser() -> argparse.ArgumentParser:
    doc = __doc__.split("\n")[0]
    p = argparse.ArgumentParser(prog="python -m eval.commission", description=doc)
    add_machine_arg(p)
    p.add_argument(
        "--policy",
        help="policy file (default: the policy shipped for --machine, ppo_default.msgpack on "
        "the reference)",
    )
    p.add_argument("--trace", nargs="+", metavar="FILE", help="CSV traces (default: the suite)")
    p.add_argument("--suite", default="validation", help="packaged traces (default validation)")
    p.add_argument("--deadline", default="1", help="plant's command deadline, s, or none")
    p.add_argument("--fallback", choices=("counterff", "baseline"), default="counterff")
    p.add_argument("--shadow", action="store_true", help="the policy in shadow mode")
    p.add_argument("--log", metavar="DIR", help="keep the plant's and controller's logs here")
    p.add_argument("--json", metavar="OUT", help="write {scenarios, summary} as JSON")
    p.add_argument("--against", metavar="RUN.json", help="an eval.run --json to compare with")
    p.add_argument("--timeout", type=float, default=3600.0, help="seconds for the whole run")
    p.add_argument("--live-port", type=int, help="serve the plant's live view on this port")
    p.add_argument("--no-checks", action="store_true", help="skip the who-may-command checks")
    return p


def resolve(args) -> None:
    """Checks ``--machine`` and fills in its name, without ``--policy`` its policy, and
    the policy's env options (``args.training``: the plant serves that observation).

    Raises:
        ValueError: a bad machine file, a machine without a shipped policy, or a policy
            whose layout is not the machine's (named with the difference).
    """
    from eval.controller_specs import require_shipped_policy
    from packline.deploy.runtime import PolicyRuntime
    from packline.machine import load_machine

    m = load_machine(args.machine)
    args.machine_name = m.name
    if args.policy is None:
        args.policy = str(require_shipped_policy(m.name, "--policy"))
    runtime = PolicyRuntime.load(args.policy)
    runtime.check_layout(m.record())
    args.training = runtime.training


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        resolve(args)
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="commission-") as tmp:
        try:
            plant_rows, checked = run(args, Path(tmp))
            rows = rows_with_checks(plant_rows)
        except (RuntimeError, subprocess.TimeoutExpired) as err:
            print(f"error: {err}", file=sys.stderr)
            return 1
    summary = tables.summarise(rows)
    shadow = ", shadow" if args.shadow else ""
    on = "" if args.machine_name == "reference" else f" on machine {args.machine_name}"
    title = (f"commission {Path(args.policy).name}{on} over OPC UA (lockstep, deadline "
             f"{args.deadline} s, fallback {args.fallback}{shadow})")  # fmt: skip
    print(tables.format_table(rows, summary, title))
    print(commission_table(rows))
    total = {k: sum(r[k] for r in rows) for k in ("fallback_steps", "rejected_commands")}
    print(f"fallback steps {total['fallback_steps']}, rejected commands "
          f"{total['rejected_commands']}; wall {time.monotonic() - t0:.0f} s")  # fmt: skip
    reasons: dict[str, int] = {}
    for r in rows:
        for k, v in r.get("refused_by_reason", {}).items():
            reasons[k] = reasons.get(k, 0) + v
    print("refused requests by reason: " + (", ".join(f"{k} {v}" for k, v in
          sorted(reasons.items())) or "none"))  # fmt: skip
    ok = True
    if checked:
        text, ok = checks_table(checked)
        print(f"who may command the plant:\n{text}")
    if args.against:
        text, same = compare(rows, json.loads(Path(args.against).read_text()))
        ok &= same
        print(f"against {args.against}:\n{text}")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps({"scenarios": rows, "summary": summary}, indent=2))
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
