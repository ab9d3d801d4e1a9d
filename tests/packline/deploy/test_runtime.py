"""The numpy policy runtime: no JAX, the same actions as ``Policy.act``, clear refusals."""

from __future__ import annotations

import dataclasses
import functools
import json
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest
from flax import serialization

import packline
from packline import env
from packline import trace_scenario as ts
from packline.config import N_FEATURES, EnvConfig
from packline.deploy import runtime as rt
from packline.deploy.runtime import PolicyRuntime, PriorConstants
from packline.deploy.spec import observation_spec, prior_constants
from packline.traces import load_trace

ROOT = Path(__file__).resolve().parents[3]
DATA = Path(packline.__file__).parent / "data"
POLICIES = {
    "default": DATA / "policies" / "ppo_default.msgpack",
    "vision": DATA / "policies" / "ppo_vision.msgpack",
}
SCENARIO_1 = DATA / "validation" / "scenario_1.csv"
HEAVY = ("jax", "jaxlib", "flax", "train", "eval")


@dataclasses.dataclass(frozen=True)
class Rollout:
    """A policy's closed-loop run of a validation trace, for parity checks.

    Attributes:
        obs: float32 [N, D] the observation at each control step, before acting.
        actions: float32 [N] ``Policy.act`` of each, computed in the jitted loop.
        params: the trace's env params (the policy's env overrides applied).
        prior: ``prior_constants(params)``.
    """

    obs: np.ndarray
    actions: np.ndarray
    params: object
    prior: PriorConstants


@functools.partial(jax.jit, static_argnames="n")
def _closed_loop(policy, params, key, n: int):
    """Reset, then ``n`` steps of ``policy``'s own actions: (obs [n, D], actions [n])."""

    def body(state, _):
        obs = env.observe(state, params)
        action = policy.act(obs, params)
        return env.step(state, action, params)[0], (obs, action)

    _, (obs, actions) = jax.lax.scan(body, env.reset(key, params), None, length=n)
    return obs, actions


@functools.cache
def validation_rollout(policy_path: str, trace_path: str = str(SCENARIO_1)) -> Rollout:
    """Runs ``policy_path`` on a whole validation trace as ``eval`` does (cached).

    Args:
        policy_path: a policy file.
        trace_path: a trace CSV (scenario_1 by default).

    Returns:
        The observations and ``Policy.act``'s actions at every control step.
    """
    from train.policy import load_policy

    policy = load_policy(policy_path)
    trace = load_trace(trace_path)
    scen, cfg = ts.trace_scenario(trace.times_s, trace.lanes, EnvConfig(), trace.path)
    params = env.make_params(cfg, scen, **policy.env_overrides)
    n = ts.replay_steps(trace.times_s, cfg)
    obs, actions = _closed_loop(policy, params, jax.random.PRNGKey(0), n)
    return Rollout(np.asarray(obs), np.asarray(actions), params, prior_constants(params))


def _payload(path: Path) -> dict:
    return serialization.msgpack_restore(path.read_bytes())


def _write(tmp_path: Path, payload: dict, name: str = "policy.msgpack") -> Path:
    out = tmp_path / name
    out.write_bytes(serialization.msgpack_serialize(payload))
    return out


def _refusal(path: Path) -> str:
    with pytest.raises(ValueError) as info:
        PolicyRuntime.load(path)
    return str(info.value)


