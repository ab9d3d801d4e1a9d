"""eval.compare: the lexicographic order of runs on each trace."""

import json

import pytest

from eval import compare as ecmp


def _run(path, controller, rows):
    keys = ("lost_empty_boxes", "lost_partial_boxes", "products_lost", "mean_abs_accel")
    scen = [dict(zip(keys, r[1:5]), name=r[0], controller=controller, accel_ok=r[5]) for r in rows]
    path.write_text(json.dumps({"scenarios": scen, "summary": {}}))
    return str(path)


def test_boxes_come_first_then_lost_then_smoothness(tmp_path, capsys):
    a = _run(tmp_path / "a.json", "a", [("t1", 0, 1, 0, 0.001, True), ("t2", 0, 0, 5, 0.002, True)])
    b = _run(
        tmp_path / "b.json", "b", [("t1", 0, 0, 9, 0.003, True), ("t2", 0, 0, 5, 0.001, False)]
    )
    assert ecmp.main([a, b, "--json", str(tmp_path / "o.json")]) == 0
    out = capsys.readouterr().out
    assert "0/9/3.00 [1]" in out and "1/0/1.00 [2]" in out and "a>amax" in out
    lines = json.loads((tmp_path / "o.json").read_text())
    assert [ln["place"] for ln in lines] == [{"a": 2, "b": 1}, {"a": 2, "b": 1}]
    assert out.splitlines()[-1].split() == ["first", "on", "0", "2"]


def test_bad_or_twice_given_files_are_refused(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{}")
    with pytest.raises(SystemExit, match="not an eval.run --json file"):
        ecmp.main([str(bad)])
    a = _run(tmp_path / "a.json", "a", [("t1", 0, 0, 0, 0.0, True)])
    with pytest.raises(SystemExit, match="given twice"):
        ecmp.main([a, a])


def test_runs_of_two_machines_are_not_ranked_together(tmp_path):
    a = _run(tmp_path / "a.json", "a", [("t1", 0, 0, 0, 0.0, True)])
    b = tmp_path / "b.json"
    doc = json.loads(open(a).read())
    doc["scenarios"][0].update(controller="b", machine="tray")
    b.write_text(json.dumps(doc))
    with pytest.raises(SystemExit, match="a run of machine 'tray'"):
        ecmp.main([a, str(b)])
    with pytest.raises(SystemExit, match="not 'reference'"):
        ecmp.main([str(b), "--machine", "reference"])
    assert ecmp.main([str(b), "--machine", "tray"]) == 0
    assert ecmp.main([a, "--machine", "nosuch"]) == 2
