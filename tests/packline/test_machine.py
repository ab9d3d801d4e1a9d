"""Machine files: the loader's refusals (machine.md, "Other machines"), each naming the
file, the key and the reason; the derived defaults; the shipped machines."""

from __future__ import annotations

import tomllib

import pytest

from packline import machine as mc
from packline.config import EnvConfig, machine_config, make_params


def _reference_text() -> str:
    return (mc.MACHINES_DIR / "reference.toml").read_text()


def _raw() -> dict:
    return tomllib.loads(_reference_text())


def _refused(raw: dict, key: str, words: str):
    """The loader refuses ``raw`` naming the file, ``key`` and ``words`` of the reason."""
    with pytest.raises(mc.MachineError) as err:
        mc.parse_machine(raw, "bad.toml")
    message = str(err.value)
    assert message.startswith(f"bad.toml: {key}: "), message
    assert words in message, message
    return err.value


def test_shipped_machines_load_with_their_stated_delays():
    assert mc.machine_names() == ["reference", "tall", "tray", "wide"]
    want = {"reference": (8.0, 8.0), "tray": (3.0, 3.0), "wide": (13.0, 13.0), "tall": (13.0, 13.0)}
    for name, (delta, lead) in want.items():
        m = mc.load_machine(name)
        assert (m.delta_s, m.counter_lead_s) == (delta, lead), name
        raw = tomllib.loads(mc.machine_path(name).read_text())
        assert "delta_s" in raw["control"] and "counter_lead_s" in raw["product_belt"], name


def test_reference_file_is_the_reference_config():
    """The reference file's shapes are EnvConfig's defaults, its numbers make_params'."""
    cfg = machine_config("reference")
    assert cfg == EnvConfig()
    m = mc.load_machine("reference")
    assert (m.n_lanes, m.n_robots, m.n_layers, m.n_patterns) == (2, 4, 2, 2)
    assert abs(m.matched_speed - 0.1417) < 1e-4


def test_layouts_of_the_other_machines():
    got = {
        n: (m.n_lanes, m.n_robots, m.n_patterns, m.n_layers, m.slots_per_layer, m.pitch)
        for n in ("tray", "wide", "tall")
        for m in [mc.load_machine(n)]
    }
    assert got == {
        "tray": (1, 2, 2, 1, 6, 0.30),
        "wide": (3, 6, 3, 2, 6, 0.40),
        "tall": (2, 6, 2, 3, 4, 0.40),
    }
    assert mc.load_machine("wide").v_max == 0.40


def test_derived_values_equal_the_reference_files_explicit_ones():
    """Without the keys that have defaults, the reference derives the same numbers."""
    raw = _raw()
    for section, key in [
        ("product_belt", "counter_lead_s"),
        ("product_belt", "planning_x_m"),
        ("product_belt", "checkout_x_m"),
        ("boxes", "checkout_x_m"),
        ("control", "delta_s"),
    ]:
        del raw[section][key]
    del raw["capacities"]
    derived = mc.parse_machine(raw, "derived.toml")
    assert derived == mc.load_machine("reference")


def test_tray_delta_counts_the_transit_in_whole_ticks():
    """tray's transit is exactly 4.0 s (80 ticks): gamma + delta = 4, delta 3."""
    raw = tomllib.loads(mc.machine_path("tray").read_text())
    del raw["control"]["delta_s"]
    del raw["product_belt"]["counter_lead_s"]
    m = mc.parse_machine(raw, "tray.toml")
    assert (m.delta_s, m.counter_lead_s) == (3.0, 3.0)


def test_digest_ignores_comments_order_and_number_formatting():
    text = _reference_text().replace("pitch_m = 0.40", "pitch_m = 0.4000")
    text = "# another comment\n" + text
    a = mc.parse_machine(tomllib.loads(text), "a.toml")
    assert a.digest() == mc.load_machine("reference").digest()
    raw = _raw()
    raw["boxes"]["pitch_m"] = 0.41
    raw["boxes"]["checkout_x_m"] = 6.7
    assert mc.parse_machine(raw, "b.toml").digest() != a.digest()


def test_unknown_key_and_section():
    raw = _raw()
    raw["boxes"]["colour"] = "brown"
    _refused(raw, "boxes.colour", "unknown key")
    raw = _raw()
    raw["conveyor"] = {"speed_m_per_s": 1.0}
    _refused(raw, "conveyor", "unknown section")
    raw = _raw()
    raw["speed"] = 1.0
    _refused(raw, "speed", "unknown key")


def test_missing_key():
    raw = _raw()
    del raw["robots"]["cycle_s"]
    _refused(raw, "robots.cycle_s", "missing")
    raw = _raw()
    del raw["lanes"]
    _refused(raw, "lanes.count", "missing")


