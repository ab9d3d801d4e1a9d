"""Controller specs that depend on the machine (the searched bound's seeds and delays).

Apart from ``test_profile_search.py``, whose module fixture patches the bound's seeds.
"""

import pytest

from eval import controller_specs as ec


@pytest.mark.parametrize(
    ("machine", "delta_s", "seeds"),
    [
        ("reference", 8.0, ["rl", "counterff", "oracle:6:1"]),
        ("tall", 13.0, ["rl", "counterff", "oracle:6:1"]),
        ("wide", None, ["counterff", "oracle:6:1"]),  # no policy shipped: the file's delta
    ],
)
def test_bound_follows_the_machine(machine, delta_s, seeds):
    """The bound starts from the machine's own policy, at its delays (not the reference's)."""
    spec = ec.parse("bound", machine=machine)
    specs = spec.inputs.args[1]
    assert [s.name for s in specs] == seeds
    assert spec.delta_s == delta_s
    if seeds[0] == "rl":
        assert specs[0].machine["name"] == machine
        assert spec.env_overrides == {"gamma_s": 1.0}
