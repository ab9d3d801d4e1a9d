"""The SimPy reference model: hand-built cases with known outcomes, and the cross-check
against the JAX simulator on a short replayed trace (the reference: baseline and counterff;
every other shipped machine: one controller on the first 120 s of one validation-kind trace)."""

import json
from pathlib import Path

import numpy as np
import pytest
import simpy

import packline
from eval import run as er
from eval.peers import simpy_line as sl
from packline import traces as tr
from packline.machine import load_machine, machine_names

W = 60  # warm-up steps of the hand-built logs
VALIDATION = Path(packline.__file__).parent / "data" / "validation"
MATCHED = 2 * 127.5 / 60 / 12 * 0.40  # m/s, the nominal matched speed


def _profile(path, commands, d=9, a=0.5):
    """A profile of commands chosen at k = -W .. n-1 (executing at k + d, the drive ramp)."""
    cmd = [float(c) for c in commands]
    execs = [cmd[max(i - d, 0)] for i in range(len(cmd))]
    v, rows = cmd[0], []
    for i, (c, e) in enumerate(zip(cmd, execs)):
        rows.append(f"{i - W},{i - W},0,{c!r},{e!r},{v!r}")
        v = v + float(np.clip(e - v, -a, a))
    path.write_text(
        "step,time_s,action,command_m_per_s,executing_m_per_s,speed_m_per_s\n"
        + "\n".join(rows)
        + "\n"
    )
    return path


def _detections(path, times_lanes, dt=0.05):
    rows = sorted((round(t / dt), lane) for t, lane in times_lanes)
    path.write_text("time_s,lane\n" + "".join(f"{k * dt:.6f},{ln}\n" for k, ln in rows))
    return path


def _steady(rate_per_min, t0, t1, seed=0, jitter=0.03, lanes=2):
    """Every lane's detections in [t0, t1) at a steady rate with a few % of jitter."""
    rng = np.random.default_rng(seed)
    out = []
    for lane in range(lanes):
        t = t0 + rng.uniform(0.0, 0.4)
        while t < t1:
            out.append((t, lane))
            t += 60.0 / rate_per_min * (1.0 + rng.uniform(-jitter, jitter))
    return out


def _balanced(res):
    return (
        res["conservation_ok"]
        and res["products_detected"]
        == res["products_packed"] + res["products_lost"] + res["products_in_machine"]
        and res["boxes_entered"] == res["boxes_out"] + res["boxes_in_machine"]
        and res["places_invalidated"] == res["products_replanned"] + res["products_rejected"]
    )


@pytest.mark.parametrize("rate", [120.0, 135.0])
def test_steady_inflow_at_the_matched_speed_loses_no_box(tmp_path, rate):
    det = _detections(tmp_path / "s.detections.csv", _steady(rate, -W, 300.0))
    speed = 0.998 * 2 * rate / 60 / 12 * 0.40
    prof = _profile(tmp_path / "s.profile.csv", [speed] * (W + 300))
    res = sl.simulate(det, prof)
    assert res["lost_empty_boxes"] == 0 and res["lost_partial_boxes"] == 0
    assert res["full_boxes_out"] == res["boxes_out"] > 80
    assert res["performance_pct"] >= 99.5
    assert res["places_invalidated"] == 0  # constant speed: every plan is exact
    assert _balanced(res)


def test_a_stopped_belt_loses_every_product_and_lets_no_box_out(tmp_path):
    det = _detections(tmp_path / "s.detections.csv", _steady(127.5, -W, 99.0))
    prof = _profile(tmp_path / "s.profile.csv", [0.0] * (W + 100))
    res = sl.simulate(det, prof)
    late = sum(1 for t, _ in sl.read_detections(det) if t >= 100.0 - 13.0)
    assert res["products_packed"] == 0 and res["boxes_out"] == 0 and res["boxes_entered"] == 0
    assert res["products_in_machine"] == late  # detected in the last 13 s: not at checkout yet
    assert res["products_lost"] == res["products_lost_unpicked"] == res["products_detected"] - late
    assert _balanced(res)


