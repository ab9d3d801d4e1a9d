"""ONNX export: onnxruntime gives Policy.act's actions; bad paths are refused."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import onnx
import onnxruntime as ort
import pytest
from onnx import numpy_helper

from eval.deploy_bench import action_times_us
from packline.deploy.runtime import PolicyRuntime
from tests.packline.deploy.test_runtime import (
    DATA,
    POLICIES,
    prior_frames_file,
    validation_rollout,
)
from train.export import default_prior, export_onnx, main


def _session(path) -> ort.InferenceSession:
    return ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])


@pytest.mark.parametrize("name", sorted(POLICIES))
def test_onnx_matches_policy_act_on_a_validation_trace(tmp_path, name):
    """All 600 observations of scenario_1 in the policy's closed loop, within 1e-5."""
    roll = validation_rollout(str(POLICIES[name]))
    out = export_onnx(POLICIES[name], tmp_path / "policy.onnx", roll.prior)
    session = _session(out)
    (inp,), (outp,) = session.get_inputs(), session.get_outputs()
    width = 330 if name == "default" else 300  # the shipped policy's frames hold the balance
    assert (inp.name, inp.type, inp.shape[1]) == ("obs", "tensor(float)", width)
    assert isinstance(inp.shape[0], str) and outp.shape == [inp.shape[0]]  # dynamic batch
    batch = session.run(None, {"obs": roll.obs})[0]
    assert batch.shape == (len(roll.obs),) and batch.dtype == np.float32
    assert np.max(np.abs(batch - roll.actions)) <= 1e-5
    single = np.array([session.run(None, {"obs": o[None]})[0][0] for o in roll.obs[:50]])
    assert np.max(np.abs(single - roll.actions[:50])) <= 1e-5


def test_onnx_of_an_averaged_prior_matches_the_runtime(tmp_path):
    """prior_frames 10: the graph averages the newest ten frames' inflow, as the runtime."""
    roll = validation_rollout(str(POLICIES["default"]))
    path = prior_frames_file(tmp_path, 10)
    runtime = PolicyRuntime.load(path)
    session = _session(export_onnx(path, tmp_path / "frames10.onnx", roll.prior))
    batch = session.run(None, {"obs": roll.obs})[0]
    want = runtime.act_batch(roll.obs, roll.prior)
    assert np.max(np.abs(batch - want)) <= 1e-5
    assert np.max(np.abs(batch - roll.actions)) > 1e-3  # not the newest frame's prior


def test_the_prior_constants_are_initialisers(tmp_path):
    policy = PolicyRuntime.load(POLICIES["default"])
    prior = default_prior(policy)
    assert (prior.v_max, prior.history) == (np.float32(0.3), 30)
    model = onnx.load(export_onnx(POLICIES["default"], tmp_path / "ref.onnx"))
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    assert inits["prior_v_max"] == np.float32(prior.v_max)
    assert inits["prior_inflow_hi"] == np.float32(200.0)
    props = {p.key: p.value for p in model.metadata_props}
    assert json.loads(props["prior"]) == prior.to_dict()
    assert json.loads(props["training"]) == policy.training
    faster = dataclasses.replace(prior, v_max=0.4)
    other = _session(export_onnx(POLICIES["default"], tmp_path / "fast.onnx", faster))
    obs = np.zeros((1, policy.obs_dim), np.float32)  # inflow features 0: 100 per min and lane
    assert other.run(None, {"obs": obs})[0][0] == pytest.approx(
        policy.act(obs[0], faster), abs=1e-6
    )
    assert other.run(None, {"obs": obs})[0][0] != pytest.approx(policy.act(obs[0], prior), abs=1e-3)


def test_refuses_a_bad_policy_path(tmp_path, capsys):
    missing = tmp_path / "missing.msgpack"
    with pytest.raises(ValueError, match=r"policy file '.*missing.msgpack' not found"):
        export_onnx(missing, tmp_path / "out.onnx")
    junk = tmp_path / "junk.msgpack"
    junk.write_bytes(b"\x00 not a policy")
    with pytest.raises(ValueError, match="is not a readable msgpack file"):
        export_onnx(junk, tmp_path / "out.onnx")
    assert main([str(missing), "--onnx", str(tmp_path / "out.onnx")]) == 2
    assert "not found" in capsys.readouterr().err
    assert not (tmp_path / "out.onnx").exists()


def test_command_line_writes_the_model(tmp_path, capsys):
    prior = tmp_path / "prior.json"
    prior.write_text(json.dumps(default_prior(PolicyRuntime.load(POLICIES["vision"])).to_dict()))
    out = tmp_path / "sub" / "vision.onnx"
    assert main([str(POLICIES["vision"]), "--onnx", str(out), "--prior", str(prior)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    onnx.checker.check_model(onnx.load(out))


def test_deploy_bench_returns_finite_positive_times():
    result = action_times_us(POLICIES["default"], n_calls=20)
    for backend in ("numpy", "onnxruntime", "jax"):
        for key in ("median_us", "p99_us"):
            assert math.isfinite(result[backend][key]) and result[backend][key] > 0
    assert all(d <= 1e-5 for d in result["max_abs_diff"].values()), result["max_abs_diff"]
    assert result["targets"] == {"numpy": 50.0} and isinstance(result["met"]["numpy"], bool)


def test_a_machines_policy_exports_at_its_width_and_records_its_machine(tmp_path):
    """ppo_tray (one lane): the input is 30 frames of 9 features, the prior reads the one
    lane, the model records tray, and onnxruntime gives the runtime's actions (within
    1e-5; the runtime equals Policy.act on tray, test_runtime) on observations whose
    inflow moves the prior across the belt's range."""
    from packline.machine import load_machine

    path = DATA / "policies" / "ppo_tray.msgpack"
    runtime = PolicyRuntime.load(path)
    prior = default_prior(runtime)
    assert (prior.n_lanes, prior.n_layers, prior.n_features) == (1, 1, 9)
    model = onnx.load(export_onnx(path, tmp_path / "tray.onnx"))
    props = {p.key: p.value for p in model.metadata_props}
    assert json.loads(props["machine"]) == load_machine("tray").record()
    assert json.loads(props["prior"]) == prior.to_dict()
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    assert inits["prior_lane0_index"].tolist() == [29 * 9 + 2 - 9 * i for i in (4, 3, 2, 1, 0)]
    assert "prior_lane1_index" not in inits
    session = _session(tmp_path / "tray.onnx")
    (inp,) = session.get_inputs()
    assert inp.shape[1] == 270 == runtime.obs_dim
    obs = np.random.default_rng(0).uniform(-1, 1, (64, 270)).astype(np.float32)
    obs[:, 2::9] = np.linspace(-0.6, 0.8, 64, dtype=np.float32)[:, None]  # 60 to 180 per min
    want = runtime.act_batch(obs, prior)
    assert np.ptp(want) > 0.3
    assert np.max(np.abs(session.run(None, {"obs": obs})[0] - want)) <= 1e-5
    reference = default_prior(PolicyRuntime.load(POLICIES["default"]))
    with pytest.raises(ValueError, match="prior constants are for 30 frames of 11"):
        export_onnx(path, tmp_path / "x.onnx", reference)