def test_runtime_loads_and_acts_without_jax():
    """A fresh interpreter loads both shipped policies and acts; no JAX, train or eval."""
    script = f"""
import sys
import numpy as np
from packline.deploy.runtime import PolicyRuntime, PriorConstants
for path in {[str(p) for p in POLICIES.values()]!r}:
    policy = PolicyRuntime.load(path)
    prior = PriorConstants(v_min=0.0, v_max=0.3, inflow_hi=200.0, box_pitch=0.4,
                           slots_per_layer=6, history=30, slot_balance=policy.obs_imbalance)
    a = policy.act(np.zeros(policy.obs_dim, np.float32), prior)
    assert -1.0 <= a <= 1.0, a
heavy = sorted(m for m in sys.modules if m.split(".")[0] in {HEAVY!r})
print("HEAVY", heavy)
"""
    out = subprocess.run(
        [sys.executable, "-c", script], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr
    assert "HEAVY []" in out.stdout, out.stdout


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_actions_match_policy_act_on_a_whole_validation_trace(name):
    """Every observation of scenario_1 in the policy's own closed loop: within 1e-6."""
    roll = validation_rollout(str(POLICIES[name]))
    policy = PolicyRuntime.load(POLICIES[name])
    assert roll.obs.shape == (600, policy.obs_dim)
    assert np.ptp(roll.actions) > 0.05  # the trace moves the policy: a real comparison
    assert np.ptp(roll.obs[:, -N_FEATURES + 2]) > 0.05  # the inflow feature moves
    one = np.array([policy.act(o, roll.prior) for o in roll.obs], np.float32)
    batch = policy.act_batch(roll.obs, roll.prior)
    assert batch.dtype == np.float32
    assert np.max(np.abs(one - roll.actions)) <= 1e-6
    assert np.max(np.abs(batch - roll.actions)) <= 1e-6


def prior_frames_file(tmp_path: Path, frames: int) -> Path:
    """The shipped default policy's weights, recorded as acting around a prior of
    ``frames`` averaged frames (``PPOConfig.prior_frames``)."""
    payload = _payload(POLICIES["default"])
    meta = json.loads(payload["meta"])
    meta["config"]["prior_frames"] = frames
    payload["meta"] = json.dumps(meta)
    return _write(tmp_path, payload, f"frames{frames}.msgpack")


def test_an_averaged_prior_acts_as_policy_act(tmp_path):
    """prior_frames 10: the runtime's action is ``Policy.act``'s (within 1e-6), and not
    the newest-frame prior's."""
    from train.policy import load_policy

    roll = validation_rollout(str(POLICIES["default"]))
    path = prior_frames_file(tmp_path, 10)
    policy, runtime = load_policy(str(path)), PolicyRuntime.load(path)
    assert policy.prior_frames == runtime.prior_frames == 10
    want = np.asarray(jax.jit(jax.vmap(lambda o: policy.act(o, roll.params)))(roll.obs))
    batch = runtime.act_batch(roll.obs, roll.prior)
    assert np.max(np.abs(batch - want)) <= 1e-6
    assert runtime.act(roll.obs[7], roll.prior) == pytest.approx(float(want[7]), abs=1e-6)
    assert np.max(np.abs(want - roll.actions)) > 1e-3  # another prior: the test can tell
    meta = json.loads(_payload(path)["meta"])
    meta["config"]["prior_frames"] = 31
    payload = {**_payload(path), "meta": json.dumps(meta)}
    msg = _refusal(_write(tmp_path, payload, "frames31.msgpack"))
    assert "prior_frames 31 is not a whole number of frames in [1, history=30]" in msg


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_metadata_matches_load_policy(name):
    """obs_dim, ff_prior and the training env options are the ones ``load_policy`` reads."""
    from train.policy import load_policy

    policy, runtime = load_policy(str(POLICIES[name])), PolicyRuntime.load(POLICIES[name])
    # The shipped policy's frames end with the slot balance (11 features), vision's do not.
    assert runtime.obs_dim == policy.obs_dim == (330 if name == "default" else 300)
    assert runtime.obs_imbalance is (name == "default")
    assert runtime.ff_prior is policy.ff_prior is True
    assert runtime.training == {**policy.env_overrides, "control_s": 1.0}
    assert runtime.training["inflow_source"] == ("vision" if name == "vision" else "counter")


def test_constants_agree_with_the_trainer():
    """The runtime's copies of the trainer's format, fields and defaults are current."""
    from train import config as tc
    from train import policy as tp

    assert (rt.FORMAT, rt.FORMAT_VERSION) == (tp.FORMAT, tp.FORMAT_VERSION)
    fields = {f.name: f.default for f in dataclasses.fields(tc.PPOConfig)}
    assert rt._CONFIG_FIELDS == set(fields), "PPOConfig changed: teach packline.deploy.runtime"
    absent = {**fields, **tc._LATE_DEFAULTS}  # what PPOConfig.from_dict reads for a missing key
    reference = tc.PPOConfig()  # the delays' default is the machine's: the reference's here
    absent.update(gamma_s=reference.gamma_s, delta_s=reference.delta_s)
    for key, value in rt._CONFIG_DEFAULTS.items():
        assert list(value) == list(absent[key]) if key == "hidden_sizes" else value == absent[key]
    assert rt._LEGACY_VALUES == tc._LEGACY_VALUES
    assert set(rt._ENV_KEYS) == set(tc.ENV_OVERRIDE_KEYS)
    assert rt.N_FEATURES == N_FEATURES and len(rt.FEATURE_NAMES) == N_FEATURES
    assert rt.TRAINED_CONTROL_S == EnvConfig().control_s
    assert "control_s" not in tc.PPOConfig().env_kwargs  # training never sets it


def test_prior_constants_dict_round_trip_and_refusals():
    prior = PriorConstants(0.0, 0.3, 200.0, 0.4, 6, 30)
    assert PriorConstants.from_dict(json.loads(json.dumps(prior.to_dict()))) == prior
    d = prior.to_dict()
    with pytest.raises(ValueError, match=r"missing keys \['box_pitch'\], unknown keys \[\]"):
        PriorConstants.from_dict({k: v for k, v in d.items() if k != "box_pitch"})
    with pytest.raises(ValueError, match=r"missing keys \[\], unknown keys \['v_nominal'\]"):
        PriorConstants.from_dict({**d, "v_nominal": 0.14})
    with pytest.raises(ValueError, match="v_min 0.5 exceeds v_max 0.3"):
        PriorConstants.from_dict({**d, "v_min": 0.5})
    with pytest.raises(ValueError, match="slots_per_layer must be a positive integer"):
        PriorConstants.from_dict({**d, "slots_per_layer": 6.0})
    with pytest.raises(ValueError, match="inflow_hi must be finite"):
        PriorConstants.from_dict({**d, "inflow_hi": float("nan")})


def test_refuses_another_format_or_version(tmp_path):
    """The same messages as ``load_policy`` (both name the file)."""
    from train.policy import load_policy

    payload = _payload(POLICIES["default"])
    other = _write(tmp_path, {**payload, "format": "packline.train.checkpoint"}, "format.msgpack")
    msg = _refusal(other)
    assert (
        msg == f"{str(other)!r} is not a packline.policy file (format 'packline.train.checkpoint')"
    )
    with pytest.raises(ValueError, match="is not a packline.policy file"):
        load_policy(str(other))
    newer = _write(tmp_path, {**payload, "version": 2}, "version.msgpack")
    msg = _refusal(newer)
    assert msg == f"{str(newer)!r} has format version 2; this code reads version 1 only"
    with pytest.raises(ValueError, match="has format version 2"):
        load_policy(str(newer))


def test_refuses_a_truncated_or_garbled_file(tmp_path):
    data = POLICIES["default"].read_bytes()
    cut = tmp_path / "cut.msgpack"
    cut.write_bytes(data[: len(data) // 2])
    assert _refusal(cut).startswith(f"{str(cut)!r} is not a readable msgpack file")
    junk = tmp_path / "junk.msgpack"
    junk.write_bytes(b"this is not a policy")
    assert _refusal(junk).startswith(f"{str(junk)!r} is not a readable msgpack file")
    text = tmp_path / "text.msgpack"
    text.write_bytes(serialization.msgpack_serialize(["a", "list"]))
    assert _refusal(text) == f"{str(text)!r} is not a packline.policy file (format 'list')"


def test_refuses_wrong_array_shapes_and_trees(tmp_path):
    payload = _payload(POLICIES["default"])
    dense = payload["params"]["params"]["actor"]["Dense_1"]
    dense["kernel"] = np.zeros((64, 63), np.float32)
    msg = _refusal(_write(tmp_path, payload, "shape.msgpack"))
    assert "array params/actor/Dense_1/kernel has shape (64, 63) float32, expected (64, 64)" in msg
    assert "shape.msgpack" in msg
    payload = _payload(POLICIES["default"])
    payload["norm"]["mean"] = np.zeros((525,), np.float32)
    msg = _refusal(_write(tmp_path, payload, "norm.msgpack"))
    assert "array norm/mean has shape (525,) float32, expected (526,) float32" in msg
    payload = _payload(POLICIES["default"])
    del payload["params"]["params"]["actor"]["Dense_2"]
    msg = _refusal(_write(tmp_path, payload, "tree.msgpack"))
    assert "parameter tree does not match the network (64, 64) for obs_dim 526" in msg


def test_refuses_actor_state_and_unknown_options(tmp_path):
    payload = _payload(POLICIES["default"])
    meta = json.loads(payload["meta"])
    meta["config"]["actor_state"] = True
    payload["meta"] = json.dumps(meta)
    msg = _refusal(_write(tmp_path, payload, "actor_state.msgpack"))
    assert "is an actor_state policy" in msg and "cannot be deployed" in msg
    meta["config"] = {**meta["config"], "actor_state": False, "tomorrow": 1}
    payload["meta"] = json.dumps(meta)
    msg = _refusal(_write(tmp_path, payload, "unknown.msgpack"))
    assert "options this runtime does not know: ['tomorrow']" in msg
    payload["meta"] = "{not json"
    assert "is damaged" in _refusal(_write(tmp_path, payload, "meta.msgpack"))


def test_refuses_bad_observations_and_a_missing_prior():
    policy = PolicyRuntime.load(POLICIES["default"])
    prior = PriorConstants(0.0, 0.3, 200.0, 0.4, 6, 30, slot_balance=True)
    obs = np.zeros(330, np.float32)
    with pytest.raises(ValueError, match=r"expects observations of 330, got \(329,\)"):
        policy.act(obs[:-1], prior)
    with pytest.raises(ValueError, match=r"expects observations of 330, got \(1, 330\)"):
        policy.act(obs[None], prior)
    with pytest.raises(ValueError, match=r"expects observations of 330, got \(330,\)"):
        policy.act_batch(obs, prior)
    bad = obs.copy()
    bad[7] = np.nan
    with pytest.raises(ValueError, match=r"non-finite values \(at \[7\]\)"):
        policy.act(bad, prior)
    bad[7] = np.inf
    with pytest.raises(ValueError, match="non-finite"):
        policy.act(bad, prior)
    with pytest.raises(ValueError, match="needs the machine's PriorConstants"):
        policy.act(obs)
    with pytest.raises(ValueError, match="prior constants are for 20 frames of 11"):
        policy.act(obs, dataclasses.replace(prior, history=20))
    with pytest.raises(ValueError, match="prior constants are of frames without the slot"):
        policy.act(obs, PriorConstants(0.0, 0.3, 200.0, 0.4, 6, 33))  # 33 frames of 10
    with pytest.raises(ValueError, match="not an array of numbers"):
        policy.act(["x"] * 330, prior)


def _spec(**overrides) -> dict:
    return observation_spec(env.make_params(**overrides))


def test_check_spec_accepts_the_training_machine():
    for path in POLICIES.values():
        policy = PolicyRuntime.load(path)
        spec = _spec(inflow_source=policy.training["inflow_source"],
                     obs_imbalance=policy.obs_imbalance)  # fmt: skip
        policy.check_spec(json.loads(json.dumps(spec)))


def test_check_spec_names_each_mismatch():
    policy = PolicyRuntime.load(POLICIES["default"])
    with pytest.raises(ValueError) as info:
        policy.check_spec(_spec(history=20, obs_imbalance=True))
    msg = str(info.value)
    assert "ppo_default.msgpack" in msg
    assert "history: plant 20, policy 30" in msg and "obs_dim: plant 220, policy 330" in msg
    assert "prior.history: plant 20, policy 30" in msg
    with pytest.raises(ValueError, match="delta_s: plant 4.0, policy 8.0"):
        policy.check_spec(_spec(delta_s=4.0, obs_imbalance=True))
    with pytest.raises(ValueError, match="inflow_source: plant 'vision', policy 'counter'"):
        policy.check_spec(_spec(inflow_source="vision", obs_imbalance=True))
    with pytest.raises(ValueError, match="obs_matching: plant False, policy True"):
        policy.check_spec(_spec(obs_matching=False, obs_imbalance=True))
    with pytest.raises(ValueError) as info:  # a plant without the balance: named
        policy.check_spec(_spec())
    msg = str(info.value)
    assert "obs_imbalance: missing from the plant's spec (policy: True)" in msg
    assert "prior.slot_balance: plant False, policy True" in msg
    assert msg.endswith("(serve this policy from a plant with --obs-imbalance)")
    spec = _spec(obs_imbalance=True)
    spec["feature_names"] = spec["feature_names"][::-1]
    del spec["control_s"]
    with pytest.raises(ValueError) as info:
        policy.check_spec(spec)
    assert "feature_names: plant ['slot_balance', 'product2_present'" in str(info.value)
    assert "control_s: missing from the plant's spec (policy: 1.0)" in str(info.value)


def _writable(path: Path) -> dict:
    """A policy file's payload with arrays that may be changed in place."""
    return jax.tree.map(lambda x: np.array(x) if isinstance(x, np.ndarray) else x, _payload(path))


def test_refuses_non_finite_and_overflowing_parameters(tmp_path):
    """Issue 37 item 4: inf, NaN, or values whose float32 arithmetic overflows."""
    import warnings

    payload = _writable(POLICIES["default"])
    payload["norm"]["mean"][:4] = [np.inf, 1e30, 1e30, -np.inf]
    msg = _refusal(_write(tmp_path, payload, "inf.msgpack"))
    assert "non-finite values (inf or NaN) in ['norm/mean']" in msg and "inf.msgpack" in msg
    payload = _writable(POLICIES["default"])
    payload["params"]["params"]["actor"]["Dense_0"]["bias"][3] = np.nan
    assert "params/actor/Dense_0/bias" in _refusal(_write(tmp_path, payload, "nan.msgpack"))
    payload = _writable(POLICIES["default"])
    payload["norm"]["mean"][:3] = 1e36  # finite, but (x - mean) / std overflows float32
    payload["norm"]["m2"][:3] = 0.0
    msg = _refusal(_write(tmp_path, payload, "mean.msgpack"))
    assert "overflow float32 arithmetic in the normaliser" in msg
    payload = _writable(POLICIES["default"])
    payload["params"]["params"]["actor"]["Dense_0"]["kernel"][:, :2] = 3e37
    msg = _refusal(_write(tmp_path, payload, "kernel.msgpack"))
    assert "overflow float32 arithmetic in actor layer Dense_0" in msg
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the shipped policies load without a warning
        for path in sorted((DATA / "policies").glob("*.msgpack")):
            PolicyRuntime.load(path)  # every machine's (each acts on its own layout)


def test_a_missing_policy_file_is_refused_by_name(tmp_path):
    missing = tmp_path / "nowhere.msgpack"
    assert _refusal(missing) == f"policy file {str(missing)!r}: No such file or directory"


MACHINE_POLICIES = {m: DATA / "policies" / f"ppo_{m}.msgpack" for m in ("tray", "tall")}


@functools.cache
def machine_rollout(name: str, steps: int = 40) -> Rollout:
    """A shipped machine's policy in its own closed loop on its machine (cached): a
    randomised line, 10 s of warm-up, ``steps`` control steps."""
    from train.policy import load_policy

    policy = load_policy(str(MACHINE_POLICIES[name]))
    params = env.make_params(EnvConfig(warmup_s=10.0), machine=name, **policy.env_overrides)
    obs, actions = _closed_loop(policy, params, jax.random.PRNGKey(3), steps)
    return Rollout(np.asarray(obs), np.asarray(actions), params, prior_constants(params))


@pytest.mark.parametrize("name", sorted(MACHINE_POLICIES))
def test_a_machines_policy_acts_as_policy_act_on_its_machine(name):
    """tray (one lane: 9 features a frame) and tall (three layers): the runtime's actions
    are ``Policy.act``'s within 1e-6 on 40 s of its own closed loop; its plant's spec
    and layout are accepted."""
    from packline.machine import load_machine

    roll = machine_rollout(name)
    policy = PolicyRuntime.load(MACHINE_POLICIES[name])
    cfg = roll.params.cfg
    assert policy.machine["name"] == name and policy.layout == load_machine(name).layout()
    assert policy.obs_dim == cfg.history * (8 + cfg.n_lanes) == roll.obs.shape[1]
    assert (roll.prior.n_lanes, roll.prior.n_layers) == (cfg.n_lanes, cfg.n_layers)
    assert np.ptp(roll.actions) > 0.01  # the policy moves: a real comparison
    batch = policy.act_batch(roll.obs, roll.prior)
    one = np.array([policy.act(o, roll.prior) for o in roll.obs[:10]], np.float32)
    assert np.max(np.abs(batch - roll.actions)) <= 1e-6
    assert np.max(np.abs(one - roll.actions[:10])) <= 1e-6
    ours = rt.prior_action(roll.obs, rt.PriorF32.of(roll.prior), policy.prior_frames)
    theirs = jax.jit(env.feed_forward_action, static_argnums=2)(
        roll.obs, roll.params, policy.prior_frames
    )
    assert np.max(np.abs(ours - np.asarray(theirs))) <= 1e-6
    policy.check_spec(json.loads(json.dumps(observation_spec(roll.params))))
    policy.check_layout(load_machine(name).record())


def test_a_policy_refuses_another_layouts_plant_prior_and_spec():
    """The reference's policy on tray's and tall's plants, and tall's on the reference's:
    each refusal names the difference (tall's frame has the reference's length)."""
    from packline.machine import load_machine

    ref = PolicyRuntime.load(POLICIES["default"])
    tall = PolicyRuntime.load(MACHINE_POLICIES["tall"])
    with pytest.raises(ValueError) as info:
        ref.check_layout(load_machine("tray").record())
    msg = str(info.value)
    assert "trained on machine 'reference'" in msg and "plant's machine 'tray'" in msg
    assert "n_lanes 2 vs 1" in msg and "n_layers 2 vs 1" in msg
    with pytest.raises(ValueError, match=r"n_layers 3 vs 2; slots_per_layer 4 vs 6"):
        tall.check_layout(load_machine("reference").record())
    prior_tall = prior_constants(env.make_params(machine="tall", obs_imbalance=True))
    obs = np.zeros(330, np.float32)
    with pytest.raises(ValueError, match=r"line of 2 lane\(s\) and 3 layer\(s\).*'reference'"):
        ref.act(obs, prior_tall)  # the same length of observation, another box
    with pytest.raises(ValueError, match="prior constants are for 30 frames of 10"):
        ref.act(obs, prior_constants(env.make_params(machine="tray", obs_imbalance=True)))
    with pytest.raises(ValueError) as info:
        ref.check_spec(observation_spec(env.make_params(machine="tray", obs_imbalance=True)))
    msg = str(info.value)
    assert "obs_dim: plant 300, policy 330" in msg and "prior.n_lanes: plant 1, policy 2" in msg
    assert "delta_s: plant 3.0, policy 8.0" in msg
    assert "feature_names: plant ['box_belt_speed', 'box_belt_speed_prev', 'inflow_lane0', " in msg
    assert rt.feature_names(3)[2:5] == ("inflow_lane0", "inflow_lane1", "inflow_lane2")
