"""The figure command: a PNG for several controllers, refusals, legend = eval.run's numbers."""

import contextlib
import io
import json
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from eval import controller_specs as ec
from eval import plots, replay
from eval import run as er
from packline import env
from packline import traces as tr
from train.policy import load_policy

SECONDS = 90.0
# A belt too fast for the inflow: boxes leave partly filled, so the loss panels have marks.
FAST = "constant:0.2"
# Options other than the defaults, so that the test sees them reach eval.run.
OPTIONS = ["--seed", "1", "--warmup", "62"]


@pytest.fixture(scope="module")
def short_trace(tmp_path_factory) -> Path:
    """The first 90 s of scenario_1, written as a CSV trace."""
    src = resources.files("packline") / "data" / "validation" / "scenario_1.csv"
    lines = Path(str(src)).read_text().splitlines()
    keep = [ln for ln in lines[1:] if float(ln.split(",")[0]) < SECONDS]
    path = tmp_path_factory.mktemp("trace") / "short.csv"
    path.write_text("\n".join([lines[0], *keep]) + "\n")
    return path


@pytest.fixture(scope="module")
def plotted(short_trace, tmp_path_factory):
    """``python -m eval.plots`` on the short trace with two controllers: (png, stdout)."""
    png = tmp_path_factory.mktemp("fig") / "fig.png"
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = plots.main(
            [str(short_trace), "--controller", "baseline", FAST, "--out", str(png), *OPTIONS]
            + ["--no-progress"]
        )
    assert rc == 0
    return png, out.getvalue().splitlines()


def test_plot_writes_a_png_for_two_controllers(plotted):
    png, lines = plotted
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 20_000
    assert lines[0].startswith("baseline: performance ") and lines[1].startswith(f"{FAST}: ")
    assert lines[-1] == f"wrote {png}"


def test_legend_numbers_are_eval_runs(plotted, short_trace, tmp_path):
    out = tmp_path / "run.json"
    argv = ["--controller", FAST, "--trace", str(short_trace), "--json", str(out), *OPTIONS]
    with contextlib.redirect_stdout(io.StringIO()):
        assert er.main([*argv, "--repeats", "0", "--no-progress"]) == 0
    (row,) = json.loads(out.read_text())["scenarios"]
    assert (row["seed"], row["warmup_s"]) == (1, 62.0)
    assert row["lost_partial_boxes"] + row["lost_empty_boxes"] > 0  # the marks are exercised
    assert plots.legend_label(row) == plotted[1][1]


def test_loss_events_add_up_to_the_cumulative_log():
    log = {
        "lost": np.array([0, 0, 2, 2, 3, 3], float),
        "partial": np.array([0, 1, 1, 1, 1, 2], float),
        "empty": np.zeros(6),
    }
    events = plots.loss_events(log)
    assert events == [(2, "partial", 1), (3, "lost", 2), (5, "lost", 1), (6, "partial", 1)]
    for key in ("lost", "partial", "empty"):
        assert sum(n for _, k, n in events if k == key) == log[key][-1]


def test_speed_plot_of_logs_alone(tmp_path):
    t = np.arange(50, dtype=float)
    log = dict(
        command=0.14 + 0.01 * np.sin(t),
        speed=0.14 + 0.01 * np.sin(t),
        inflow0=np.full(50, 2.0),
        inflow1=np.full(50, 2.0),
        lost=(t > 20).astype(float),
        partial=np.zeros(50),
        empty=(t > 40).astype(float),
    )
    path = plots.speed_plot("logs", {"a": log, "b": log}, tmp_path / "s.png")
    assert path.stat().st_size > 10_000
    # products/min over a window cut at the ends: 2 per second is 120/min everywhere
    assert np.allclose(plots.moving_rate(log["inflow0"], 10), 120.0)


