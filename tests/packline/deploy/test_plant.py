"""The plant's address space and command line, without serving (no compilation)."""

import json
from pathlib import Path

import numpy as np
import pytest
from asyncua import ua

from packline import env
from packline.deploy import __main__ as cli
from packline.deploy import address_space as asp
from packline.deploy import spec as dspec

DOCS = Path(__file__).resolve().parents[3] / "docs" / "deploy.md"
VT = ua.VariantType


def _var(vtype, length=None):
    return asp.TypedVariable(None, None, asp.VarDef("X/Y", vtype, asp.ONE, "test", length))


@pytest.mark.parametrize(
    "vtype, value",
    [
        (VT.Double, 1),  # an int is not silently a Double
        (VT.Double, "0.1"),
        (VT.Int32, 1.0),
        (VT.Int32, True),
        (VT.Int32, 2**31),
        (VT.Int64, np.float32(3)),
        (VT.Float, 0.1),  # not a float32 value: it would be rounded
        (VT.Boolean, 1),
        (VT.String, b"bytes"),
    ],
)
def test_a_value_of_another_type_is_refused_not_coerced(vtype, value):
    with pytest.raises(TypeError):
        _var(vtype).variant(value)


def test_values_of_the_declared_type_keep_it():
    assert _var(VT.Int32).variant(np.int32(7)) == ua.Variant(7, VT.Int32)
    assert _var(VT.Int64).variant(2**40).VariantType == VT.Int64
    assert _var(VT.Float).variant(np.float32(0.1)).Value == float(np.float32(0.1))
    assert _var(VT.Double).variant(np.float32(0.5)).VariantType == VT.Double
    obs = np.linspace(-1, 1, 5, dtype=np.float32)
    v = _var(VT.Float, 5).variant(obs)
    assert v.VariantType == VT.Float and v.Value == obs.tolist()
    for bad in (obs.astype(np.float64), obs[:4], list(obs[:4])):
        with pytest.raises(TypeError):
            _var(VT.Float, 5).variant(bad)


def test_units_are_unece_codes():
    assert asp.M_PER_S.unit_id == 5067859  # "MTS", as OPC UA's EUInformation spells it
    assert asp.PACKAGES_PER_MIN.eu().DisplayName.Text == "packages/min"
    assert all(d.unit.code for d in asp.VARIABLES)


def test_every_spec_entry_gets_a_typed_node():
    spec = dspec.observation_spec(env.make_params())
    got = {d.path: (d.vtype, d.length) for d, _ in asp.spec_variables(spec)}
    base = "Control/ObservationSpec/"
    assert got[base + "FeatureNames"] == (VT.String, 10)
    assert got[base + "Lo"] == (VT.Double, 10) and got[base + "History"] == (VT.Int32, None)
    assert got[base + "ObsMatching"] == (VT.Boolean, None)
    assert got[base + "InflowSource"] == (VT.String, None)
    assert got[base + "Prior/VMax"] == (VT.Double, None)
    assert got[base + "Prior/SlotsPerLayer"] == (VT.Int32, None)
    assert len(got) == sum(len(v) if isinstance(v, dict) else 1 for v in spec.values())


def test_the_guide_shows_the_address_space_table():
    text = DOCS.read_text()
    for row in asp.markdown_table().splitlines()[2:]:
        assert row in text, row


@pytest.mark.parametrize(
    "argv",
    [
        ["plant", "--suite", "validation", "--clock", "realtime:0"],
        ["plant", "--suite", "validation", "--clock", "fast"],
        ["plant", "--suite", "validation", "--deadline", "-1"],
        ["plant"],  # a trace or a suite is needed
        ["controller", "--policy", "p", "--password", "secret"],  # no such option
    ],
)
def test_bad_command_lines_are_refused(argv):
    with pytest.raises(SystemExit) as exc:
        cli.main(argv)
    assert exc.value.code == 2