def test_one_product_fills_one_slot_of_one_box(tmp_path):
    det = _detections(tmp_path / "s.detections.csv", [(20.0, 0)])
    prof = _profile(tmp_path / "s.profile.csv", [MATCHED] * (W + 100))
    res = sl.simulate(det, prof)
    assert res["products_packed"] == 1 and res["products_lost"] == 0
    # R1 places it at 24.85 s in a box that entered after t = 0; 36.7 s to checkout
    assert res["lost_partial_boxes"] == 1
    assert res["full_boxes_out"] == 0 and res["lost_empty_boxes"] == res["boxes_out"] - 1


def test_speed_changes_without_planned_delay_invalidate_places_and_conserve(tmp_path):
    rng = np.random.default_rng(1)
    cmds = [MATCHED] * W + list(rng.choice([0.04, MATCHED, 0.25], size=200))
    det = _detections(tmp_path / "s.detections.csv", _steady(127.5, -W, 200.0, seed=1))
    prof = _profile(tmp_path / "s.profile.csv", cmds, d=1)
    res = sl.simulate(det, prof, dict(delta_s=0.0))
    assert res["places_invalidated"] > 0 and res["products_replanned"] > 0
    assert res["lost_partial_boxes"] + res["lost_empty_boxes"] > 0
    assert _balanced(res)
    assert sl.ms_per_sim_s(det, prof, repeats=1, params=dict(delta_s=0.0)) > 0.0


def test_a_profile_with_another_delay_is_refused(tmp_path):
    det = _detections(tmp_path / "s.detections.csv", [(0.0, 0)])
    cmds = [MATCHED] * W + [0.1, 0.2] * 10
    prof = _profile(tmp_path / "s.profile.csv", cmds, d=1)
    with pytest.raises(ValueError, match="delay"):
        sl.simulate(det, prof)  # the default gamma + delta is 9 steps
    with pytest.raises(ValueError, match="unknown machine parameter"):
        sl.simulate(det, prof, dict(delta_s=0.0, speed=1.0))


def test_cli_refuses_a_folder_without_run_logs(tmp_path, capsys):
    assert sl.main([str(tmp_path), "--no-progress"]) == 2
    assert capsys.readouterr().err.startswith("error: ")


# The reference's runs after tests/eval/test_plots.py's warm-up: its baseline run of the
# same 90-s head of scenario_1 is then the baseline's program here (a warm-up is static,
# a seed is not), compiled once in a session (a persistent-cache hit for the second).
WARMUP_S = "62"


@pytest.fixture(scope="module")
def short_logs(tmp_path_factory):
    """eval.run --log for the baseline and counterff on the first 90 s of scenario_1,
    after a warm-up of WARMUP_S."""
    root = tmp_path_factory.mktemp("simpy")
    lines = (VALIDATION / "scenario_1.csv").read_text().splitlines()
    keep = [ln for ln in lines[1:] if float(ln.split(",")[0]) < 90.0]
    trace = root / "short.csv"
    trace.write_text("\n".join([lines[0], *keep]) + "\n")
    for ctrl in ("baseline", "counterff"):
        argv = ["--controller", ctrl, "--trace", str(trace), "--log", str(root / ctrl)]
        assert er.main([*argv, "--warmup", WARMUP_S, "--no-progress", "--repeats", "0"]) == 0
    return root


@pytest.mark.parametrize("controller", ["baseline", "counterff"])
def test_cross_check_agrees_with_the_jax_simulator(short_logs, controller):
    (row,) = sl.cross_check(short_logs / controller)
    assert row["jax"]["products_packed"] > 300
    assert row["passed"], sl.format_check(row)
    assert row["simpy"]["conservation_ok"]


