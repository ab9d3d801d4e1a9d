"""Controller specifications of the command line.

``baseline``, ``constant[:V]``, ``feedforward[:WINDOW_S]``, ``counterff``, ``rl[:PATH]``, and the
clairvoyant
reference ``oracle[:LEAD_S[:FACTOR]]`` (reads the trace ahead; see
:func:`packline.controllers.oracle`).
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable
from importlib import resources
from pathlib import Path

import jax.numpy as jnp

from eval import engineered_specs as es
from eval import profile_search
from eval.profile_log import read_profile
from packline import controllers as pc
from packline import env
from train.policy import load_policy

SHIPPED_POLICY = "ppo_default.msgpack"


@dataclasses.dataclass(frozen=True)
class ControllerSpec:
    """A controller and the env options it runs with.

    Attributes:
        name: label in tables (``baseline``, ``constant:0.142``, ``rl:PATH``).
        kind: ``baseline``, ``constant``, ``feedforward``, ``counterff``, ``rl`` or
            ``oracle``.
        make: builds ``act(state, params) -> action`` for given env params.
        delta_s: default planned delay (the baseline is part of the machine: 0; None:
            the machine file's, 8 s on the reference).
        env_overrides: env options the controller needs (a policy's training setup,
            a profile's delays).
        steps: the longest run it can drive (a profile's rows from t = 0), or None.
        inputs: for a controller that needs per-trace inputs (``bound``), the factory
            of :class:`eval.profile_search.BoundInputs`; else None.
    """

    name: str
    kind: str
    make: Callable
    delta_s: float | None
    env_overrides: dict
    steps: int | None = None  # control steps from t = 0 it can run (a profile's rows)
    # Per-trace inputs (the searched bound's profile): inputs(traces, log_len, opts) gives a
    # function (trace, params) -> {"inputs": array, row extras}; then make takes the inputs.
    inputs: Callable | None = None
    # A policy's machine record ({name, layout, sha256}); None: no layout of its own.
    machine: dict | None = None


def shipped_policy_path(machine: str = "reference") -> Path:
    """The policy shipped with the package for a shipped machine (``ppo_default.msgpack``
    for the reference line, ``ppo_NAME.msgpack`` for the others)."""
    name = SHIPPED_POLICY if machine == "reference" else f"ppo_{machine}.msgpack"
    return Path(str(resources.files("packline") / "data" / "policies" / name))


def require_shipped_policy(machine: str, instead: str) -> Path:
    """`shipped_policy_path`, refused with what to give `instead` where none is shipped."""
    path = shipped_policy_path(machine)
    if not path.is_file():
        raise ValueError(f"no policy is shipped for machine {machine!r}: give {instead}")
    return path


def parse(spec: str, machine: str = "reference") -> ControllerSpec:
    """Parse a controller spec: ``baseline``, ``constant[:V]``, ``feedforward[:WINDOW_S]``,
    ``rl[:PATH]``, ``oracle[:LEAD_S[:FACTOR]]`` or ``profile:FILE``.

    ``feedforward`` is the baseline's feed-forward without its slow-down, run with
    the planned delay: the vision's inflow (the paper's feature) alone.
    ``counterff`` is the same feed-forward of the infeed counter's count (the
    spec's inflow feature), run with the planned delay.
    ``feedforward:WINDOW_S`` counts only the newest WINDOW_S seconds of the line's
    detections (whole control steps, at most the 10-s inflow window).
    ``profile:FILE`` replays a speed profile open-loop (``eval.run --log`` writes
    one per trace; see :mod:`eval.profile_log`), with the delays it was recorded with.
    ``bound[:GENERATIONS[:POPULATION[:smooth]]]`` is the searched bound of each
    trace (:mod:`eval.profile_search`; ``smooth``: the smoothest profile found that
    meets the constraints, instead of the fewest losses), with the delays of
    ``machine``'s shipped policy (the machine file's where none is shipped), seeded
    from that policy.
    ``rl`` alone is the policy shipped for ``machine`` (a shipped machine's name).
    ``counterff:lp``, ``counterff:fb`` and ``mpc`` are the engineered controllers,
    their parameters in the string (:mod:`eval.engineered_specs`; bare: the presets).

    Raises:
        ValueError: for an unknown controller, a bad speed or lead, or a missing
            policy or profile file.
    """
    if es.kind_of(spec) is not None:
        return _engineered(spec)
    kind, _, arg = spec.partition(":")
    if kind == "baseline" and not arg:
        return ControllerSpec("baseline", "baseline", lambda p: pc.baseline(), 0.0, {})
    if kind == "constant":
        return _constant(arg)
    if kind == "feedforward":
        return _feed_forward(arg)
    if kind == "counterff" and not arg:
        return ControllerSpec(
            "counterff", "counterff", lambda p: pc.counter_feed_forward(), None, {}
        )
    if kind == "rl":
        if arg:
            return _rl(Path(arg))
        return _rl(require_shipped_policy(machine, "rl:FILE"), "rl")
    if kind == "oracle":
        return _oracle(arg)
    if kind == "profile":
        return _profile(arg)
    if kind == "bound":
        return _bound(arg, machine)
    raise ValueError(
        f"unknown controller {spec!r}: use baseline, constant[:SPEED_M_PER_S], "
        "feedforward[:WINDOW_S], counterff, counterff:lp[:tau=S][:rate=X][:window=S], "
        "counterff:fb[:kp=K][:ref=E][:tau=S][:rate=X][:window=S], mpc[:candidates=N][:horizon=S]"
        "[:spread=V][:seg=S], rl[:PATH], oracle[:LEAD_S[:FACTOR]], profile:FILE or "
        "bound[:GENERATIONS[:POPULATION[:smooth]]]"
    )


def _number(text: str, default: float, lo: float, hi: float, what: str) -> float:
    """``text`` as a float in [lo, hi] (``default`` when empty); ValueError naming ``what``."""
    try:
        x = float(text) if text else default
    except ValueError:
        raise ValueError(f"{what} {text!r} is not a number") from None
    if not lo <= x <= hi:  # also refuses NaN
        raise ValueError(f"{what} {x:g} is out of range [{lo:g}, {hi:g}]")
    return x


def _engineered(spec: str) -> ControllerSpec:
    """``counterff:lp``, ``counterff:fb`` or ``mpc`` with its parameters
    (:mod:`eval.engineered_specs`), at ``counterff``'s planned delay."""
    kind, name, _, values = es.parse_values(spec)
    es.make(kind, values)  # refuses bad values now, not at the first replay
    return ControllerSpec(name, kind, lambda p: es.make(kind, values), None, {})


def _oracle(arg: str) -> ControllerSpec:
    lead_arg, _, factor_arg = arg.partition(":")
    lead = _number(lead_arg, 8.0, 0.0, 60.0, "oracle lead [s]")
    factor = _number(factor_arg, 1.0, 0.5, 1.5, "oracle speed factor")
    name = f"oracle:{lead:g}" + (f":{factor:g}" if factor_arg else "")
    return ControllerSpec(name, "oracle", lambda p: pc.oracle(lead, factor=factor), None, {})


def _feed_forward(arg: str) -> ControllerSpec:
    if not arg:
        return ControllerSpec("feedforward", "feedforward", lambda p: pc.feed_forward(), None, {})
    window = _number(arg, 0.0, 0.0, 60.0, "feed-forward window [s]")
    # Whether the window is whole control steps of the inflow window is checked per params.
    return ControllerSpec(
        f"feedforward:{window:g}", "feedforward", lambda p: pc.feed_forward(window), None, {}
    )


def _constant(arg: str) -> ControllerSpec:
    if not arg:
        return ControllerSpec("constant", "constant", lambda p: pc.constant(p.v_nominal), None, {})
    speed = _number(arg, 0.0, 0.0, 10.0, "constant speed [m/s]")
    return ControllerSpec(f"constant:{speed:g}", "constant", lambda p: pc.constant(speed), None, {})


def _rl(path: Path, name: str | None = None) -> ControllerSpec:
    if not path.is_file():
        raise ValueError(f"policy file {path} not found")
    policy = load_policy(str(path))

    def make(params):
        def act(state, p):
            obs = env.observe(state, p)
            if policy.actor_state:  # a diagnostic policy that reads the hidden line
                obs = jnp.concatenate([obs, env.actor_extra(state, p)])
            return policy.act(obs, p)

        return act

    overrides = dict(policy.env_overrides)
    delta = overrides.get("delta_s")
    delta = None if delta is None else float(delta)
    label = name or f"rl:{path}"
    return ControllerSpec(label, "rl", make, delta, overrides, machine=policy.machine)


def _profile(arg: str) -> ControllerSpec:
    if not arg:
        raise ValueError("profile needs a file: profile:FILE (a CSV as eval.run --log writes)")
    prof = read_profile(arg)
    values = jnp.asarray(prof.values)
    last = values.shape[0] - 1

    def make(params):
        def act(state, p):
            v = values[jnp.clip(state.step, 0, last)]
            return env.action_of_speed(v, p) if prof.is_speed else v

        return act

    opts = prof.options
    over = {k: float(opts[k]) for k in ("gamma_s",) if k in opts}
    delta = float(opts["delta_s"]) if "delta_s" in opts else None
    return ControllerSpec(f"profile:{arg}", "profile", make, delta, over, steps=last + 1)


def _bound(arg: str, machine: str = "reference") -> ControllerSpec:
    """The searched bound on ``machine``: seeded from its shipped policy (where one is
    shipped), ``counterff`` and the oracle, run with that policy's delays (else the
    machine file's)."""
    gens_arg, _, rest = arg.partition(":")
    pop_arg, _, objective = rest.partition(":")
    default = profile_search.SearchConfig()
    gens = int(_number(gens_arg, default.generations, 0, 200, "bound generations"))
    pop = int(_number(pop_arg, default.population, 8, 1024, "bound population"))
    cfg = profile_search.SearchConfig(
        generations=gens, population=pop, elites=max(2, pop // 8),
        objective=objective or default.objective,
    )  # fmt: skip
    has_policy = shipped_policy_path(machine).is_file()  # not on wide
    names = profile_search.DEFAULT_SEEDS
    names += profile_search.SMOOTH_SEEDS if cfg.objective == "smooth" else ()
    names = [n for n in names if has_policy or n != "rl"]
    shipped = parse("rl", machine) if has_policy else None  # the bound runs with its delays
    seeds = [shipped if n == "rl" else parse(n, machine) for n in names]  # one load of it
    over = {k: v for k, v in (shipped.env_overrides if shipped else {}).items() if k == "gamma_s"}
    delta = shipped.delta_s if shipped else None

    def make(params, actions):
        last = actions.shape[0] - 1

        def act(state, p):
            return actions[jnp.clip(state.step, 0, last)]

        return act

    name = "bound" + (f":{arg}" if arg else "")
    inputs = functools.partial(profile_search.BoundInputs, cfg, seeds)
    return ControllerSpec(name, "bound", make, delta, over, inputs=inputs)
