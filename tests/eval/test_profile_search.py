"""The searched bound: feasible, never worse than where it starts, replayed exactly."""

import csv
import json

import numpy as np
import pytest

from eval import controller_specs as ec
from eval import profile_search as eb
from eval import replay
from eval.profile_log import write_run_logs
from packline import env
from packline import traces as tr


@pytest.fixture(scope="module")
def bound_run(tmp_path_factory, monkeypatch_module):
    """bound:2:8 from counterff alone, on the first 60 s of validation scenario 4, logged."""
    monkeypatch_module.setattr(eb, "DEFAULT_SEEDS", ("counterff",))
    folder = tmp_path_factory.mktemp("bound")
    full = tr.load_suite("validation")[3]
    keep = full.times_s < 60.0
    trace = tr.Trace("s4", str(folder / "s4.csv"), full.times_s[keep], full.lanes[keep])
    opts = replay.ReplayOptions(warmup_s=20.0)
    ev = replay.evaluate(ec.parse("bound:2:8"), [trace], opts)
    write_run_logs(folder / "log", ev.rows, ev.logs, opts.dt, opts.warmup_s)
    return ev.rows[0], folder, (trace, opts)


@pytest.fixture(scope="module")
def monkeypatch_module():
    with pytest.MonkeyPatch.context() as mp:
        yield mp


def test_bound_profile_replays_its_metrics_exactly(bound_run):
    row, folder, (trace, opts) = bound_run
    prof = folder / "log" / "s4.profile.csv"
    again = replay.evaluate(ec.parse(f"profile:{prof}"), [trace], opts).rows[0]
    skip = {"controller", "ms_per_sim_s"} | {k for k in row if k.startswith("bound_")}
    assert {k: v for k, v in again.items() if k not in skip} == {
        k: v for k, v in row.items() if k not in skip
    }


def test_bound_is_feasible_and_no_worse_than_its_start(bound_run):
    row, folder, _ = bound_run
    params = env.make_params()
    with open(folder / "log" / "s4.profile.csv") as f:
        prof = list(csv.DictReader(f))
    cmd = np.array([float(r["command_m_per_s"]) for r in prof])  # warm-up rows first
    speed = np.array([float(r["speed_m_per_s"]) for r in prof])
    assert np.all(np.abs(np.diff(cmd)) <= float(params.a_max) + 1e-6)  # from the warm-up on
    assert cmd.min() >= float(params.v_min) and cmd.max() <= float(params.v_max) + 1e-6
    assert np.all(np.abs(np.diff(speed)) <= float(params.a_max) + 1e-6)
    assert row["accel_violations"] == 0 and row["actions_clipped"] == 0
    assert row["bound_start"] == "counterff"
    assert eb.rank_key(row) <= tuple(row["bound_start_key"])
    meta = json.loads((folder / "log" / "s4.run.json").read_text())
    assert meta["delta_s"] == 8.0 and meta["controller"] == "bound:2:8"


def test_rank_is_boxes_then_lost_then_smoothness():
    a = dict(lost_empty_boxes=0, lost_partial_boxes=1, products_lost=0, mean_abs_accel=0.0)
    b = dict(lost_empty_boxes=0, lost_partial_boxes=0, products_lost=9, mean_abs_accel=0.01)
    c = dict(b, mean_abs_accel=0.001)
    assert sorted([a, b, c], key=eb.rank_key) == [c, b, a]


def _row(lost, packed=1000, boxes=0, accel=0.002):
    return dict(
        lost_empty_boxes=0, lost_partial_boxes=boxes, products_lost=lost,
        products_packed=packed, mean_abs_accel=accel,
        performance_pct=100.0 * packed / (packed + lost),
    )  # fmt: skip


def test_smooth_rank_is_boxes_then_constraint_then_smoothness():
    met_rough, met_smooth = _row(2, accel=0.003), _row(2, accel=0.001)  # 99.80 %: met
    missed = _row(3, packed=997, accel=0.0005)  # 99.70 %: one product over
    boxed = _row(0, boxes=1, accel=0.0)
    assert eb.excess_lost(met_rough) == 0 and eb.excess_lost(missed) == 1
    assert eb.excess_lost(_row(30, packed=970)) == 28  # 2 of 1,000 allowed
    assert sorted([boxed, missed, met_rough, met_smooth], key=eb.smooth_key) == [
        met_smooth, met_rough, missed, boxed,
    ]  # fmt: skip
    assert sorted([met_rough, missed], key=eb.rank_key) == [met_rough, missed]


def test_bound_objective_is_parsed_and_checked():
    spec = ec.parse("bound:3:16:smooth")
    cfg, specs = spec.inputs.args[:2]
    assert (cfg.generations, cfg.population, cfg.objective) == (3, 16, "smooth")
    assert cfg.key is eb.smooth_key and ec.parse("bound").inputs.args[0].key is eb.rank_key
    assert [s.name for s in specs][-2:] == ["counterff:lp", "counterff:fb"]
    with pytest.raises(ValueError, match="bound objective 'fast'"):
        ec.parse("bound:3:16:fast")


def test_project_limits_rate_and_range():
    params = env.make_params()
    out = eb.project(np.array([[0.5, 0.5, -1.0, 0.14, 0.14]]), 0.14, params)
    r = eb.RATE_MARGIN * float(params.a_max)
    assert out[0, 0] == pytest.approx(0.14 + r) and out[0, 2] >= 0.0
    assert np.all(np.abs(np.diff(np.concatenate([[0.14], out[0]]))) <= r + 1e-6)
