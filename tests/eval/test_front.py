"""eval.front: the JSON's schema on a tiny run, the dominance rule, refusals."""

import json

import numpy as np
import pytest

from eval import front
from tests.eval.test_sweeps import _traces


def test_json_schema_of_a_tiny_front(tmp_path, capsys):
    # test_sweeps' box-phase sweep (its traces, controller and warm-ups): the same
    # compiled program, so the schema costs no compilation of its own in the suite.
    paths = [str(tmp_path / f"{t.name}.csv") for t in _traces(tmp_path)]
    out = tmp_path / "front.json"
    argv = ["--controller", "constant", "--trace", *paths, "--warmups", "60,63"]
    assert front.main([*argv, "--json", str(out), "--no-progress"]) == 0
    (row,) = json.loads(out.read_text())["rows"]
    keys = {"controller", "family", "runs", "products_lost", "unfilled_boxes"}
    assert set(row) == keys | {"mean_abs_accel", "all_met", "per_run"}
    assert (row["controller"], row["family"], row["runs"]) == ("constant", "constant", 4)
    runs = row["per_run"]
    order = [(60.0, "steady"), (60.0, "stop"), (63.0, "steady"), (63.0, "stop")]
    assert [(r["warmup_s"], r["name"]) for r in runs] == order
    assert row["products_lost"] == sum(r["products_lost"] for r in runs)
    assert row["unfilled_boxes"] == sum(r["unfilled_boxes"] for r in runs)
    assert row["all_met"] == sum(r["constraints_met"] for r in runs)
    assert row["mean_abs_accel"] == pytest.approx(np.mean([r["mean_abs_accel"] for r in runs]))
    assert "constant" in capsys.readouterr().out


def _row(name, lost, unfilled=0, accel=1e-3):
    runs = [dict(name=f"t{i}", warmup_s=60.0, products_lost=x) for i, x in enumerate(lost)]
    return dict(controller=name, products_lost=sum(lost), unfilled_boxes=unfilled,
                mean_abs_accel=accel, per_run=runs)  # fmt: skip


def test_dominance_needs_every_measure_and_a_clear_saving():
    policy = _row("rl", [3] * 20)
    assert front.dominates(_row("a", [1] * 20), policy)["dominates"]
    assert not front.dominates(_row("a", [1] * 20, unfilled=1), policy)["dominates"]
    assert not front.dominates(_row("a", [1] * 20, accel=1.06e-3), policy)["dominates"]
    assert front.dominates(_row("a", [1] * 20, accel=1.04e-3), policy)["dominates"]
    noisy = _row("a", [0] * 19 + [57])  # 3 fewer in total, all on one run: noise
    d = front.dominates(noisy, policy)
    assert d["lost_saved"] == 3 and d["lost_saved_95"][0] <= 0 and not d["dominates"]
    with pytest.raises(ValueError, match="same runs"):
        front.dominates(_row("a", [1] * 19), policy)


def test_front_of_each_family_is_its_non_dominated_points():
    rows = [_row("x", [5], accel=1e-3), _row("y", [3], accel=2e-3), _row("z", [6], accel=3e-3)]
    assert [r["controller"] for r in front.non_dominated(rows)] == ["x", "y"]


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--controller", "counterff:lp:tau=-1"], "out of range"),
        (["--controller", "mpc:candidates=3"], "even"),
        (["--warmups", "60,60"], "distinct"),
        (["--warmups", "60.5"], "whole multiple"),
    ],
)
def test_bad_options_exit_2(argv, needle, capsys):
    assert front.main([*argv, "--no-progress"]) == 2
    assert needle in capsys.readouterr().err


def test_plot_writes_a_png_with_a_long_policy_path(tmp_path):
    rows = [
        dict(_row("rl:runs/some_long_folder_name/policy.msgpack", [2, 3]), family="rl",
             runs=2, all_met=2),
        dict(_row("counterff:fb", [1, 1], unfilled=1, accel=0.8e-3), family="counterff:fb",
             runs=2, all_met=1),
    ]  # fmt: skip
    path = front.plot_front(rows, "two controllers", tmp_path / "sub" / "front.png")
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