def test_cli_exits_1_when_a_trace_is_out_of_tolerance(short_logs, tmp_path, capsys):
    for f in (short_logs / "baseline").iterdir():
        (tmp_path / f.name).write_bytes(f.read_bytes())
    meta = tmp_path / "short.run.json"
    row = json.loads(meta.read_text())
    row["products_packed"] = int(row["products_packed"] * 1.05) + 1
    meta.write_text(json.dumps(row))
    assert sl.main([str(tmp_path), "--no-progress", "--json", str(tmp_path / "x.json")]) == 1
    out = capsys.readouterr().out
    assert "FAIL (products_packed)" in out and "0 of 1 traces" in out
    assert json.loads((tmp_path / "x.json").read_text())[0]["passed"] is False


@pytest.mark.parametrize("rule, bumped", [("cycle", 1), ("pick", 0)])
def test_a_hold_past_the_next_cycle_start_voids_that_cycle(rule, bumped):
    m = sl.machine_of(dict(hold_blocks=rule))
    belt = sl.belt_of([(k, MATCHED, MATCHED, MATCHED) for k in range(-1, 20)], m)
    env = simpy.Environment()
    line = sl.Line(env, m, belt)
    box = sl.Box(0, 0.0, m)
    line.boxes.append(box)
    robot, a, b = line.robots[0], sl.Product(0, 0.0, 0), sl.Product(1, 0.65, 0)
    line.products += [a, b]
    first = sl.Booking(robot, a, box, 4.5, 4.85, m)  # R1, back to back
    second = sl.Booking(robot, b, box, 5.15, 5.5, m)
    for bk in (first, second):
        box.reserved[0][bk.product.pid] = bk.place
        robot.bookings.append(bk)
        bk.product.state = "booked"
    second.process = env.process(sl.robot_cycle(env, line, second))
    env.run(until=4.85)
    first.place = 4.95  # re-planned 0.1 s past the planned place: after the next start
    line.bump(robot, first)
    env.run(until=5.2)
    assert line.count["bumped"][0] == bumped
    assert (second in robot.bookings) == (bumped == 0)
    assert b.state == ("held" if bumped == 0 else "booked")  # bumped: re-planned elsewhere


# ------------------------------------------------------------------ other machines


def test_the_model_reads_every_shipped_machine_file():
    for name in machine_names():
        m, spec = load_machine(name), sl.machine_of(machine=name)
        assert (spec.name, spec.n_lanes, spec.n_layers, spec.n_patterns) == (
            m.name,
            m.n_lanes,
            m.n_layers,
            m.n_patterns,
        )
        assert (spec.robot_x, spec.robot_layer, spec.robot_pattern) == (
            m.robot_x,
            m.robot_layer,
            m.robot_pattern,
        )
        assert (spec.box_pitch, spec.box_checkout_x, spec.product_checkout_x) == (
            m.pitch,
            m.box_checkout_x,
            m.product_checkout_x,
        )
        assert spec.delay_steps == round(m.gamma_s + m.delta_s)
    assert sl.machine_of(machine=load_machine("tall")).box_size == 12  # a Machine, 3 x 4


@pytest.mark.parametrize("name, seconds", [("tray", 200.0), ("tall", 150.0)])
def test_steady_inflow_at_the_matched_speed_fills_every_box(tmp_path, name, seconds):
    m = load_machine(name)
    det = _detections(tmp_path / "s.detections.csv", _steady(127.5, -W, seconds, lanes=m.n_lanes))
    cmds = [0.998 * m.matched_speed] * (W + int(seconds))
    d = round(m.gamma_s + m.delta_s)
    res = sl.simulate(det, _profile(tmp_path / "s.profile.csv", cmds, d=d), machine=name)
    assert res["lost_empty_boxes"] == 0 and res["lost_partial_boxes"] == 0
    assert res["full_boxes_out"] == res["boxes_out"] > 20
    assert res["performance_pct"] >= 99.5 and res["places_invalidated"] == 0
    assert _balanced(res)


