"""The paper's Fig. 4 for any set of controllers, and a policy's response to its features.

Usage:
    python -m eval.plots TRACE --controller A [B ...] [--out PNG] [--seed N] [--warmup S]
        [--dt S] [--seconds S] [--no-progress]

TRACE is a CSV trace or the name of a packaged one (``scenario_3``, ``stoppage_2``).
Every controller (an ``eval.run --controller`` spec) replays the trace through
``eval.replay.evaluate``, so the Table I numbers in the legend are ``eval.run``'s for
the same options. The figure (default ``plots/<trace>.png``): inflow per lane
(products/min, moving window) on top, the box belt speed of every controller in
the middle, cumulative lost products and lost boxes below, each loss marked at
the second it happened. The legend lines are printed as well.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from collections.abc import Sequence
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from eval import controller_specs as ec
from eval.cli import add_machine_arg
from eval.replay import (
    DEFAULT_OPTIONS,
    ReplayOptions,
    controller_overrides,
    evaluate,
    head,
    replay_setup,
    trace_params,
)
from packline import env, episode, trace_scenario
from packline import metrics as mt
from packline import traces as tr
from packline.config import EnvConfig
from packline.machine import load_machine
from train.policy import load_policy

# The ten entries of one observation frame (packline/observation.py), in order.
FEATURES = (
    "v_B current",
    "v_B previous",
    "inflow lane 0",
    "inflow lane 1",
    "empty box to checkout",
    "1st product to checkout",
    "2nd product to checkout",
    "empty box present",
    "1st product present",
    "2nd product present",
)
FLAGS = frozenset(range(7, 10))  # presence flags: 0 or 1, the others in [-1, 1]
# The frame's last entry on a line with ``obs_imbalance`` (the shipped policy's since
# 2026-12-25): the box slots' balance over one box's slots, not mapped; swept over
# BALANCE_BOXES (the steady line's balance is about 54 products, 4.5 boxes).
BALANCE = "slot balance [boxes]"
BALANCE_BOXES = (2.5, 6.5)


def feature_labels(params) -> tuple[str, ...]:
    """The names of one frame's features on a line of the reference's layout."""
    return FEATURES + ((BALANCE,) if params.cfg.obs_imbalance else ())


# (log key, label, marker, line style) of the loss panels.
_LOSSES = (
    ("lost", "lost products", "x", "-"),
    ("partial", "partly filled boxes", "o", "-"),
    ("empty", "empty boxes", "s", "--"),
)


@dataclasses.dataclass(frozen=True)
class Replay:
    """One controller's replay of one trace.

    Attributes:
        label: the controller's name (``eval.controller_specs.ControllerSpec.name``).
        row: ``eval.run``'s Table I row (metrics and constraint checks).
        log: the per-second log, ``eval.replay.LOG_KEYS`` -> float [n_steps].
    """

    label: str
    row: dict
    log: dict


def resolve_trace(trace: str, machine: str = "reference") -> Path:
    """A trace file, or the packaged trace of that name (any suite of ``machine``, a
    shipped machine's name).

    Raises:
        ValueError: neither a file nor a packaged trace's name.
    """
    path = Path(trace)
    if path.is_file():
        return path
    for suite in tr.SUITES:
        for packaged in tr.suite_trace_paths(suite, machine):
            if packaged.stem == trace:
                return packaged
    names = ", ".join(p.stem for s in tr.SUITES for p in tr.suite_trace_paths(s, machine)[:1])
    raise ValueError(f"trace {trace!r} is neither a file nor a packaged trace (e.g. {names})")


def replay_traces(
    controller: str, traces: Sequence[tr.Trace], opts: ReplayOptions = DEFAULT_OPTIONS
) -> list[Replay]:
    """Replay traces with one controller through :func:`eval.replay.evaluate`.

    One compiled runner serves all ``traces``; the rows are ``eval.run``'s for the
    same options (``opts.repeats`` 0: no timing beyond the one run after compiling).

    Raises:
        ValueError: a bad controller spec, or a trace the tick cannot represent.
    """
    ev = evaluate(ec.parse(controller, opts.machine), traces, opts)
    return [Replay(row["controller"], row, log) for row, log in zip(ev.rows, ev.logs)]


def run_controllers(
    trace: tr.Trace, controllers: Sequence[str], opts: ReplayOptions = DEFAULT_OPTIONS
) -> list[Replay]:
    """Replay one trace with each controller in turn (progress bar over controllers)."""
    bar = tqdm(controllers, desc="controllers", disable=not opts.progress, file=sys.stderr)
    out = []
    quiet = dataclasses.replace(opts, progress=False)
    for spec in bar:
        bar.set_postfix_str(spec)
        out.extend(replay_traces(spec, [trace], quiet))
    return out


def loss_events(log: dict) -> list[tuple[int, str, int]]:
    """Every loss of a per-second log, in time order.

    Returns:
        (t, kind, count): the second t that ends the control step in which
        ``count`` losses of ``kind`` (``lost``, ``partial`` or ``empty``) happened.
    """
    events = []
    for key, _, _, _ in _LOSSES:
        steps = np.diff(np.asarray(log[key]), prepend=0.0)
        events += [(int(k) + 1, key, int(round(steps[k]))) for k in np.flatnonzero(steps > 0)]
    return sorted(events)


def legend_label(row: dict) -> str:
    """A controller's Table I numbers on one line (the figure's legend)."""
    perf = row.get("performance_pct")
    perf_text = "n/a" if perf is None or math.isnan(perf) else f"{perf:.2f} %"
    return (
        f"{row['controller']}: performance {perf_text}, lost {row['products_lost']}, "
        f"empty {row['lost_empty_boxes']}, partly filled {row['lost_partial_boxes']}, "
        f"mean|a_B| {1000.0 * row['mean_abs_accel']:.2f}e-3 m/s^2"
    )


def moving_rate(counts: np.ndarray, window: int) -> np.ndarray:
    """Products per minute over a centred ``window``-second window, float [n].

    Near the ends the window is cut to the seconds the log holds.
    """
    counts = np.asarray(counts, np.float64)
    kernel = np.ones(window)
    seconds = np.convolve(np.ones_like(counts), kernel, "same")
    return np.convolve(counts, kernel, "same") * 60.0 / seconds


def _loss_panel(ax, t, log, keys, color):
    for key, _, marker, style in _LOSSES:
        if key in keys:
            y = np.asarray(log[key])
            ax.step(t, y, where="post", color=color, ls=style, lw=1)
            hit = np.flatnonzero(np.diff(y, prepend=0.0) > 0)
            ax.plot(t[hit], y[hit], marker, color=color, ls="none", ms=6, mfc="none")


def _loss_legend(ax, keys):
    """Marker legend of a loss panel (the colours are the speed panel's)."""
    from matplotlib.lines import Line2D

    proxies = [
        Line2D(
            [],
            [],
            color="0.3",
            ls=style,
            marker=marker,
            mfc="none",
            label=f"{what} (a marker per second with a loss)",
        )
        for key, what, marker, style in _LOSSES
        if key in keys
    ]
    ax.legend(handles=proxies, loc="upper left", fontsize=7, framealpha=0.9)


def _draw(axes, t, replays, window, shade):
    from matplotlib.ticker import MaxNLocator

    ax0, ax1, ax2, ax3 = axes
    first = replays[0].log
    lanes = sum(1 for k in first if k.startswith("inflow"))
    for lane in range(lanes):
        grey = f"{0.2 + 0.5 * lane / max(lanes - 1, 1):.2f}"
        ax0.plot(t, moving_rate(first[f"inflow{lane}"], window), color=grey, label=f"lane {lane}")
    for i, rep in enumerate(replays):
        ax1.plot(t, rep.log["speed"], color=f"C{i}", lw=1, label=rep.label)
        _loss_panel(ax2, t, rep.log, ("lost",), f"C{i}")
        _loss_panel(ax3, t, rep.log, ("partial", "empty"), f"C{i}")
    for ax in axes:
        for t0, t1 in shade:
            ax.axvspan(t0, t1, color="0.85", lw=0)
    ax0.set_ylabel(f"inflow [1/min]\n({window} s window)")
    ax1.set_ylabel("v_B [m/s]")
    ax2.set_ylabel("lost products\n(cumulative)")
    ax3.set_ylabel("lost boxes\n(cumulative)")
    ax3.set_xlabel("t [s]")
    lo, hi = ax1.get_ylim()
    ax1.set_ylim(lo, hi + 0.12 * len(replays) * (hi - lo))  # room for the legend
    for ax in (ax2, ax3):
        ax.set_ylim(-0.05 * max(1.5, ax.get_ylim()[1]), 1.1 * max(1.5, ax.get_ylim()[1]))
        ax.yaxis.set_major_locator(MaxNLocator(integer=True))
    ax0.legend(loc="lower right", fontsize=8)
    ax1.legend(loc="upper left", fontsize=8, framealpha=0.9)
    _loss_legend(ax2, ("lost",))
    _loss_legend(ax3, ("partial", "empty"))


def figure(
    title: str,
    replays: Sequence[Replay],
    path: str | Path,
    window: int = 10,
    shade: Sequence[tuple[float, float]] = (),
    xlim: tuple[float, float] | None = None,
) -> Path:
    """Inflow, box belt speeds and losses of several controllers on one trace (PNG).

    Args:
        title: the figure's title (the trace's name).
        replays: the controllers' replays of one trace; a replay whose row is
            empty is labelled by its name alone, otherwise by its Table I numbers.
        path: PNG file to write (folders are made).
        window: seconds of the inflow's moving window.
        shade: (start, end) seconds to shade in every panel (a stoppage).
        xlim: the seconds to show (default: the whole replay).

    Returns:
        ``path``.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not replays:
        raise ValueError("no replay to plot")
    labelled = [dataclasses.replace(r, label=legend_label(r.row)) if r.row else r for r in replays]
    t = np.arange(1, len(replays[0].log["speed"]) + 1, dtype=np.float64)
    fig, axes = plt.subplots(
        4, 1, figsize=(12, 9.5), sharex=True, gridspec_kw=dict(height_ratios=[2, 3, 2, 1.5])
    )
    _draw(axes, t, labelled, window, shade)
    axes[0].set_title(title)
    axes[-1].set_xlim(*(xlim or (0, t[-1])))
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def speed_plot(name: str, logs: dict[str, dict], path: Path, window: int = 10) -> Path:
    """The figure for per-second logs alone (what ``eval.run --plot`` writes).

    Args:
        name: scenario name (title).
        logs: controller label -> per-second log (``eval.replay.LOG_KEYS``).
        path: PNG file to write.
        window: seconds of the inflow moving window.
    """
    return figure(name, [Replay(label, {}, log) for label, log in logs.items()], path, window)


@dataclasses.dataclass(frozen=True)
class Response:
    """A policy's commanded speed with one feature of a recorded observation swept.

    Attributes:
        values: float [F, V] the swept values of each of the F features (10; 11 with
            the slot balance): the presence flags over [0, 1], the slot balance over
            ``BALANCE_BOXES``, the others over [-1, 1].
        newest: float [I, F, V] speed [m/s] with the feature of the newest frame set.
        every: float [I, F, V] speed with the feature of every frame of the history set.
        recorded: float [I, F] each feature's value in the newest recorded frame.
        chosen: float [I] the speed the policy commanded for the recorded observation.
        prior: float [I, F, V] the policy's prior for the newest-frame sweep
            (``packline.env.feed_forward_action`` over its ``prior_frames``, with its
            feedback on the slot balance where it has one; the prior an ``ff_prior``
            policy acts around): flat but for the inflow features and the balance.
    """

    values: np.ndarray
    newest: np.ndarray
    every: np.ndarray
    recorded: np.ndarray
    chosen: np.ndarray
    prior: np.ndarray


def record_observations(
    policy_path: str | Path, trace: tr.Trace, opts: ReplayOptions = DEFAULT_OPTIONS
):
    """The observation the policy acted on at every control step of a trace's replay.

    The line is set up as :func:`eval.replay.evaluate` sets it up for
    ``rl:POLICY_PATH`` (the policy's training options), so the states are its replay's.

    Returns:
        (obs, params, products_lost): float32 [n_steps, D] the observation at
        instant k (before the step's action; D = history x 10, followed by the
        line's state for an ``actor_state`` policy), the env params, and the
        products the replay lost (``eval.run``'s ``products_lost``).
    """
    spec = ec.parse(f"rl:{policy_path}")
    cfg, over, capacity = replay_setup(
        [trace], controller_overrides(spec, opts), opts.dt, opts.warmup_s
    )
    params = trace_params(trace, cfg, capacity, **over)
    n = trace_scenario.replay_steps(trace.times_s, cfg)
    act = spec.make(params)
    extra = load_policy(str(policy_path)).actor_state  # reads the line's state after obs

    def seen(state):
        obs = env.observe(state, params)
        return jnp.concatenate([obs, env.actor_extra(state, params)]) if extra else obs

    @jax.jit
    def run(params, key):
        def fold(rows, s: episode.Step):
            return rows.at[s.k].set(seen(s.before))

        first = env.reset(key, params)
        rows = jnp.zeros((n, seen(first).shape[0]), jnp.float32)
        state, rows = episode.fold_steps(env.step, first, params, act, n, fold, rows)
        return rows, mt.summary(state.counters)["products_lost"]

    obs, lost = run(params, jax.random.PRNGKey(opts.seed))
    return np.asarray(obs), params, int(lost)


def sweep_values(points: int = 41, balance: bool = False) -> np.ndarray:
    """The values each feature is swept over, float [F, points] (F = 10, 11 with the
    slot balance, swept over ``BALANCE_BOXES``)."""
    full, flag = np.linspace(-1.0, 1.0, points), np.linspace(0.0, 1.0, points)
    rows = [flag if f in FLAGS else full for f in range(len(FEATURES))]
    return np.stack(rows + ([np.linspace(*BALANCE_BOXES, points)] if balance else []))


def _sweep(policy, obs, values, params):
    """Speeds [3, I, F, V] (newest frame set, every frame set, the newest's feed-forward)
    and [I] (as recorded)."""
    n_obs, nf, h = obs.shape[0], params.cfg.n_features, params.cfg.history
    points = values.shape[1]
    base = jnp.broadcast_to(obs[:, None, None, :], (n_obs, nf, points, obs.shape[1]))
    frames = base[..., : h * nf].reshape(n_obs, nf, points, h, nf)
    feature = jnp.arange(nf)[None, :, None, None, None] == jnp.arange(nf)
    newest = (jnp.arange(h) == h - 1)[:, None]
    value = values[None, :, :, None, None]

    def swept(mask):
        x = jnp.where(mask, value, frames).reshape(n_obs, nf, points, h * nf)
        return jnp.concatenate([x, base[..., h * nf :]], axis=-1)

    def speed(action):
        return env.speed_of_action(action, params)

    one, every = swept(feature & newest), swept(feature)
    ff = env.feed_forward_action(
        one, params, policy.prior_frames, policy.prior_kp, policy.prior_ref
    )
    prior = speed(ff)
    out = jnp.stack([speed(policy.act(one, params)), speed(policy.act(every, params)), prior])
    return out, speed(policy.act(obs, params))


def feature_response(policy, obs: np.ndarray, params, points: int = 41) -> Response:
    """Sweep each feature of recorded observations and read the policy's command.

    Args:
        policy: a ``train.policy.Policy``.
        obs: float32 [I, D] recorded observations (``record_observations``).
        params: the env params they were recorded with.
        points: values per sweep.

    Returns:
        The :class:`Response` of the I observations.

    Raises:
        ValueError: a frame of another layout than the reference's (ten features, and
            the slot balance where the line has it).
    """
    names = feature_labels(params)
    if params.cfg.n_features != len(names):
        raise ValueError(
            f"feature_response sweeps the reference's frame of {len(names)} features; "
            f"this line's frame has {params.cfg.n_features}"
        )
    obs = np.asarray(obs, np.float32)
    values = sweep_values(points, params.cfg.obs_imbalance)
    h, nf = params.cfg.history, len(names)
    swept, chosen = jax.jit(_sweep)(policy, obs, values.astype(np.float32), params)
    swept = np.asarray(swept)
    recorded = obs[:, (h - 1) * nf : h * nf]
    return Response(values, swept[0], swept[1], recorded, np.asarray(chosen), swept[2])


def response_plot(resp: Response, instants: Sequence[int], path: str | Path) -> Path:
    """One panel per feature: the commanded speed against the swept feature (PNG).

    Solid: the newest frame's feature set; dashed: every frame's; dotted: the
    feed-forward of the counted inflow for the newest frame's (where it is not
    flat). A dot marks the recorded observation (its value and the speed chosen).

    Args:
        resp: the sweep (``feature_response``) of observations at ``instants``.
        instants: the control instant [s] of each observation (legend).
        path: PNG file to write.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nf = resp.values.shape[0]
    names = FEATURES + (BALANCE,) * (nf - len(FEATURES))
    cols = -(-nf // 2)
    fig, axes = plt.subplots(2, cols, figsize=(3.2 * cols, 6.5), sharey=True)
    for ax in axes.flat[nf:]:
        ax.set_visible(False)
    for f, ax in enumerate(axes.flat[:nf]):
        for i, k in enumerate(instants):
            color = f"C{i}"
            ax.plot(resp.values[f], resp.newest[i, f], color=color, lw=1.2, label=f"t = {k} s")
            ax.plot(resp.values[f], resp.every[i, f], color=color, lw=1, ls="--")
            ax.plot(resp.recorded[i, f], resp.chosen[i], "o", color=color, ms=5)
            if np.ptp(resp.prior[i, f]) > 1e-6:  # the feed-forward reads this feature
                ax.plot(resp.values[f], resp.prior[i, f], color=color, lw=0.8, ls=":")
        ax.set_title(f"{f}: {names[f]}", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes[:, 0]:
        ax.set_ylabel("commanded v_B [m/s]")
    axes[0, 0].legend(fontsize=7, loc="best")
    fig.suptitle(
        "commanded speed, one feature swept: solid = newest frame, dashed = every frame, "
        "dotted = the policy's prior (feed-forward of the newest frame's inflow)"
    )
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m eval.plots", description=__doc__.split("\n")[0])
    p.add_argument("trace", help="CSV trace, or a packaged trace's name (scenario_3, stoppage_1)")
    p.add_argument(
        "--controller", nargs="+", required=True, metavar="SPEC", help="eval.run controllers"
    )
    p.add_argument("--out", help="PNG to write (default plots/<trace>.png)")
    p.add_argument("--seed", type=int, default=0, help="PRNG seed (jitter, warm-up)")
    p.add_argument(
        "--warmup", type=float, default=EnvConfig.warmup_s, help="steady warm-up before t = 0 [s]"
    )
    p.add_argument("--dt", type=float, default=0.05, help="simulation tick [s] (default 0.05)")
    p.add_argument("--seconds", type=float, help="replay only the trace's first SECONDS")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    add_machine_arg(p)
    return p


def _replays(args) -> tuple[tr.Trace, list[Replay]]:
    """Check every input, then replay; ValueError on bad input."""
    for spec in args.controller:
        ec.parse(spec, args.machine)
    m = load_machine(args.machine)
    trace = tr.load_trace(resolve_trace(args.trace, m.name), m.n_lanes)
    if args.seconds is not None:
        if not args.seconds > 0:
            raise ValueError(f"--seconds must be positive, got {args.seconds:g}")
        trace = head(trace, args.seconds)
    opts = ReplayOptions(
        dt=args.dt,
        seed=args.seed,
        warmup_s=args.warmup,
        progress=not args.no_progress,
        machine=args.machine,
    )
    return trace, run_controllers(trace, args.controller, opts)


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    try:
        trace, replays = _replays(args)
    except ValueError as err:  # a bad spec, trace or span (TraceError is a ValueError)
        print(f"error: {err}", file=sys.stderr)
        return 2
    name = trace.name
    title = f"{name}  (seed {args.seed}, warm-up {args.warmup:g} s, dt {args.dt:g} s)"
    if args.seconds is not None:
        title = f"{name}, first {args.seconds:g} s" + title[len(name) :]
    out = Path(args.out) if args.out else Path("plots") / f"{name}.png"
    figure(title, replays, out)
    for rep in replays:
        print(legend_label(rep.row))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