def test_the_address_space_publishes_trays_layout_and_its_lanes_features():
    """tray: one inflow feature a frame (9 bounds, 9 names), its prior of one lane and
    one layer, and the Layout nodes of its record, each typed."""
    from packline.machine import load_machine

    tray = load_machine("tray")
    spec = dspec.observation_spec(env.make_params(machine="tray"))
    got = {d.path: (d.vtype, d.length, v) for d, v in asp.spec_variables(spec)}
    base = "Control/ObservationSpec/"
    assert got[base + "FeatureNames"][:2] == (VT.String, 9)
    assert got[base + "FeatureNames"][2][1:4] == ["box_belt_speed_prev", "inflow_lane0",
                                                  "empty_box_to_checkout"]  # fmt: skip
    assert got[base + "Lo"][:2] == (VT.Double, 9) and got[base + "ObsDim"][2] == 270
    assert got[base + "Prior/NLanes"][2] == 1 and got[base + "Prior/NLayers"][2] == 1
    layout = {d.path: (d.vtype, d.length, v) for d, v in asp.layout_variables(tray.record())}
    assert layout["Layout/MachineName"] == (VT.String, None, "tray")
    assert layout["Layout/MachineSha256"][2] == tray.digest()
    assert layout["Layout/Lanes"] == (VT.Int32, None, 1)
    assert layout["Layout/Robots"][2] == 2 and layout["Layout/Layers"][2] == 1
    assert layout["Layout/Patterns"][2] == 2 and layout["Layout/SlotsPerLayer"][2] == 6
    assert layout["Layout/RobotLayer"] == (VT.Int32, 2, [0, 0])
    assert layout["Layout/RobotPattern"] == (VT.Int32, 2, [0, 1])
    assert json.loads(layout["Layout/Json"][2]) == tray.record()
    for d, value in asp.layout_variables(tray.record()):
        asp.TypedVariable(None, None, d).variant(value)  # each value is of its declared type
    assert set(layout) == {path for path, *_ in asp.LAYOUT}


def test_a_bad_machine_ends_the_plant_with_its_message(capsys, tmp_path):
    assert cli.main(["plant", "--suite", "validation", "--machine", "nowhere"]) == 2
    assert "nowhere: file: no such machine file" in capsys.readouterr().err
    bad = tmp_path / "m.toml"
    bad.write_text((Path(asp.__file__).parents[1] / "machines" / "tray.toml").read_text()
                   .replace("pitch_m = 0.30", "pitch_mm = 300"))  # fmt: skip
    assert cli.main(["plant", "--suite", "validation", "--machine", str(bad)]) == 2
    assert "boxes.pitch_mm: wrong unit" in capsys.readouterr().err


def test_a_plant_with_the_slot_balance_publishes_it_and_its_flag():
    """``--obs-imbalance``: eleven features a frame, the last the slot balance (unmapped:
    bounds -1, 1), the spec's flag and the prior's, each a typed node; the default plant's
    spec has neither (what it published before the option)."""
    from packline.deploy.plant import MachineOptions

    options = MachineOptions(obs_imbalance=True)
    assert options.config().n_features == 11
    spec = dspec.observation_spec(env.make_params(cfg=options.config(), **options.overrides()))
    got = {d.path: (d.vtype, d.length, v) for d, v in asp.spec_variables(spec)}
    base = "Control/ObservationSpec/"
    assert (
        got[base + "FeatureNames"][1] == 11 and got[base + "FeatureNames"][2][-1] == "slot_balance"
    )
    assert got[base + "FeatureUnits"][2][-1] == "boxes"
    assert got[base + "Lo"][2][-1] == -1.0 and got[base + "Hi"][2][-1] == 1.0
    assert got[base + "ObsImbalance"] == (VT.Boolean, None, True)
    assert got[base + "Prior/SlotBalance"] == (VT.Boolean, None, True)
    assert got[base + "ObsDim"][2] == 330
    plain = dspec.observation_spec(env.make_params())
    assert "obs_imbalance" not in plain and "slot_balance" not in plain["prior"]
    args = cli.parser().parse_args(["plant", "--suite", "validation", "--obs-imbalance"])
    assert args.obs_imbalance is True
    assert cli.parser().parse_args(["plant", "--suite", "validation"]).obs_imbalance is False
