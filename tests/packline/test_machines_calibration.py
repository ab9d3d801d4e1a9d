"""machine.md's four calibration checks ("What the simulator must show") on every other
shipped machine, each with its own numbers (issue 39, item 5).

One compiled program per machine runs every line of the four checks, one line at a
time (``lax.map``; a controller index and a constant speed per line pick the
controller, so the baseline, ``counterff`` and the constant speeds share it):

1. steady inflow (3 % interarrival jitter, the generator's steady scenario) at 120,
   127.5 and 135 per lane, 600 s, a constant 0.998 x the matched speed,
   seeds 0-2: the mean performance >= 99.8 %, none under 99.75 %, no box unfilled;
2. ``counterff`` at the machine's delays on its validation-kind set: >= 99.8 % and
   no partly filled box on at least 5 of 7;
3. the constant nominal speed on the same set: partly filled boxes on at least 5;
4. the baseline (no planned delay): at most 3 partly filled boxes on any trace,
   under 99.8 % on at least 5, a_max exceeded on at least 5.

A check a machine fails as measured is marked ``xfail(strict=True)`` with the reason
measured (``docs/machines.md``): should it start to pass, the test fails and the mark
must go.
"""

from __future__ import annotations

import numpy as np
import pytest

from tests.packline.calibration import RATES, SEEDS, calibration_runs

GAPS = {  # measured 2026-12-23 with this module's runs (docs/machines.md)
    ("tray", "steady"): (
        "one lane: mean 99.75-99.78 %, seeds down to 99.66 % (4 lost of 1,200 against "
        "the 2.4 of the 0.2 % deficit); one product is 0.08 % of a one-lane run, the "
        "reference's bar (no seed under 99.75 %) is about one product on tray"
    ),
    ("tray", "baseline"): (
        "the baseline packs better on tray than on the reference: under 99.8 % on 4 of "
        "7 traces (98.7-99.93 %), no partly filled box, a_max exceeded on 6"
    ),
    ("wide", "steady"): (
        "the last robot (pattern 2's top layer) is starved: 97.2-98.3 % packed, 49-83 "
        "partly filled boxes; a box of its pattern every 1.2 m, its place window"
    ),
    ("wide", "counterff"): "the starved last robot: 96.7-97.2 %, 74-117 partly filled boxes",
    ("wide", "baseline"): (
        "the baseline collapses: 55-61 %, 70-91 partly filled, ~1,000 invalidated places"
    ),
    ("tall", "counterff"): ("3 of 7 meet: 99.75-99.91 %, but 1-2 partly filled boxes on 4 traces"),
    ("tall", "baseline"): (
        "the baseline collapses: 70-81 % packed, 72-88 partly filled, 291-384 invalidated"
    ),
}


@pytest.fixture(scope="module", params=["tray", "wide", "tall"])
def checked(request):
    return (request.param, *calibration_runs(request.param))


def _strict_gap(request, name, check):
    reason = GAPS.get((name, check))
    if reason:
        request.node.add_marker(pytest.mark.xfail(reason=reason, strict=True))


def test_every_trace_is_replayed_exactly(checked):
    _, _, runs = checked
    for label, rows in runs.items():
        for r in rows:
            if label != "steady":
                assert r["products_detected"] == r["trace_products"]


def test_steady_inflow_at_0998_matched(checked, request):
    name, _, runs = checked
    _strict_gap(request, name, "steady")
    perf = [r["performance_pct"] for r in runs["steady"]]
    unfilled = [r["lost_partial_boxes"] + r["lost_empty_boxes"] for r in runs["steady"]]
    for i in range(len(RATES)):
        chunk = perf[i * len(SEEDS) : (i + 1) * len(SEEDS)]
        assert np.mean(chunk) >= 99.8 and min(chunk) >= 99.75, (RATES[i], chunk)
    assert sum(unfilled) == 0, unfilled


def test_counter_feed_forward_packs_998_with_full_boxes(checked, request):
    name, _, runs = checked
    _strict_gap(request, name, "counterff")
    met = [r["performance_pct"] >= 99.8 and r["lost_partial_boxes"] == 0 for r in runs["counterff"]]
    assert sum(met) >= 5, met


def test_constant_nominal_lets_partly_filled_boxes_out(checked, request):
    name, _, runs = checked
    _strict_gap(request, name, "constant")
    partial = [r["lost_partial_boxes"] for r in runs["constant"]]
    assert sum(p > 0 for p in partial) >= 5, partial


def test_baseline_keeps_boxes_full_but_loses_products_and_brakes_hard(checked, request):
    name, m, runs = checked
    _strict_gap(request, name, "baseline")
    rows = runs["baseline"]
    partial = [r["lost_partial_boxes"] for r in rows]
    perf = [r["performance_pct"] for r in rows]
    accel = [r["max_abs_accel"] for r in rows]
    assert max(partial) <= 3, partial
    assert sum(p < 99.8 for p in perf) >= 5, perf
    assert sum(a > m.a_max for a in accel) >= 5, accel
