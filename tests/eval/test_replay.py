"""eval.replay: a suite in one compiled batch gives each trace's one-by-one replay."""

import numpy as np
import pytest

from eval import controller_specs as ec
from eval import replay
from eval import run as er
from packline import traces as tr


def _traces(tmp_path):
    """Two traces of different lengths (2 products/s a lane): 30 s steady, 45 s with lane 0
    stopped for 8 s."""
    out = []
    for name, end, stop in (("short", 30.0, (0.0, 0.0)), ("long", 45.0, (12.0, 20.0))):
        rows = []
        for i in range(int(end * 2)):
            t = 0.05 + 0.5 * i
            for lane in (0, 1):
                if not (lane == 0 and stop[0] <= t < stop[1]):
                    rows.append(f"{t + 0.1 * lane:.3f},{lane}")
        path = tmp_path / f"{name}.csv"
        path.write_text("time_s,lane\n" + "\n".join(rows) + "\n")
        out.append(tr.load_trace(path))
    return out


@pytest.mark.parametrize("controller", ["feedforward", "rl"])
def test_a_batched_suite_equals_each_trace_alone(tmp_path, controller):
    # The policy too, bit for bit: its lines run one at a time, each in the one-line
    # program (a vmapped batch rounds the network's products in another order).
    traces = _traces(tmp_path)
    spec = ec.parse(controller)
    batch = replay.evaluate(spec, traces, replay.ReplayOptions(batch=True))
    alone = replay.evaluate(spec, traces, replay.ReplayOptions(repeats=1))
    assert [r["replayed_s"] for r in batch.rows] == [30.0, 45.0]
    for b, a in zip(batch.rows, alone.rows):
        assert b["ms_per_sim_s"] is None and a["ms_per_sim_s"] > 0  # only alone is timed
        b, a = dict(b, ms_per_sim_s=None), dict(a, ms_per_sim_s=None)
        assert b == a
    for b, a in zip(batch.logs, alone.logs):
        assert b.keys() == a.keys()
        for key in b:
            if key == "warmup":
                for k in b[key]:
                    np.testing.assert_array_equal(b[key][k], a[key][k])
            else:
                assert b[key].shape == a[key].shape, key
                np.testing.assert_array_equal(b[key], a[key], err_msg=key)
    # The stop makes the traces differ, so the batch did not repeat one line.
    assert batch.rows[0]["products_detected"] != batch.rows[1]["products_detected"]


def test_a_batch_is_untimed(tmp_path, capsys):
    with pytest.raises(ValueError, match="untimed"):
        replay.ReplayOptions(batch=True, repeats=2)
    path = str(tmp_path / "t.csv")
    (tmp_path / "t.csv").write_text("time_s,lane\n0.1,0\n")
    assert er.main(["--trace", path, "--batch", "--repeats", "2", "--no-progress"]) == 2
    assert "not both" in capsys.readouterr().err
