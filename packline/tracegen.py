"""Hand-built inflow traces: steady irregular inflow with an optional one-lane stoppage.

A recorded trace mixes every kind of variation; a hand-built one isolates one.
Each lane's detections are a renewal process of shifted-exponential gaps with a
given mean rate and coefficient of variation (the validation traces' gaps have
CV 0.23-0.25, and never come closer than the 0.34-s minimum headway). A
stoppage holds one lane's detections for `stop_s` seconds from `stop_at_s`;
the held products then follow faster than usual (by `catchup`, or at the
minimum headway) until the lane has caught up with its undisturbed stream (the
spec's "catch-up surge"), so a stoppage
moves products in time and never drops one. For one seed, the traces of every
stoppage length share the same undisturbed streams.

Times are whole milliseconds (the CSV's resolution), so the headway holds
exactly in the written file.

    python -m packline.tracegen --out traces/stoppage --stop-s 0,3,5,8 --seeds 5

writes ``traces/stoppage/stop_8s/stop8s_seed0.csv`` and so on, ready for
``python -m eval.run --trace ...`` or ``python -m eval.sweeps --trace ...``.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
from pathlib import Path

import numpy as np

from packline import traces as tr
from packline.config import PRODUCT_HEADWAY_S


@dataclasses.dataclass(frozen=True)
class TraceSpec:
    """What a hand-built trace holds.

    Attributes:
        rate_per_min: mean detections per minute of each lane.
        cv: coefficient of variation of a lane's gaps (0: a regular stream).
        duration_s: detections are drawn in [0, duration_s) (a catch-up surge
            may run past it).
        headway_s: minimum gap between two detections of one lane.
        stop_lane: the lane that stops (0 or 1).
        stop_at_s: when the stoppage starts.
        stop_s: how long the lane detects nothing (0: no stoppage, and
            `stop_at_s` is not used).
        catchup: the held products' rate against the undisturbed one until the
            lane has caught up (their gaps divided by it, never under the
            headway); 0 sends them at the headway, as the training scenarios'
            generator does. The default 1.15 is what the validation traces show:
            8-10 products more than usual in the 30 s after a 5.4-8.4 s stoppage.
    """

    rate_per_min: float = 127.5
    cv: float = 0.24
    duration_s: float = 420.0
    headway_s: float = PRODUCT_HEADWAY_S
    stop_lane: int = 0
    stop_at_s: float = 240.0
    stop_s: float = 0.0
    catchup: float = 1.15

    def check(self) -> None:
        """Raises ValueError, naming the field, for a spec no trace can meet."""
        if not self.headway_s > 0:
            raise ValueError(f"headway_s must be > 0, got {self.headway_s}")
        max_rate = 60.0 / self.headway_s
        if not 0 < self.rate_per_min < max_rate:
            raise ValueError(
                f"rate_per_min must be in (0, {max_rate:.1f}) for a {self.headway_s} s "
                f"headway, got {self.rate_per_min}"
            )
        mean_gap = 60.0 / self.rate_per_min
        max_cv = (mean_gap - self.headway_s) / mean_gap
        if not 0 <= self.cv <= max_cv:
            raise ValueError(
                f"cv must be in [0, {max_cv:.3f}] at {self.rate_per_min}/min with a "
                f"{self.headway_s} s headway (shifted-exponential gaps), got {self.cv}"
            )
        if not self.duration_s > 0:
            raise ValueError(f"duration_s must be > 0, got {self.duration_s}")
        if self.stop_lane not in (0, 1):
            raise ValueError(f"stop_lane must be 0 or 1, got {self.stop_lane}")
        if not (self.catchup == 0 or self.catchup > 1):
            raise ValueError(f"catchup must be 0 (at the headway) or > 1, got {self.catchup}")
        inside = 0 <= self.stop_at_s <= self.duration_s - self.stop_s
        if not self.stop_s >= 0 or (self.stop_s > 0 and not inside):  # NaN is refused too
            raise ValueError(
                f"the stoppage [{self.stop_at_s}, {self.stop_at_s + self.stop_s}) s must lie "
                f"inside the trace [0, {self.duration_s}) s"
            )


def _lane_ms(rng: np.random.Generator, spec: TraceSpec) -> np.ndarray:
    """One lane's undisturbed detection times, int64 [N] milliseconds."""
    mean_ms = 60_000.0 / spec.rate_per_min
    shift_ms = mean_ms * (1.0 - spec.cv)
    n = int(math.ceil(spec.duration_s * 1000.0 / shift_ms)) + 1
    gaps = np.rint(shift_ms + rng.exponential(mean_ms * spec.cv, size=n)).astype(np.int64)
    times = int(rng.integers(0, int(mean_ms))) + np.concatenate([[0], np.cumsum(gaps[:-1])])
    return times[times < int(round(spec.duration_s * 1000.0))]