def test_a_layer_is_started_only_on_a_complete_layer_below():
    """tall (3 layers of 4): R3 (layer 1) and R5 (layer 2) of pattern 0 at 40 s, boxes 6
    and 0 in their place windows (the belt at 0.142 m/s from travel 0 at -1 s)."""
    m = sl.machine_of(machine="tall")
    v = m.box_pitch * 2 * 127.5 / 60 / 12
    belt = sl.belt_of([(k, v, v, v) for k in range(-1, 60)], m)
    line = sl.Line(simpy.Environment(initial_time=40.0), m, belt)
    r3, r5 = line.robots[2], line.robots[4]
    assert (r3.layer, r3.pattern, r5.layer, r5.pattern) == (1, 0, 2, 0)
    low, high = sl.Box(6, 0.0, m), sl.Box(0, 0.0, m)
    line.boxes = [high, low]  # most downstream first
    assert line.choose_box(r3, 40.0, 40.0) is None  # layer 0 of box 6 not started
    low.placed[0], low.reserved[0] = 3, {7: 41.0}
    assert line.choose_box(r3, 40.0, 40.0) is None  # its last slot is placed after 40 s
    low.reserved[0] = {7: 39.5}
    assert line.choose_box(r3, 40.0, 40.0) == (low, 40.0)
    high.placed = [4, 3, 0]
    assert line.choose_box(r5, 40.0, 40.0) is None  # layer 1 of box 0 has a free slot
    high.placed = [4, 4, 0]
    assert line.choose_box(r5, 40.0, 40.0) == (high, 40.0)
    assert line.choose_box(line.robots[3], 40.0, 40.0) is None  # pattern 1: neither box


def test_a_lane_the_machine_lacks_and_a_log_of_another_machine_are_refused(tmp_path):
    det = _detections(tmp_path / "s.detections.csv", [(0.0, 0), (1.0, 1)])
    assert len(sl.read_detections(det)) == 2
    with pytest.raises(ValueError, match=r"lane not in 0\.\.0"):
        sl.read_detections(det, n_lanes=1)
    assert sl.run_machine({"machine": "tray"}) == "tray"
    assert sl.run_machine({}, "wide") == "wide"  # no run.json: the machine given
    with pytest.raises(ValueError, match="a run of machine 'tray', not of 'wide'"):
        sl.run_machine({"machine": "tray"}, "wide")
    with pytest.raises(ValueError, match="a run of machine 'reference', not of 'tall'"):
        sl.run_machine({"gamma_s": 1.0}, "tall")  # eval.run names no machine on the reference


SHORT_S = 120.0  # the replayed head of each machine's first validation-kind trace
# One short run per machine besides the reference, both models: the baseline, but on wide
# counterff: there the baseline's re-plans disagree beyond tolerance for two readings in
# which the JAX line departs from machine.md (results/simpy_machines.md), measured there.
SHORT_RUNS = [("tray", "baseline"), ("wide", "counterff"), ("tall", "baseline")]


@pytest.fixture(scope="module", params=SHORT_RUNS, ids=[m for m, _ in SHORT_RUNS])
def machine_log(request, tmp_path_factory):
    """eval.run --log for one controller on the first 120 s of a machine's scenario_1."""
    name, controller = request.param
    root = tmp_path_factory.mktemp(f"simpy_{name}")
    path = tr.suite_trace_paths("validation", name)[0]
    lines = path.read_text().splitlines()
    keep = [ln for ln in lines[1:] if float(ln.split(",")[0]) < SHORT_S]
    trace = root / "short.csv"
    trace.write_text("\n".join([lines[0], *keep]) + "\n")
    argv = ["--machine", name, "--controller", controller, "--trace", str(trace)]
    assert er.main([*argv, "--log", str(root / "log"), "--no-progress", "--repeats", "0"]) == 0
    return name, root / "log"


def test_cross_check_agrees_with_the_jax_line_on_every_machine(machine_log):
    name, folder = machine_log
    (row,) = sl.cross_check(folder)  # the machine the run log names
    assert row["machine"] == name and row["simpy"]["conservation_ok"]
    assert row["jax"]["products_packed"] > 200
    assert row["passed"], sl.format_check(row)