def test_wrong_unit():
    raw = _raw()
    raw["boxes"]["pitch_mm"] = raw["boxes"].pop("pitch_m") * 1000
    _refused(raw, "boxes.pitch_mm", "wrong unit: boxes.pitch_m is in m")
    raw = _raw()
    raw["product_belt"]["speed_mm_per_s"] = 500.0
    del raw["product_belt"]["speed_m_per_s"]
    _refused(raw, "product_belt.speed_mm_per_s", "wrong unit")


def test_implausible_value_for_the_unit():
    raw = _raw()
    raw["boxes"]["pitch_m"] = 400.0  # millimetres written as metres
    _refused(raw, "boxes.pitch_m", "outside the plausible")


def test_wrong_type():
    raw = _raw()
    raw["lanes"]["count"] = "two"
    _refused(raw, "lanes.count", "must be a number")
    raw = _raw()
    raw["boxes"]["layers"] = 2.5
    _refused(raw, "boxes.layers", "whole number")
    raw = _raw()
    raw["control"]["allow_uncommitted_plans"] = "yes"
    _refused(raw, "control.allow_uncommitted_plans", "true or false")
    raw = _raw()
    raw["robots"]["x_m"] = 2.5
    _refused(raw, "robots.x_m", "list")


def test_pattern_layer_pair_without_a_robot():
    raw = _raw()
    raw["robots"]["pattern"] = [0, 1, 0, 0]  # nobody serves pattern 1's top layer
    _refused(raw, "robots", "no robot serves pattern 1, layer 1")


def test_robot_lists_must_match():
    raw = _raw()
    raw["robots"]["layer"] = [0, 0, 1]
    _refused(raw, "robots.layer", "3 entries for 4 robots")
    raw = _raw()
    raw["robots"]["layer"] = [0, 0, 1, 2]
    _refused(raw, "robots.layer", "not below boxes.layers = 2")
    raw = _raw()
    raw["robots"]["x_m"] = [2.5, 4.9, 3.7, 6.1]
    _refused(raw, "robots.x_m", "increase")


def test_window_that_does_not_fit_the_belt():
    raw = _raw()
    raw["robots"]["place_half_m"] = 1.2  # R1's place window starts at 1.3 < box infeed 1.5
    _refused(raw, "robots.place_half_m", "does not fit the box belt")
    raw = _raw()
    raw["boxes"]["checkout_x_m"] = 6.5
    _refused(raw, "boxes.checkout_x_m", "cuts the last robot's place window")
    raw = _raw()
    raw["product_belt"]["checkout_x_m"] = 6.2
    _refused(raw, "product_belt.checkout_x_m", "cuts the last robot's pick window")


def test_robots_too_slow_for_the_nominal_inflow():
    raw = _raw()
    raw["robots"]["cycle_s"] = 0.85  # 70.6 picks/min against 1.1 x 67.5 needed
    _refused(raw, "robots.cycle_s", "under 1.1 x")
    raw["robots"]["cycle_s"] = 0.80  # 75/min: 1.11 x, accepted
    raw["robots"]["cycle_min_s"] = 0.5
    assert mc.parse_machine(raw, "ok.toml").cycle_s == 0.80


def test_short_delta_refused_unless_stated():
    raw = _raw()
    raw["control"]["delta_s"] = 7.0  # gamma + delta = 8 s < the 8.8-s transit
    _refused(raw, "control.delta_s", "allow_uncommitted_plans")
    raw["control"]["allow_uncommitted_plans"] = True
    assert mc.parse_machine(raw, "ok.toml").delta_s == 7.0


def test_whole_ticks_and_steps():
    raw = _raw()
    raw["product_belt"]["counter_lead_s"] = 8.03
    _refused(raw, "product_belt.counter_lead_s", "whole number of ticks")
    raw = _raw()
    raw["control"]["delta_s"] = 8.5
    _refused(raw, "control.delta_s", "whole number of control steps")


def test_capacities_checked_against_the_layout():
    raw = _raw()
    raw["capacities"]["commands"] = 8
    _refused(raw, "capacities.commands", "under (gamma + delta) / dk = 9")
    raw = _raw()
    raw["capacities"]["infeed"] = 20
    _refused(raw, "capacities.infeed", "too few")


def test_files_and_names(tmp_path):
    with pytest.raises(mc.MachineError, match="no such machine file"):
        mc.load_machine("nosuch")
    bad = tmp_path / "broken.toml"
    bad.write_text("[lanes\ncount = 2\n")
    with pytest.raises(mc.MachineError, match="broken.toml: toml: not valid TOML"):
        mc.load_machine(bad)
    mine = tmp_path / "mine.toml"
    mine.write_text(_reference_text().replace('name = "reference"', 'name = "mine"'))
    assert mc.load_machine(str(mine)).name == "mine"


def test_make_params_refuses_a_layout_override():
    with pytest.raises(ValueError, match="come from the machine file"):
        make_params(n_lanes=3)
    with pytest.raises(ValueError, match="differs from machine 'tray'"):
        make_params(EnvConfig(n_lanes=3), machine="tray")
