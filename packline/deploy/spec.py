"""What a machine publishes for a hosted policy: its observation spec and prior constants.

Built from the machine's :class:`~packline.config.EnvParams` (this module imports JAX;
the policy runtime, :mod:`packline.deploy.runtime`, does not): the plant computes the
observation of :mod:`packline.observation` and sends this spec once, and the runtime's
``PolicyRuntime.check_spec`` refuses a policy trained on another observation.
"""

from __future__ import annotations

from typing import Any

import jax.numpy as jnp

from packline.config import EnvParams
from packline.deploy.runtime import PriorConstants, feature_names


def feature_units(n_lanes: int, slot_balance: bool = False) -> tuple[str, ...]:
    """Units of ``feature_names(n_lanes, slot_balance)`` (before the [-1, 1] mapping)."""
    balance = ("boxes",) if slot_balance else ()
    return ("m/s", "m/s", *("products/min",) * n_lanes, "m", "m", "m", "1", "1", "1", *balance)


FEATURE_UNITS = feature_units(2)  # the reference line's frame


def prior_constants(params: EnvParams) -> PriorConstants:
    """The constants ``packline.env.feed_forward_action`` reads, from the machine's params.

    Args:
        params: concrete (not traced) machine parameters.

    Returns:
        v_min, v_max, inflow_hi, box_pitch, slots_per_layer, history, n_features,
        n_lanes and n_layers, the float fields exactly the float32 values of ``params``.
    """
    cfg = params.cfg
    return PriorConstants(
        v_min=float(params.v_min),
        v_max=float(params.v_max),
        inflow_hi=float(params.inflow_hi),
        box_pitch=float(params.box_pitch),
        slots_per_layer=int(params.slots_per_layer),
        history=int(cfg.history),
        n_features=int(cfg.n_features),
        n_lanes=int(cfg.n_lanes),
        n_layers=int(cfg.n_layers),
        slot_balance=bool(cfg.obs_imbalance),
    )


def feature_bounds(params: EnvParams) -> tuple[list[float], list[float]]:
    """The per-feature (lo, hi) of ``observation.frame``'s 2 (x - lo) / (hi - lo) - 1.

    The presence flags are not mapped: their (lo, hi) is (-1, 1), the identity.

    Returns:
        (lo, hi), each ``cfg.n_features`` floats (10 on the reference) in the order of
        ``feature_names(cfg.n_lanes)``.
    """
    v_hi = jnp.maximum(params.v_max, params.v_min + 1e-6)  # as observation.frame
    box_span = params.box_checkout_x - params.box_infeed_x
    pairs = [
        (params.v_min, v_hi),
        (params.v_min, v_hi),
        *[(0.0, params.inflow_hi)] * params.cfg.n_lanes,
        (0.0, box_span),
        (0.0, params.product_checkout_x),
        (0.0, params.product_checkout_x),
        (-1.0, 1.0),
        (-1.0, 1.0),
        (-1.0, 1.0),
        *[(-1.0, 1.0)] * int(params.cfg.obs_imbalance),  # the slot balance: not mapped
    ]
    return [float(lo) for lo, _ in pairs], [float(hi) for _, hi in pairs]


def observation_spec(params: EnvParams) -> dict[str, Any]:
    """The observation a machine with ``params`` publishes, as a JSON-able dict.

    Args:
        params: concrete machine parameters.

    Returns:
        feature_names (8 + one per lane a frame: 10 on the reference), feature_units,
        history (frames, oldest first), obs_dim (history * features), gamma_s, delta_s,
        control_s, inflow_window_s, inflow_source ("counter" or "vision"),
        obs_matching, counter_lead_s, lo and hi (a float per feature: the mapping
        bounds), missing_value (a missing item's distance feature, with its flag 0) and
        prior (``PriorConstants.to_dict()``); with ``cfg.obs_imbalance`` also
        ``obs_imbalance`` (true) and the frame's last feature ``slot_balance``. The
        layout is published beside it (``packline.machine.Machine.record``, the address
        space's ``Layout`` nodes).
    """
    cfg = params.cfg
    lo, hi = feature_bounds(params)
    balance = bool(cfg.obs_imbalance)
    spec = {
        "feature_names": list(feature_names(cfg.n_lanes, balance)),
        "feature_units": list(feature_units(cfg.n_lanes, balance)),
        "history": int(cfg.history),
        "obs_dim": int(cfg.history) * int(cfg.n_features),
        "gamma_s": float(params.gamma_s),
        "delta_s": float(params.delta_s),
        "control_s": float(cfg.control_s),
        "inflow_window_s": float(cfg.inflow_window_s),
        "inflow_source": str(cfg.inflow_source),
        "obs_matching": bool(params.obs_matching),
        "counter_lead_s": float(params.counter_lead_s),
        "lo": lo,
        "hi": hi,
        "missing_value": 1.0,
        "prior": prior_constants(params).to_dict(),
    }
    if balance:  # a spec without the slot balance is what it was before the option
        spec["obs_imbalance"] = True
    return spec
