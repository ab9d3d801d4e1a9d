"""eval.commission: the plant and the controller as two processes, and its tables."""

import json
import subprocess
import sys

from eval import commission as ec
from packline import traces as tr
from packline.deploy import local
from packline.machine import MACHINES_DIR


def _row(name, boxes=30, empty=0, partial=0, lost=1, entered=32):
    return dict(name=name, boxes_out=boxes, boxes_entered=entered, lost_empty_boxes=empty,
                lost_partial_boxes=partial, products_lost=lost)  # fmt: skip


def test_compare_wants_equal_boxes_and_lost_within_one():
    """A box at the checkout's edge at the last tick may be out in one run only."""
    ref = {"scenarios": [_row("a"), _row("b"), _row("c")]}
    _, ok = ec.compare([_row("a", lost=2), _row("b", lost=0), _row("c", boxes=29)], ref)
    assert ok
    bads = (_row("a", lost=3), _row("a", partial=1), _row("a", boxes=28), _row("a", entered=31),
            _row("zz"))  # fmt: skip
    for bad in bads:
        text, ok = ec.compare([bad], ref)
        assert not ok and text.splitlines()[1].rstrip().endswith("x")


def test_commission_runs_plant_and_controller_as_processes(tmp_path):
    trace = local.truncated_trace(tr.suite_trace_paths("validation")[1], 25, tmp_path)
    out = tmp_path / "c.json"
    argv = [sys.executable, "-m", "eval.commission", "--trace", trace.path, "--json", str(out),
            "--log", str(tmp_path / "log"), "--timeout", "600"]  # fmt: skip
    run = subprocess.run(argv, capture_output=True, text=True, timeout=700)
    assert run.returncode == 0, run.stderr
    lines = run.stdout.splitlines()
    assert lines[0].startswith("commission ppo_default.msgpack over OPC UA (lockstep")
    assert "perf %" in lines[1] and "constraints" in lines[1]
    assert any(ln.split()[:3] == ["scenario", "policy", "fallback"] for ln in lines)
    (row,) = json.loads(out.read_text())["scenarios"]
    assert row["name"] == trace.name and row["products_detected"] == len(trace)
    assert row["policy_steps"] == row["replayed_s"] and row["fallback_steps"] == 0
    assert row["conservation_products"] == [0, 0] and "constraints_met" in row
    assert (tmp_path / "log" / f"{trace.name}.profile.csv").is_file()
    steps = (tmp_path / "log" / "controller.log").read_text().splitlines()
    assert len(steps) == row["policy_steps"] and steps[-1].endswith(" ok")
    # who may command: refused, counted, and the controller then took control
    at = lines.index("who may command the plant:")
    checks = lines[at + 2 : at + 10]
    assert len(checks) == 8 and all(ln.rstrip().endswith("yes") for ln in checks), checks
    assert row["refused_by_reason"] == {"anonymous": 1, "observer": 1, "control": 2}
    assert list(row["commanded_by"]) and row["lease_lapses"] == 0


def test_machine_picks_its_policy_traces_and_plant_and_refuses_another_layout(tmp_path, capsys):
    """--machine tray: ppo_tray.msgpack, tray's validation-kind set, the plant told; a
    policy of another layout, a bad machine or one without a shipped policy end with
    their message (exit 2) before any process starts."""
    args = ec.parser().parse_args(["--machine", "tray"])
    ec.resolve(args)
    assert args.policy.endswith("ppo_tray.msgpack") and args.machine_name == "tray"
    argv = ec.plant_argv(args, "opc.tcp://127.0.0.1:9", local.make_credentials(tmp_path), tmp_path)
    assert argv[argv.index("--machine") + 1] == "tray" and argv[-2:] == ["--suite", "validation"]
    assert ec._trace_names(args) == [f"scenario_{i}" for i in range(1, 8)]
    assert ec.main(["--machine", "tray", "--policy", str(local.shipped_policy())]) == 2
    err = capsys.readouterr().err
    assert "plant's machine 'tray' (reference vs tray): n_lanes 2 vs 1" in err
    assert ec.main(["--machine", "nowhere"]) == 2
    assert "nowhere: file: no such machine file" in capsys.readouterr().err
    mine = tmp_path / "mine.toml"
    text = (MACHINES_DIR / "tray.toml").read_text()
    mine.write_text(text.replace('name = "tray"', 'name = "mine"'))
    assert ec.main(["--machine", str(mine)]) == 2
    assert "no policy is shipped for machine 'mine': give --policy" in capsys.readouterr().err


def test_the_plant_is_told_the_policys_frame(tmp_path):
    """The plant's flags give the observation the policy was trained on: the shipped
    policy's frames end with the slot balance, the vision ablation's plant counts by
    vision (a plant without them is refused by the controller)."""
    creds = local.make_credentials(tmp_path)
    for name, source, balance in (("ppo_default", "counter", True),
                                  ("ppo_vision", "vision", False)):  # fmt: skip
        policy = local.shipped_policy().with_name(f"{name}.msgpack")
        args = ec.parser().parse_args(["--policy", str(policy)])
        ec.resolve(args)
        argv = ec.plant_argv(args, "opc.tcp://127.0.0.1:9", creds, tmp_path)
        assert argv[argv.index("--inflow-source") + 1] == source
        assert ("--obs-imbalance" in argv) is balance
        assert [argv[argv.index(f) + 1] for f in ("--gamma", "--delta", "--history")] == [
            "1.0", "8.0", "30"]  # fmt: skip