@pytest.mark.parametrize(
    "argv, needle",
    [
        (["{trace}", "--controller", "baseline", "pid"], "unknown controller 'pid'"),
        (["{trace}", "--controller", "rl:/no/such.msgpack"], "not found"),
        (["no_such_trace", "--controller", "baseline"], "no_such_trace"),
        (["{bad}", "--controller", "baseline"], "bad.csv, line 3"),
        (["{trace}", "--controller", "baseline", "--seconds", "0"], "--seconds"),
    ],
)
def test_bad_input_exits_2_with_one_line(argv, needle, short_trace, tmp_path, capsys):
    bad = tmp_path / "bad.csv"
    bad.write_text("time_s,lane\n0.1,0\nabc,1\n")
    argv = [a.format(trace=short_trace, bad=bad) for a in argv]
    assert plots.main([*argv, "--out", str(tmp_path / "x.png"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: ") and needle in err and "\n" not in err
    assert not (tmp_path / "x.png").exists()


def test_trace_names_and_heads(tmp_path):
    assert plots.resolve_trace("scenario_3") == tr.suite_trace_paths("validation")[2]
    assert plots.resolve_trace("stoppage_1") == tr.suite_trace_paths("stoppages")[0]
    head = replay.head(tr.load_trace(plots.resolve_trace("scenario_3")), 30.0)
    full = tr.load_trace(tr.suite_trace_paths("validation")[2])
    n = int((full.times_s < 30.0).sum())
    assert head.name == "scenario_3" and len(head) == n > 100
    assert np.array_equal(head.times_s, full.times_s[:n])
    assert np.array_equal(head.lanes, full.lanes[:n])


def test_feature_response_sets_one_feature(tmp_path):
    """The shipped policy's frame: ten features and the slot balance (11)."""
    policy = load_policy(str(ec.shipped_policy_path()))
    params = env.make_params(**policy.env_overrides)
    nf = params.cfg.n_features
    assert nf == 11 and plots.feature_labels(params)[-1] == plots.BALANCE
    rng = np.random.default_rng(0)
    obs = rng.uniform(-0.5, 0.5, (2, policy.actor_dim)).astype(np.float32)
    obs[:, 2::nf] = 0.0  # lane 0's inflow in every frame: on the sweep's grid (0 is point 20)
    obs[:, 10::nf] = 4.5  # the balance in boxes: the steady line's, the sweep's point 20
    resp = plots.feature_response(policy, obs, params, points=41)
    assert resp.newest.shape == resp.every.shape == (2, nf, 41)
    assert resp.values[2, 20] == 0.0 and np.allclose(resp.values[8], np.linspace(0, 1, 41))
    assert resp.values[10, 20] == 4.5 and np.allclose(resp.recorded[:, 10], 4.5)
    assert np.allclose(resp.newest[:, 10, 20], resp.chosen, atol=1e-6)
    # the prior feeds back on the balance: more free slots than products, a slower belt
    assert np.all(np.diff(resp.prior[:, 10], axis=-1) < 0)
    # setting a feature to the value it holds gives back the command the policy chose
    assert np.allclose(resp.newest[:, 2, 20], resp.chosen, atol=1e-6)
    assert np.allclose(resp.every[:, 2, 20], resp.chosen, atol=1e-6)
    # the newest inflow feeds the feed-forward prior: more inflow, a faster belt
    assert np.all(resp.newest[:, 2, -1] > resp.newest[:, 2, 0] + 0.01)
    # the feed-forward reads the inflow (the newest frame's 1/prior_frames of it), rising
    # with the newest frame's
    frames = policy.prior_frames
    assert np.all(np.diff(resp.prior[:, 2], axis=-1) >= 0)
    assert np.ptp(resp.prior[:, 2]) * frames > 0.05
    if frames > 1:  # one frame of five moves a fifth (0.03 m/s here, 0.16 for the newest alone)
        assert np.ptp(resp.prior[:, 2]) < 0.05
    assert np.all(np.ptp(resp.prior[:, [0, 1, 4, 5, 6, 7, 8, 9]], axis=-1) == 0)
    assert np.allclose(resp.recorded[:, 2], 0.0) and np.allclose(resp.recorded[:, 5], obs[:, 324])
    out = plots.response_plot(resp, [10, 20], tmp_path / "response.png")
    assert out.stat().st_size > 10_000


def test_feature_response_refuses_a_frame_it_does_not_sweep():
    from packline import env as packline_env

    p = packline_env.make_params(machine="wide")
    with pytest.raises(ValueError, match="frame of 10 features; this line's frame has 11"):
        plots.feature_response(None, np.zeros((1, 330), np.float32), p)