def _stop_ms(times: np.ndarray, spec: TraceSpec) -> np.ndarray:
    """Holds the detections of [start, start + stop) and lets the lane catch up.

    After the stoppage the held stream's gaps are divided by `spec.catchup`
    (never under the headway; at the headway for 0) until it is back on its
    undisturbed times.
    """
    ms = lambda s: int(round(s * 1000.0))  # noqa: E731
    start, end, headway = ms(spec.stop_at_s), ms(spec.stop_at_s + spec.stop_s), ms(spec.headway_s)
    out = times.copy()
    first = int(np.searchsorted(times, start))
    prev = None
    for i in range(first, len(out)):
        t = max(int(times[i]), end)
        if prev is not None:
            gap = int(times[i] - times[i - 1])
            step = headway if spec.catchup == 0 else max(headway, int(gap / spec.catchup))
            t = max(t, prev + step)
        if t == times[i]:
            break  # caught up: every later gap is the undisturbed one
        out[i] = prev = t
    return out


def make_trace(seed: int, spec: TraceSpec = TraceSpec(), name: str | None = None) -> tr.Trace:
    """A hand-built trace.

    Args:
        seed: draws both lanes' streams (lane 0 and 1 from independent child seeds).
        spec: rates, irregularity and stoppage.
        name: the trace's name (default ``stop{S}s_seed{seed}``).

    Returns:
        A `Trace` sorted by time, times whole milliseconds.

    Raises:
        ValueError: for a spec no trace can meet (see `TraceSpec.check`).
    """
    spec.check()
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(seed).spawn(2)]
    lanes_ms = [_lane_ms(rng, spec) for rng in rngs]
    if spec.stop_s > 0:
        lanes_ms[spec.stop_lane] = _stop_ms(lanes_ms[spec.stop_lane], spec)
    times = np.concatenate(lanes_ms)
    lanes = np.concatenate([np.full(len(t), k, dtype=np.int32) for k, t in enumerate(lanes_ms)])
    order = np.lexsort((lanes, times))
    name = name or f"stop{spec.stop_s:g}s_seed{seed}"
    return tr.Trace(name=name, path="", times_s=times[order] / 1000.0, lanes=lanes[order])


