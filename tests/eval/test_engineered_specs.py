"""The engineered controllers' specs: names, presets, parameters in the string, refusals."""

import pytest

from eval import controller_specs as ec
from eval import engineered_specs as es


@pytest.mark.parametrize(
    "spec, name, kind",
    [
        ("counterff:lp", "counterff:lp", "counterff:lp"),
        ("counterff:lp:rate=0.5:tau=30", "counterff:lp:tau=30:rate=0.5", "counterff:lp"),
        ("counterff:fb:kp=0.1", "counterff:fb:kp=0.1", "counterff:fb"),
        ("mpc", "mpc", "mpc"),
        ("mpc:horizon=46:candidates=8", "mpc:candidates=8:horizon=46", "mpc"),
        ("counterff", "counterff", "counterff"),
    ],
)
def test_specs_name_their_parameters_in_a_fixed_order(spec, name, kind):
    s = ec.parse(spec)
    assert (s.name, s.kind, s.delta_s, s.env_overrides) == (name, kind, None, {})


def test_a_bare_name_is_the_preset_and_a_parameter_overrides_it():
    for kind, preset in es.PRESETS.items():
        assert es.parse_values(kind)[3] == preset
    values = es.parse_values("counterff:fb:kp=0.3")[3]
    assert values == {**es.PRESETS["counterff:fb"], "kp": 0.3}


@pytest.mark.parametrize(
    "spec, needle",
    [
        ("counterff:lp:tau=x", "not a number"),
        ("counterff:lp:tau", "NAME=VALUE"),
        ("counterff:lp:kp=1", "NAME=VALUE"),
        ("counterff:lp:tau=1:tau=2", "twice"),
        ("counterff:lp:tau=nan", "out of range"),
        ("counterff:fb:kp=-1", "out of range"),
        ("mpc:candidates=3", "even"),
        ("mpc:horizon=2.5", "whole number"),
        ("counterff:xy", "unknown controller"),
        ("mpcx", "unknown controller"),
    ],
)
def test_bad_specs_are_refused_with_a_reason(spec, needle):
    with pytest.raises(ValueError, match=needle):
        ec.parse(spec)
