"""A machine's observation spec and prior constants, read from its EnvParams."""

from __future__ import annotations

import json

import jax
import numpy as np

from packline import env
from packline.config import N_FEATURES
from packline.deploy.runtime import FEATURE_NAMES, PriorConstants, PriorF32, prior_action
from packline.deploy.spec import observation_spec, prior_constants
from tests.packline.deploy.test_runtime import POLICIES, validation_rollout

KEYS = {
    "feature_names", "feature_units", "history", "obs_dim", "gamma_s", "delta_s", "control_s",
    "inflow_window_s", "inflow_source", "obs_matching", "counter_lead_s", "lo", "hi",
    "missing_value", "prior",
}  # fmt: skip


def test_spec_of_the_reference_machine_is_json():
    params = env.make_params()
    spec = observation_spec(params)
    assert json.loads(json.dumps(spec)) == spec and set(spec) == KEYS
    assert spec["feature_names"] == list(FEATURE_NAMES) and len(FEATURE_NAMES) == N_FEATURES
    assert spec["obs_dim"] == env.obs_dim(params) == 300 and spec["history"] == 30
    assert (spec["gamma_s"], spec["delta_s"], spec["control_s"]) == (1.0, 8.0, 1.0)
    assert (spec["inflow_source"], spec["obs_matching"], spec["inflow_window_s"]) == (
        "counter",
        True,
        10.0,
    )
    f32 = [float(np.float32(x)) for x in (0.3, 5.2)]
    assert spec["lo"] == [0.0] * 7 + [-1.0] * 3
    assert spec["hi"] == [f32[0], f32[0], 200.0, 200.0, f32[1], 6.5, 6.5, 1.0, 1.0, 1.0]
    assert PriorConstants.from_dict(spec["prior"]) == prior_constants(params)


def test_spec_follows_the_machine():
    params = env.make_params(
        history=12, inflow_source="vision", obs_matching=False, gamma_s=2.0, delta_s=4.0,
        v_min=0.05, v_max=0.25, inflow_hi=180.0, box_pitch=0.5, slots_per_layer=4,
    )  # fmt: skip
    spec = observation_spec(params)
    assert (spec["history"], spec["obs_dim"], spec["inflow_source"]) == (12, 120, "vision")
    assert (spec["obs_matching"], spec["gamma_s"], spec["delta_s"]) == (False, 2.0, 4.0)
    assert spec["lo"][:2] == [float(np.float32(0.05))] * 2 and spec["hi"][2:4] == [180.0] * 2
    prior = prior_constants(params)
    assert prior == PriorConstants(
        v_min=float(np.float32(0.05)),
        v_max=float(np.float32(0.25)),
        inflow_hi=180.0,
        box_pitch=0.5,
        slots_per_layer=4,
        history=12,
    )
    assert spec["prior"] == prior.to_dict()


def _decode(obs: np.ndarray, spec: dict) -> np.ndarray:
    """The features in their units: [..., H * F] -> [..., H, F] (F = len(spec["lo"]):
    10 on the reference, 11 with the slot balance)."""
    lo, hi = np.array(spec["lo"]), np.array(spec["hi"])
    frames = obs.reshape(*obs.shape[:-1], -1, len(lo)).astype(np.float64)
    return lo + (frames + 1.0) * 0.5 * (hi - lo)


def test_the_bounds_decode_a_closed_loop_run():
    """What the names and bounds say holds on every observation of a validation run."""
    roll = validation_rollout(str(POLICIES["default"]))
    spec = observation_spec(roll.params)
    x = _decode(roll.obs, spec)[:, -1]  # the newest frame of each step
    speed = env.speed_of_action(np.clip(roll.actions, -1, 1), roll.params)
    # Matched: the newest frame's speed is the command just given, its previous one before it.
    np.testing.assert_allclose(x[1:, 0], np.asarray(speed)[:-1], atol=1e-6)
    np.testing.assert_allclose(x[2:, 1], np.asarray(speed)[:-2], atol=1e-6)
    per_window = x[:, 2:4] * spec["inflow_window_s"] / 60.0  # products counted in the window
    np.testing.assert_allclose(per_window, np.round(per_window), atol=1e-3)
    assert 15 < per_window.mean() < 30  # about 127 per min and lane
    flags = x[:, 7:10]  # (the slot balance, where the frame has it, comes after them)
    assert set(np.unique(flags)) <= {0.0, 1.0} and flags.max() == 1.0  # (all 1 on this trace)
    raw = roll.obs.reshape(len(roll.obs), spec["history"], -1)[:, -1]
    assert np.all(raw[:, 4:7][flags == 0.0] == spec["missing_value"])
    present = x[:, 4:7][flags == 1.0]
    assert present.min() >= 0.0 and present.max() <= max(spec["hi"][4:7]) + 1e-6


def test_prior_constants_give_feed_forward_action():
    """The runtime's prior of the spec's constants is the env's feed-forward action."""
    roll = validation_rollout(str(POLICIES["default"]))
    ours = prior_action(roll.obs, PriorF32.of(prior_constants(roll.params)))
    theirs = jax.jit(env.feed_forward_action)(roll.obs, roll.params)
    assert np.ptp(ours) > 0.05
    assert np.max(np.abs(ours - np.asarray(theirs))) <= 1e-6
