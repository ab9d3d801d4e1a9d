"""The live view: one read-only page of the running line, served beside the plant.

:func:`start` serves, on 127.0.0.1 and in the plant's own event loop (aiohttp), a
page (``live/index.html``) that polls :func:`live_data` twice a second and draws the
executed, commanded and shadow box belt speeds of the last :data:`WINDOW_STEPS`
control steps (uPlot 1.6.32, MIT, shipped as package data beside it: nothing is
fetched from elsewhere), who is in command, and Table I's counters. Only GET is
routed; nothing on the page changes the plant.
"""

from __future__ import annotations

import dataclasses
import math
from importlib import resources

from aiohttp import web

HOST = "127.0.0.1"
WINDOW_STEPS = 600  # the last 10 minutes at dk = 1 s
POLL_MS = 500  # the page asks twice a second
_FILES = {
    "/": ("index.html", "text/html"),
    "/uPlot.iife.min.js": ("uPlot.iife.min.js", "application/javascript"),
    "/uPlot.min.css": ("uPlot.min.css", "text/css"),
}
_STATES = {4: "Idle", 6: "Execute", 17: "Complete"}


def _num(x: float | None) -> float | None:
    """A speed for JSON: None for a missing or non-finite value."""
    return None if x is None or not math.isfinite(x) else round(float(x), 6)


def live_data(plant, window: int = WINDOW_STEPS) -> dict:
    """What the page shows now: the speeds of the last ``window`` steps and the counters.

    Args:
        plant: a :class:`~packline.deploy.plant.Plant` (serving or done).
        window: how many of the latest control steps to send.

    Returns:
        ``{"trace", "step", "steps_total", "state", "in_command", "commanded_by",
        "control_owner", "counters", "series"}``; ``series`` holds lists ``t`` (s),
        ``executed``, ``commanded`` and ``shadow`` (m/s, None where there is none).
    """
    records = plant.records[-window:]
    server = plant.server
    summary = plant.line.view.get("summary", {}) if plant.line.view else {}
    c = plant.final_counts if plant.final_counts is not None else plant._counts
    dk = float(plant.line.params.cfg.control_s) if plant.line.params is not None else 1.0
    last = records[-1] if records else None

    def count(key: str) -> int:
        return int(summary[key]) if key in summary else 0

    state = 17 if plant.results and len(plant.results) == len(plant.traces) else None
    return {
        "trace": plant.trace_name,
        "step": plant.current_step,
        "steps_total": int(plant.line.steps),
        "state": _STATES.get(state or (6 if plant.started else 4)),
        "in_command": "" if last is None else last.source.value,
        "commanded_by": "" if last is None else last.by,
        "control_owner": "" if server is None else server.owner,
        "counters": {
            "boxes_out": count("boxes_out"),
            "partial_boxes": count("lost_partial_boxes"),
            "empty_boxes": count("lost_empty_boxes"),
            "products_lost": count("products_lost"),
            "policy_steps": c["policy"],
            "fallback_steps": c["fallback"],
            "shadow_steps": c["shadow"],
            "rejected_commands": c["rejected"],
            "refused_requests": 0 if server is None else server.refusals.total,
        },
        "series": {
            "t": [r.step * dk for r in records],
            "executed": [_num(r.executed) for r in records],
            "commanded": [_num(r.command) for r in records],
            "shadow": [_num(r.shadow) for r in records],
        },
    }


@dataclasses.dataclass
class LiveView:
    """A running live view: its address and how to stop it."""

    runner: web.AppRunner
    port: int

    @property
    def url(self) -> str:
        return f"http://{HOST}:{self.port}/"

    async def stop(self) -> None:
        await self.runner.cleanup()


def _app(plant) -> web.Application:
    folder = resources.files("packline.deploy") / "live"

    async def static(request: web.Request) -> web.Response:
        name, kind = _FILES[request.path]
        body = (folder / name).read_bytes()
        return web.Response(body=body, content_type=kind, headers={"Cache-Control": "no-store"})

    async def data(request: web.Request) -> web.Response:
        return web.json_response(live_data(plant), headers={"Cache-Control": "no-store"})

    app = web.Application()
    for path in _FILES:
        app.router.add_get(path, static)
    app.router.add_get("/data.json", data)
    return app


async def start(plant, port: int) -> LiveView:
    """Serve the live view of ``plant`` on 127.0.0.1:``port`` (0: a free port).

    Runs in the calling event loop (the plant's); returns once it listens.
    """
    runner = web.AppRunner(_app(plant), access_log=None)
    await runner.setup()
    site = web.TCPSite(runner, HOST, port)
    await site.start()
    bound = site._server.sockets[0].getsockname()[1] if port == 0 else port
    return LiveView(runner, bound)
