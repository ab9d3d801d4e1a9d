"""Parameter sweeps: a vmapped line equals the replay of eval.run; refusals; one compile."""

import json

import numpy as np
import pytest

from eval import controller_specs as ec
from eval import replay
from eval import sweeps as es
from packline import trace_scenario as ts
from packline import traces as tr
from packline.config import EnvConfig


def _traces(tmp_path):
    """Two 40-s traces: steady, and lane 1 stopped for 6 s (4 products/s)."""
    out = []
    for name, stop in (("steady", (0.0, 0.0)), ("stop", (15.0, 21.0))):
        t = np.repeat(np.arange(0.0, 40.0, 0.5), 2)
        lanes = np.tile([0, 1], t.size // 2)
        keep = ~((lanes == 1) & (t >= stop[0]) & (t < stop[1]))
        rows = "\n".join(f"{a:.3f},{b}" for a, b in zip(t[keep], lanes[keep]))
        path = tmp_path / f"{name}.csv"
        path.write_text("time_s,lane\n" + rows + "\n")
        out.append(tr.load_trace(path))
    return out


OPTS = replay.ReplayOptions(warmup_s=60.0)

# The module's tests share their compiled programs: every sweep of 2 grid points on the
# 2 traces runs its 4 lines in one call (the CLI's default chunk), so each controller's
# sweeper is one program (feedforward's in the single-replay, CLI, box-phase and
# several-controllers tests; constant's in the padding, by-folder and several-controllers
# tests). The padding and chunking of the lines are the padding test's claim.


@pytest.fixture(scope="module")
def ff_runner():
    """eval.run's one-line runner of the feed-forward (64 steps), one jitted function for
    the module: each static config (warm-up) compiles once."""
    return replay.make_runner(ec.parse("feedforward").make, 64)


def test_a_swept_line_equals_its_single_replay(tmp_path, ff_runner):
    traces = _traces(tmp_path)
    spec = ec.parse("feedforward")
    points = es.grid([es.parse_set("delta_s=0,8")])
    rows = es.sweep(spec, traces, points, OPTS, chunk=0)  # every line in one call
    assert len(rows) == 4 and rows[1]["delta_s"] == 0.0 and rows[1]["name"] == "stop"
    cfg = EnvConfig()
    capacity = ts.trace_capacity(max(int((t.lanes == 0).sum()) for t in traces))
    runner = ff_runner
    for row in rows:
        trace = next(t for t in traces if t.name == row["name"])
        params = replay.trace_params(trace, cfg, capacity, delta_s=row["delta_s"])
        want = replay.run_trace(runner, params, trace, 0, 0).metrics
        for key, value in want.items():
            if key in ("ms_per_sim_s", "replayed_s"):
                continue
            assert row[key] == value, (row["name"], key)  # None: NaN, e.g. no box out yet
    # The planned delay matters on the stop: without it the scheduler re-plans.
    stop = [r for r in rows if r["name"] == "stop"]
    assert stop[0]["places_invalidated"] > 0 and stop[1]["places_invalidated"] == 0


def test_padding_and_chunks_do_not_change_results_and_compile_once(tmp_path):
    traces = _traces(tmp_path)
    spec = ec.parse("constant")  # chunks of 4: the CLI's constant sweeps' program
    cfg = EnvConfig(warmup_array=True)
    capacity = ts.trace_capacity(80)
    lines = []
    for d, warm in ((0.0, 60), (8.0, 60), (8.0, 63)):
        for t in traces:
            p = replay.trace_params(t, cfg, capacity, delta_s=d, warmup_steps=warm)
            lines.append((p, ts.replay_steps(t.times_s, p.cfg)))
    sweeper = replay.make_sweeper(spec.make)
    chunked = replay.run_lines(sweeper, lines, 4, 0, False)  # 2 calls, the last padded
    alone = [replay.run_lines(sweeper, [line], 4, 0, False)[0] for line in lines]  # padded
    assert chunked == alone
    assert chunked[0] != chunked[2]  # the delays differ, so do the results
    assert chunked[2] != chunked[4]  # so do the warm-ups (the box phase)
    assert sweeper._cache_size() == 1  # one program for every delay and warm-up


def test_a_box_phase_sweep_equals_eval_run_at_each_warmup_and_adds_up(tmp_path, capsys, ff_runner):
    traces = _traces(tmp_path)
    paths = [str(tmp_path / f"{t.name}.csv") for t in traces]
    out = tmp_path / "phases.json"
    argv = ["--controller", "feedforward", "--set", "warmup_s=60,63", "--trace", *paths]
    assert es.main([*argv, "--warmup", "62", "--no-progress"]) == 2
    assert "not both" in capsys.readouterr().err
    assert es.main([*argv, "--json", str(out), "--no-progress"]) == 0
    text = capsys.readouterr().out
    doc = json.loads(out.read_text())
    rows = doc["rows"]
    assert [(r["warmup_s"], r["name"]) for r in rows] == [
        (60.0, "steady"),
        (60.0, "stop"),
        (63.0, "steady"),
        (63.0, "stop"),
    ]
    capacity = ts.trace_capacity(max(int((t.lanes == 0).sum()) for t in traces))
    runner = ff_runner  # eval.run's program at each (static) warm-up
    for row in rows:
        trace = next(t for t in traces if t.name == row["name"])
        params = replay.trace_params(trace, EnvConfig(warmup_s=row["warmup_s"]), capacity)
        want = replay.run_trace(runner, params, trace, 0, 0).metrics
        for key in ("products_packed", "products_lost", "boxes_entered", "lost_partial_boxes"):
            assert row[key] == want[key], (row["name"], row["warmup_s"], key)
    # The warm-up moves the boxes against the trace, so the phases differ...
    assert [r["products_packed"] for r in rows[:2]] != [r["products_packed"] for r in rows[2:]]
    # ... and the last line adds them up.
    assert "warm-up=swept" in text
    last = text.strip().splitlines()[-1].split()
    assert last[0] == "all" and int(last[1]) == doc["total"]["products_lost"]
    assert doc["total"]["products_lost"] == sum(r["products_lost"] for r in rows)
    assert doc["total"]["traces"] == 4


@pytest.mark.parametrize(
    "text, needle",
    [
        ("warmup_s=60.5", "whole multiple"),
        ("warmup_s=0", "whole multiple"),
        ("delta_s", "NAME=V1"),
        ("=1,2", "NAME=V1"),
        ("dt=0.1", "static"),
        ("history=10", "static"),
        ("event_prob=0.2", "randomisation range"),
        ("delta_s=a,b", "not a list of numbers"),
        ("delta_s=1,inf", "finite"),
        ("belt_colour=1", "unknown machine parameter; one of v_product"),
        ("robot_x=2.0", "not a scalar"),
        ("slots_per_layer=5.5", "whole number"),
        ("obs_matching=0,2", "a flag"),
    ],
)
def test_bad_set_is_refused(text, needle):
    with pytest.raises(ValueError, match=needle):
        es.parse_set(text)


def test_grid_is_the_product_and_refuses_a_name_twice():
    points = es.grid([("delta_s", [0.0, 8.0]), ("cycle_s", [0.6, 0.65, 0.7])])
    assert len(points) == 6 and points[1] == {"delta_s": 0.0, "cycle_s": 0.65}
    with pytest.raises(ValueError, match="twice"):
        es.grid([("delta_s", [0.0]), ("delta_s", [8.0])])


def test_cli_prints_the_grid_writes_json_and_plot(tmp_path, capsys):
    paths = [str(tmp_path / f"{t.name}.csv") for t in _traces(tmp_path)]
    out = tmp_path / "sweep.json"
    png = tmp_path / "sweep.png"
    argv = ["--controller", "feedforward", "--set", "delta_s=0,8", "--trace", *paths]
    argv += ["--json", str(out), "--plot", str(png), "--no-progress"]
    assert es.main(argv) == 0
    text = capsys.readouterr().out
    assert "delta_s" in text and "(4 lines)" in text
    doc = json.loads(out.read_text())
    assert [p["delta_s"] for p in doc["points"]] == [0.0, 8.0] and len(doc["rows"]) == 4
    assert png.stat().st_size > 0


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["--set", "delta_s=0", "--set", "gamma_s=0.5"], "whole number of control steps"),
        (["--set", "delta_s=0.5"], "whole number of control steps"),
        (["--set", "delta_s=8", "--chunk", "-1"], "--chunk"),
        (["--set", "delta_s=8", "--controller", "pid"], "unknown controller"),
    ],
)
def test_cli_refuses_bad_options(tmp_path, capsys, argv, needle):
    paths = [str(tmp_path / f"{t.name}.csv") for t in _traces(tmp_path)]
    assert es.main([*argv, "--trace", *paths, "--no-progress"]) == 2
    assert needle in capsys.readouterr().err


