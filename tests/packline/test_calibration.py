"""The calibration of machine.md ("What the simulator must show"), as tests."""

import json
from pathlib import Path

import numpy as np
import pytest

from packline.traces import load_validation_traces
from tests.packline.calibration import RATES, SEEDS, calibration_runs


@pytest.fixture(scope="module")
def traces():
    return load_validation_traces()


@pytest.fixture(scope="module")
def reference_runs():
    """Every line of the four checks on the reference, one compiled program
    (:func:`tests.packline.calibration.calibration_runs`): per check a list of
    per-line summaries (numpy scalars); the traces as ``eval.run`` replays them."""
    return calibration_runs("reference")[1]


GOLDEN_FILE = Path(__file__).parent.parent / "data" / "pre_counter_metrics.json"
GOLDEN = json.loads(GOLDEN_FILE.read_text())


def _bits(value):
    v = np.asarray(value)
    return int(v) if v.dtype.kind in "iub" else float(v).hex()


@pytest.fixture(scope="module")
def validation_runs(reference_runs):
    """Baseline (no planned delay) and constant nominal speed as ``eval.run`` replays them.

    Warm-up seed 0, the run machine.md states the calibration for. Per controller
    a list of per-trace summaries as arrays. The baseline's performance is
    sensitive to the warm-up draw on the validation set of 2026-12-16: with the
    other draw of ``helpers.run`` it is under 99.8 % on 3 of 7 traces, at warm-ups
    61-65 s on 5, 4, 2 and 4 (README, Known gaps).
    """
    return {name: reference_runs[name] for name in ("baseline", "constant")}


def _python(runs):
    return [{k: float(v) for k, v in m.items()} for m in runs]


@pytest.fixture(scope="module")
def constant_runs(validation_runs):
    return _python(validation_runs["constant"])


@pytest.fixture(scope="module")
def baseline_runs(validation_runs):
    return _python(validation_runs["baseline"])


@pytest.mark.parametrize("name", ["baseline", "constant"])
def test_same_bits_as_before_the_counter(name, traces, validation_runs):
    """The infeed counter changes nothing the vision sees: the Table I counters of
    baseline and constant speed are the bits the simulator of the commit named in
    ``tests/data/pre_counter_metrics.json`` (before the counter) wrote."""
    for trace, metrics in zip(traces, validation_runs[name]):
        got = {k: _bits(v) for k, v in metrics.items() if k != "trace_products"}
        assert got == GOLDEN["runs"][f"{name}/{trace.name}"], trace.name


def test_traces_replayed_exactly(traces, constant_runs):
    for t, m in zip(traces, constant_runs):
        assert m["products_detected"] == len(t)


def test_constant_nominal_lets_partly_filled_boxes_out(constant_runs):
    partial = [m["lost_partial_boxes"] for m in constant_runs]
    assert sum(p > 0 for p in partial) >= 5, partial


def test_baseline_keeps_boxes_full_but_loses_products_and_brakes_hard(baseline_runs):
    partial = [m["lost_partial_boxes"] for m in baseline_runs]
    perf = [m["performance_pct"] for m in baseline_runs]
    accel = [m["max_abs_accel"] for m in baseline_runs]
    assert max(partial) <= 3, partial
    assert sum(p < 99.8 for p in perf) >= 5, perf
    assert sum(a > 0.05 for a in accel) >= 5, accel
    assert all(m["lost_empty_boxes"] == 0 for m in baseline_runs)
    # Nearly every invalidated place of the baseline is re-planned (machine.md).
    inval = sum(m["places_invalidated"] for m in baseline_runs)
    replanned = sum(m["products_replanned"] for m in baseline_runs)
    assert inval > 0 and replanned >= 0.9 * inval


def test_counter_feed_forward_packs_998_with_full_boxes(traces, reference_runs):
    """With the counter, the feed-forward of the counted inflow at the default delays:
    >= 99.8 % and no partly filled box on most validation traces (machine.md)."""
    met = []
    for t, m in zip(traces, reference_runs["counterff"]):
        assert int(m["products_detected"]) == len(t)
        met.append(float(m["performance_pct"]) >= 99.8 and int(m["lost_partial_boxes"]) == 0)
    assert sum(met) >= 5, met


def test_steady_inflow_at_0998_matched(reference_runs):
    """Steady inflow (3 % jitter), constant 0.998 x matched speed, 600 s, at 120, 127.5
    and 135 per lane.

    The box slots fall 0.2 % short of the products, so the loss sits at the 99.8 %
    line: over three seeds the mean performance must reach it, no seed may fall
    under 99.75 % (about one product beyond the deficit), and no box may leave
    unfilled.
    """
    runs = [{k: float(v) for k, v in m.items()} for m in reference_runs["steady"]]
    for i, rate in enumerate(RATES):
        chunk = runs[i * len(SEEDS) : (i + 1) * len(SEEDS)]
        for m in chunk:
            assert m["lost_partial_boxes"] == 0 and m["lost_empty_boxes"] == 0
            assert m["products_detected"] == pytest.approx(2 * rate * 10, rel=0.01)
        perf = [m["performance_pct"] for m in chunk]
        assert np.mean(perf) >= 99.8, (rate, perf)
        assert min(perf) >= 99.75, (rate, perf)
