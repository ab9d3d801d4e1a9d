"""Specs of the engineered controllers: ``counterff:lp``, ``counterff:fb`` and ``mpc``.

Each takes its parameters in the string as ``:NAME=VALUE`` pairs, any subset in any
order; a parameter left out is the preset's (``PRESETS``, tuned on the validation
set and a generator tuning set by ``results/tune_engineered.py``), so the bare name
is the preset:

* ``counterff:lp[:tau=S][:rate=X][:window=S]``: :func:`packline.engineered.low_pass`;
* ``counterff:fb[:kp=K][:ref=E][:tau=S][:rate=X][:window=S]``:
  :func:`packline.engineered.feedback`;
* ``mpc[:candidates=N][:horizon=S][:spread=V][:seg=S]``: :func:`packline.mpc.mpc`.

All run at ``counterff``'s planned delay (the machine's delta).
"""

from __future__ import annotations

from packline import engineered as eg
from packline import mpc

# name -> (lo, hi, whole number), per kind; the order is the canonical name's.
PARAMETERS = {
    "counterff:lp": {
        "tau": (0.0, 600.0, False),
        "rate": (0.0, 100.0, False),
        "window": (1.0, 10.0, True),
    },
    "counterff:fb": {
        "kp": (0.0, 10.0, False),
        "ref": (-500.0, 500.0, False),
        "tau": (0.0, 600.0, False),
        "rate": (0.0, 100.0, False),
        "window": (1.0, 10.0, True),
    },
    "mpc": {
        "candidates": (2.0, 256.0, True),
        "horizon": (1.0, 300.0, True),
        "spread": (0.0, 0.3, False),
        "seg": (1.0, 300.0, True),
    },
}

# The presets (the bare names): results/tune_engineered.py's choices.
PRESETS = {
    "counterff:lp": {"tau": 3.0, "rate": 0.1, "window": 10.0},
    "counterff:fb": {"kp": 0.005, "ref": 56.0, "tau": 3.0, "rate": 0.0, "window": 10.0},
    "mpc": {"candidates": 32.0, "horizon": 46.0, "spread": 0.005, "seg": 5.0},
}


def kind_of(spec: str) -> str | None:
    """The engineered kind ``spec`` names (``counterff:lp``, ...), or None."""
    for kind in PARAMETERS:
        if spec == kind or spec.startswith(kind + ":"):
            return kind
    return None


def parse_values(spec: str) -> tuple[str, str, dict, dict]:
    """``spec`` as (kind, canonical name, the values given, every value with the preset's).

    Raises:
        ValueError: not an engineered spec, an unknown or repeated parameter, or a
            value that is not a number in its range.
    """
    kind = kind_of(spec)
    if kind is None:
        raise ValueError(f"{spec!r} is not an engineered controller ({', '.join(PARAMETERS)})")
    allowed = PARAMETERS[kind]
    given: dict[str, float] = {}
    rest = spec[len(kind) :]
    for item in rest.split(":")[1:]:
        name, eq, text = item.partition("=")
        if not eq or name not in allowed:
            raise ValueError(
                f"{spec!r}: {item!r} is not NAME=VALUE with NAME one of {', '.join(allowed)}"
            )
        if name in given:
            raise ValueError(f"{spec!r}: {name} given twice")
        lo, hi, whole = allowed[name]
        try:
            value = float(text)
        except ValueError:
            raise ValueError(f"{spec!r}: {name}={text!r} is not a number") from None
        if not lo <= value <= hi:  # refuses NaN too
            raise ValueError(f"{spec!r}: {name}={value:g} is out of range [{lo:g}, {hi:g}]")
        if whole and value != round(value):
            raise ValueError(f"{spec!r}: {name}={value:g} must be a whole number")
        given[name] = value
    name = kind + "".join(f":{k}={given[k]:g}" for k in allowed if k in given)
    return kind, name, given, {**PRESETS[kind], **given}


def make(kind: str, values: dict):
    """The controller ``act(state, params)`` of ``kind`` with ``values`` (all of them).

    Raises:
        ValueError: values the controller refuses (an odd candidate count).
    """
    if kind == "counterff:lp":
        return eg.low_pass(values["tau"], values["rate"], values["window"])
    if kind == "counterff:fb":
        v = values
        return eg.feedback(v["kp"], v["ref"], v["tau"], v["rate"], v["window"])
    cfg = mpc.MPCConfig(
        candidates=int(values["candidates"]),
        horizon_s=values["horizon"],
        spread=values["spread"],
        seg_s=values["seg"],
    )
    return mpc.mpc(cfg)