def write_trace(trace: tr.Trace, path: str | Path) -> Path:
    """Writes `trace` as a ``time_s,lane`` CSV (millisecond resolution)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    rows = "".join(f"{t:.3f},{int(lane)}\n" for t, lane in zip(trace.times_s, trace.lanes))
    path.write_text("time_s,lane\n" + rows)
    return path


# The validation set's trace lengths [s]: an unseen set of its size.
VALIDATION_DURATIONS_S = (600.0, 660.0, 540.0, 720.0, 630.0, 600.0, 780.0)


# The stop kind of the generator (``--kind stoppages``): stops in every trace (one lane
# or all, 2-20 s, caught up at 1.2 x the lane's rate, as the reference's stop set), the
# event times spread over each trace rather than an 1800-s episode, and the last trace a
# start-up from an empty line.
STOP_KIND = dict(stop_prob=0.25, stop_max_s=20.0, both_stop_prob=0.25, surge_lo=1.2, surge_hi=1.2)
KINDS = ("validation", "stoppages")


def generator_traces(
    durations_s: tuple[float, ...],
    seed: int,
    name: str = "generated",
    kind: str = "validation",
    **overrides,
) -> list[tr.Trace]:
    """Scenarios of the randomised training generator, as traces.

    The generator with its drift, dips, oscillations, steps and gaps (and, with
    ``stop_prob`` and the other scenario options, its stops): traces of the
    validation kind that nobody trained on when ``seed`` is not a training seed.
    ``kind="stoppages"`` adds :data:`STOP_KIND`'s stops (their times spread over
    each trace's own length) and makes the last trace a start-up.

    Args:
        durations_s: one trace per length [s].
        seed: PRNG seed; trace i uses the i-th key split from it.
        name: traces are named ``{name}_{i}`` from 1.
        kind: ``validation`` or ``stoppages``.
        **overrides: machine parameters, as ``packline.env.make_params``
            (``machine="tray"`` for another machine's lanes and rates).

    Returns:
        One trace per duration (detections on the generator's tick, no file).
    """
    import jax

    from packline import env
    from packline import scenarios as sc

    if not durations_s or min(durations_s) <= 0:
        raise ValueError(f"durations must be positive seconds, got {list(durations_s)}")
    if kind not in KINDS:
        raise ValueError(f"kind must be one of {KINDS}, got {kind!r}")
    keys = jax.random.split(jax.random.PRNGKey(seed), len(durations_s))
    out = []
    for i, (key, seconds) in enumerate(zip(keys, durations_s)):
        over = dict(overrides)
        if kind == "stoppages":
            startup = 1.0 if i == len(durations_s) - 1 else 0.0
            over = {**STOP_KIND, "episode_s": seconds, "startup_prob": startup, **over}
        params = env.make_params(**over)
        times, lanes = sc.sample_trace(key, params, seconds)
        out.append(tr.Trace(name=f"{name}_{i + 1}", path="", times_s=times, lanes=lanes))
    return out


def _floats(text: str) -> list[float]:
    try:
        return [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        msg = f"expected numbers separated by commas, got {text!r}"
        raise argparse.ArgumentTypeError(msg) from None


def parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m packline.tracegen", description=__doc__.split("\n")[0]
    )
    d = TraceSpec()
    p.add_argument("--out", required=True, help="folder; one sub-folder stop_{S}s per length")
    p.add_argument("--stop-s", type=_floats, default=[0.0, 3.0, 5.0, 8.0], help="stoppage lengths")
    p.add_argument("--seeds", type=int, default=5, help="traces per length (seeds 0..N-1)")
    p.add_argument("--rate", type=float, default=d.rate_per_min, help="per lane [1/min]")
    p.add_argument("--cv", type=float, default=d.cv, help="gaps' coefficient of variation")
    p.add_argument("--duration", type=float, default=d.duration_s, help="trace length [s]")
    p.add_argument("--stop-at", type=float, default=d.stop_at_s, help="stoppage start [s]")
    p.add_argument("--stop-lane", type=int, default=d.stop_lane, help="lane that stops")
    p.add_argument(
        "--generator",
        type=int,
        metavar="SEED",
        help="write the training generator's scenarios instead (one per --durations), "
        "named generated_<i>.csv: traces of the validation kind for a seed nobody trained on",
    )
    p.add_argument(
        "--durations",
        type=_floats,
        default=list(VALIDATION_DURATIONS_S),
        help="with --generator: the traces' lengths [s] (default: the validation set's)",
    )
    p.add_argument(
        "--machine",
        default="reference",
        metavar="FILE_OR_NAME",
        help="with --generator: the machine whose lanes and nominal rates the traces have "
        "(a shipped name or a machine file; default reference)",
    )
    p.add_argument(
        "--kind",
        choices=KINDS,
        default="validation",
        help="with --generator: validation (no stop) or stoppages (stops of one lane or all "
        "in every trace, 2-20 s, caught up at 1.2 x the rate; the last trace a start-up)",
    )
    p.add_argument(
        "--name",
        default="generated",
        help="with --generator: traces are NAME_1.csv, NAME_2.csv, ... (default generated)",
    )
    p.add_argument(
        "--catchup",
        type=float,
        default=d.catchup,
        help=f"rate factor of the held products after the stoppage (default {d.catchup:g}; "
        "0: at the headway)",
    )
    return p


def _write_generated(args: argparse.Namespace) -> int:
    made = generator_traces(
        tuple(args.durations), args.generator, args.name, args.kind, machine=args.machine
    )
    out = Path(args.out)
    for trace in made:
        write_trace(trace, out / f"{trace.name}.csv")
    products = sum(len(t) for t in made)
    what = f"{args.kind}-kind generator traces of machine {args.machine} (seed {args.generator})"
    print(f"{out}: {len(made)} {what}, {products} products")
    return 0


HAND_BUILT = ("stop_s", "seeds", "rate", "cv", "duration", "stop_at", "stop_lane", "catchup")


def _mixed_modes(args: argparse.Namespace) -> str | None:
    """What is wrong when flags of the two kinds of trace are mixed, or None."""
    default = parser().parse_args(["--out", "-"])
    given = [n for n in HAND_BUILT if getattr(args, n) != getattr(default, n)]
    if args.generator is not None and given:
        flags = ", ".join("--" + n.replace("_", "-") for n in given)
        return f"--generator writes the generator's scenarios; {flags} shape hand-built traces"
    if args.generator is None and args.durations != default.durations:
        return "--durations sets the lengths of --generator's traces; give --duration instead"
    for flag in ("machine", "kind", "name"):
        if args.generator is None and getattr(args, flag) != getattr(default, flag):
            return f"--{flag} shapes --generator's traces (hand-built ones are two-lane)"
    return None


def main(argv=None) -> int:
    args = parser().parse_args(argv)
    mixed = _mixed_modes(args)
    if mixed:
        print(f"error: {mixed}", file=sys.stderr)
        return 2
    if args.generator is not None:
        try:
            return _write_generated(args)
        except ValueError as err:
            print(f"error: {err}", file=sys.stderr)
            return 2
    if args.seeds < 1 or not args.stop_s:
        got = f"got {args.seeds} and {args.stop_s}"
        print(f"error: --seeds must be >= 1 and --stop-s name a length, {got}", file=sys.stderr)
        return 2
    out = Path(args.out)
    try:
        for stop_s in args.stop_s:
            spec = TraceSpec(
                rate_per_min=args.rate,
                cv=args.cv,
                duration_s=args.duration,
                stop_lane=args.stop_lane,
                stop_at_s=args.stop_at,
                stop_s=stop_s,
                catchup=args.catchup,
            )
            folder = out / f"stop_{stop_s:g}s"
            made = [make_trace(seed, spec) for seed in range(args.seeds)]
            for trace in made:
                write_trace(trace, folder / f"{trace.name}.csv")
            products = sum(len(t) for t in made)
            print(f"{folder}: {len(made)} traces, {products} products")
    except ValueError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
