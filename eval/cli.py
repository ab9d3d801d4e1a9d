"""Command-line pieces the evaluation commands share (argparse only; no library code)."""

from __future__ import annotations

import argparse

from packline import traces as tr
from packline.machine import machine_names


def add_suite_arg(p: argparse.ArgumentParser) -> None:
    """``--suite``: which packaged trace set runs when no ``--trace`` is given."""
    p.add_argument(
        "--suite",
        choices=sorted(tr.SUITES),
        default="validation",
        help="packaged traces to run without --trace: "
        + "; ".join(f"{k}: {v}" for k, v in tr.SUITES.items())
        + " (default validation)",
    )


def add_machine_arg(p: argparse.ArgumentParser) -> None:
    """``--machine``: the machine file the lines are built from (a shipped name or a path)."""
    names = ", ".join(machine_names())
    p.add_argument(
        "--machine",
        default="reference",
        metavar="FILE_OR_NAME",
        help=f"machine file (TOML) or a shipped machine ({names}); --suite then names that "
        "machine's trace sets and rl its shipped policy (default reference; docs/machines.md)",
    )