def test_by_folder_gives_each_folder_its_line_and_they_add_up(tmp_path, capsys):
    for t in _traces(tmp_path):  # one trace per folder
        (tmp_path / t.name).mkdir()
        (tmp_path / f"{t.name}.csv").rename(tmp_path / t.name / f"{t.name}.csv")
    paths = [str(tmp_path / n / f"{n}.csv") for n in ("steady", "stop")]
    out = tmp_path / "folders.json"
    argv = ["--controller", "constant", "--trace", *paths, "--by-folder", "--no-progress"]
    assert es.main([*argv, "--set", "delta_s=8,0", "--plot", str(tmp_path / "p.png")]) == 2
    assert "box-phase sweep only" in capsys.readouterr().err
    assert es.main([*argv, "--set", "warmup_s=60,63", "--json", str(out)]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    doc = json.loads(out.read_text())
    assert [p["folder"] for p in doc["points"]] == ["steady", "stop"]
    assert [ln.split()[0] for ln in lines[1:]] == ["folder", "steady", "stop", "all"]
    for point in doc["points"]:
        mine = [r for r in doc["rows"] if r["folder"] == point["folder"]]
        assert point["traces"] == 2 and point["products_lost"] == sum(
            r["products_lost"] for r in mine
        )
    assert sum(p["lost_partial_boxes"] for p in doc["points"]) == doc["total"]["lost_partial_boxes"]
    # Without box phases, a line per folder and grid point.
    assert es.main([*argv, "--set", "delta_s=8,0"]) == 0
    body = capsys.readouterr().out.strip().splitlines()[2:]
    assert [ln.split()[:2] for ln in body] == [
        ["steady", "8"],
        ["steady", "0"],
        ["stop", "8"],
        ["stop", "0"],
    ]


def test_box_phases_is_several_warmups_and_nothing_else_swept():
    assert es.box_phases([("warmup_s", [60.0, 61.0])])
    assert es.box_phases([("warmup_s", [60.0, 61.0]), ("delta_s", [0.0])])
    assert not es.box_phases([("warmup_s", [60.0]), ("delta_s", [0.0])])
    assert not es.box_phases([("warmup_s", [60.0, 61.0]), ("delta_s", [0.0, 8.0])])
    assert not es.box_phases([("delta_s", [0.0, 8.0])])


def test_several_controllers_in_one_sweep_equal_each_swept_alone(tmp_path, capsys):
    traces = _traces(tmp_path)
    paths = [str(tmp_path / f"{t.name}.csv") for t in traces]
    out = tmp_path / "multi.json"
    argv = ["--controller", "constant", "feedforward", "--trace", *paths, "--no-progress"]
    assert es.main([*argv, "--set", "delta_s=0,8", "--json", str(out)]) == 0
    text = capsys.readouterr().out.splitlines()
    assert "constant" in text[1] and "feedforward" in text[1]  # a block per controller
    assert text[2].count("all met") == 2 and len(text) == 3 + 2  # header, 2 grid points
    doc = json.loads(out.read_text())
    assert doc["controllers"] == ["constant", "feedforward"] and len(doc["rows"]) == 8
    alone = es.sweep(ec.parse("constant"), traces, es.grid([es.parse_set("delta_s=0,8")]), OPTS)
    mine = [r for r in doc["rows"] if r["controller"] == "constant"]
    ints = [k for k, v in alone[0].items() if isinstance(v, int) and not isinstance(v, bool)]
    assert len(ints) > 10
    for a, b in zip(alone, mine):
        assert {k: a[k] for k in ints} == {k: b[k] for k in ints}, a["name"]
    ff = [r for r in doc["rows"] if r["controller"] == "feedforward"]
    assert [r["products_lost"] for r in ff] != [r["products_lost"] for r in mine] or [
        r["lost_partial_boxes"] for r in ff
    ] != [r["lost_partial_boxes"] for r in mine]  # the blocks are not one controller twice
    # Without --set: a line per trace and the total, for each controller.
    assert es.main([*argv, "--controller", "constant", "constant"]) == 2
    assert "twice" in capsys.readouterr().err
