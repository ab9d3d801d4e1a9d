"""Exports a policy file to ONNX: ``python -m train.export POLICY --onnx OUT.onnx``.

The graph is the runtime's function (``packline.deploy.runtime``): raw observation
float32 [N, D] in (N dynamic; D = history x the machine's features a frame, 8 and one
per lane: 300 on the reference, 270 on tray), the normaliser, the actor MLP, the
feed-forward prior (the machine's constants as initialisers; one inflow feature per
lane) and the clip to [-1, 1], action float32 [N] out. The model's metadata records
the policy's machine (``machine``: name, layout and the parsed file's sha256).

Written with onnx's helper API from the runtime's numpy weights, not with jax2onnx:
jax2onnx 0.17.1 (the newest on the index) would downgrade orbax-checkpoint 0.12.13 to
0.11.36 (it caps < 0.11.37; flax and brax need orbax) and pull 14 more packages
(equinox, huggingface_hub, netron, httpx2, dm_pix, ...), while onnx 1.23.2 and
onnxruntime 1.32.0 add only flatbuffers. The function is 20-odd plain ops, so a hand
graph is short, needs no JAX to build, and its parity with ``Policy.act`` is tested.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper

from packline.deploy.runtime import PolicyRuntime, PriorConstants, PriorF32

OPSET = 17  # onnxruntime 1.32 runs opsets 7-23
IR_VERSION = 8


class _Graph:
    """Accumulates nodes and float32 initialisers of one ONNX graph."""

    def __init__(self):
        self.nodes: list[onnx.NodeProto] = []
        self.inits: list[onnx.TensorProto] = []

    def const(self, name: str, value) -> str:
        self.inits.append(numpy_helper.from_array(np.asarray(value, np.float32), name))
        return name

    def index(self, name: str, values: list[int]) -> str:
        self.inits.append(numpy_helper.from_array(np.asarray(values, np.int64), name))
        return name

    def op(self, kind: str, *inputs: str, out: str, **attrs) -> str:
        self.nodes.append(helper.make_node(kind, list(inputs), [out], name=out, **attrs))
        return out


def _actor(g: _Graph, policy: PolicyRuntime, x: str) -> str:
    """Normaliser and MLP: [N, D] -> the mean [N, 1]."""
    if policy.normalize_obs:
        x = g.op("Sub", x, g.const("norm_mean", policy.norm_mean), out="centred")
        x = g.op("Div", x, g.const("norm_std", policy.norm_std), out="standardised")
        lo, hi = g.const("obs_clip_lo", -policy.obs_clip), g.const("obs_clip_hi", policy.obs_clip)
        x = g.op("Clip", x, lo, hi, out="normalised")
    last = len(policy.layers) - 1
    for i, (kernel, bias) in enumerate(policy.layers):
        x = g.op("MatMul", x, g.const(f"actor_{i}_kernel", kernel), out=f"actor_{i}_matmul")
        x = g.op("Add", x, g.const(f"actor_{i}_bias", bias), out=f"actor_{i}_dense")
        if i < last:
            x = g.op("Tanh", x, out=f"actor_{i}_tanh")
    return x


def _feedback(g: _Graph, c: PriorF32, obs: str, speed: str, kp: float, ref: float) -> str:
    """The prior's feedback on the slot balance (the newest frame's last feature), in
    runtime.prior_action's order: ``speed - kp (balance - ref) pitch / slots``."""
    index = g.index("prior_balance_index", [c.history * c.n_features - 1])
    x = g.op("Gather", obs, index, out="balance_feature", axis=1)
    x = g.op("Mul", x, "prior_slots_per_box", out="balance")
    x = g.op("Sub", x, g.const("prior_ref", ref), out="balance_off_ref")
    x = g.op("Mul", g.const("prior_kp", kp), x, out="feedback_slots")
    x = g.op("Mul", x, "prior_box_pitch", out="feedback_m")
    x = g.op("Div", x, "prior_slots_per_box", out="feedback_speed")
    return g.op("Sub", speed, x, out="matched_speed_with_feedback")


def _prior(
    g: _Graph, c: PriorF32, obs: str, frames: int, kp: float = 0.0, ref: float = 56.0
) -> str:
    """``feed_forward_action`` in runtime.prior_action's order: [N, D] -> [N, 1]
    (the inflow features of the newest ``frames`` frames averaged; with ``kp`` the
    feedback on the slot balance)."""
    one, half = g.const("one", 1.0), g.const("half", 0.5)
    hi = g.const("prior_inflow_hi", c.inflow_hi)
    lanes = []
    for lane in range(c.n_lanes):
        first = c.newest - (frames - 1) * c.n_features + 2 + lane
        columns = [first + i * c.n_features for i in range(frames)]
        index = g.index(f"prior_lane{lane}_index", columns)
        x = g.op("Gather", obs, index, out=f"inflow{lane}_feature", axis=1)
        if frames > 1:
            x = g.op("ReduceMean", x, out=f"inflow{lane}_mean", axes=[1], keepdims=1)
        x = g.op("Add", x, one, out=f"inflow{lane}_plus1")
        x = g.op("Mul", x, half, out=f"inflow{lane}_half")
        lanes.append(g.op("Mul", x, hi, out=f"inflow{lane}_per_min"))
    x = _lane_sum(g, lanes)
    x = g.op("Div", x, g.const("sixty", 60.0), out="inflow_per_s")
    x = g.op("Div", x, g.const("prior_slots_per_box", c.slots_per_box), out="boxes_per_s")
    x = g.op("Mul", x, g.const("prior_box_pitch", c.box_pitch), out="matched_speed")
    if kp:
        x = _feedback(g, c, obs, x, kp, ref)
    v_min = g.const("prior_v_min", c.v_min)
    x = g.op("Clip", x, v_min, g.const("prior_v_max", c.v_max), out="held_speed")
    x = g.op("Sub", x, v_min, out="speed_above_min")
    x = g.op("Mul", g.const("two", 2.0), x, out="speed_above_min_x2")
    x = g.op("Div", x, g.const("prior_v_span", c.span), out="prior_plus1")
    return g.op("Sub", x, one, out="prior_action")


def _lane_sum(g: _Graph, lanes: list[str]) -> str:
    """The lanes' products/min added lane by lane (the runtime's order) -> ``inflow_per_min``."""
    if len(lanes) == 1:
        return g.op("Identity", lanes[0], out="inflow_per_min")
    x = lanes[0]
    for i, lane in enumerate(lanes[1:], start=2):
        x = g.op("Add", x, lane, out="inflow_per_min" if i == len(lanes) else f"inflow_sum{i}")
    return x


def build_model(policy: PolicyRuntime, prior: PriorConstants | None) -> onnx.ModelProto:
    """The ONNX model of ``policy.act_batch`` (``prior`` used by an ff_prior policy only)."""
    g = _Graph()
    x = _actor(g, policy, "obs")
    if policy.ff_prior:
        c = policy.prior_f32(prior)
        prior_x = _prior(g, c, "obs", policy.prior_frames, policy.prior_kp, policy.prior_ref)
        x = g.op("Add", x, prior_x, out="mean_with_prior")
    x = g.op("Clip", x, g.const("action_lo", -1.0), g.const("action_hi", 1.0), out="clipped")
    g.op("Reshape", x, g.index("flat", [-1]), out="action")
    graph = helper.make_graph(
        g.nodes,
        "packline_policy",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["N", policy.obs_dim])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["N"])],
        initializer=g.inits,
    )
    model = helper.make_model(
        graph,
        opset_imports=[helper.make_opsetid("", OPSET)],
        ir_version=IR_VERSION,
        producer_name="packline.train.export",
        doc_string="raw observation float32 [N, D] -> normalised box-belt action float32 [N]",
    )
    meta = {
        "policy": os.path.basename(policy.path),
        "training": json.dumps(policy.training, sort_keys=True),
        "ff_prior": json.dumps(policy.ff_prior),
        "prior_frames": json.dumps(policy.prior_frames),
        **(
            {"prior_kp": json.dumps(policy.prior_kp), "prior_ref": json.dumps(policy.prior_ref)}
            if policy.prior_kp
            else {}
        ),
        "prior": json.dumps(prior.to_dict() if policy.ff_prior else None, sort_keys=True),
        "machine": json.dumps(policy.machine, sort_keys=True),
    }
    helper.set_model_props(model, meta)
    onnx.checker.check_model(model, full_check=True)
    return model


def default_prior(policy: PolicyRuntime) -> PriorConstants:
    """The prior constants of the policy's machine (a shipped machine's name), with its
    training options.

    Raises:
        ValueError: the policy's machine is not a shipped one, or not the shipped file
            of its name (give ``--prior``).
    """
    from packline.config import make_params
    from packline.deploy.spec import prior_constants
    from packline.machine import MachineError, load_machine

    name, digest = policy.machine["name"], policy.machine["sha256"]
    give = "give its prior constants (--prior, the 'prior' of its plant's observation spec)"
    try:
        machine = load_machine(name)
    except MachineError:
        raise ValueError(
            f"policy {policy.path!r} was trained on machine {name!r}, not a shipped one: {give}"
        ) from None
    if machine.digest() != digest:
        raise ValueError(
            f"policy {policy.path!r} was trained on a machine {name!r} of sha256 {digest[:12]}, "
            f"not the shipped file's ({machine.digest()[:12]}): {give}"
        )
    return prior_constants(make_params(machine=machine, **policy.training))


def export_onnx(
    policy_path: str | os.PathLike, out_path: str | os.PathLike, prior: PriorConstants | None = None
) -> Path:
    """Writes the ONNX model of a policy file.

    Args:
        policy_path: a policy file (``train.policy.save_policy``).
        out_path: the .onnx file to write (its folder is created).
        prior: the machine's constants of the feed-forward prior; by default those of
            the policy's machine (``default_prior``). Unused without ``ff_prior``.

    Returns:
        ``out_path`` as a Path.

    Raises:
        ValueError: no such policy file, or one ``PolicyRuntime.load`` refuses.
    """
    if not Path(policy_path).is_file():
        raise ValueError(f"policy file {os.fspath(policy_path)!r} not found")
    policy = PolicyRuntime.load(policy_path)
    if policy.ff_prior and prior is None:
        prior = default_prior(policy)
    model = build_model(policy, prior)
    out = Path(out_path)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(out.name + ".tmp")
    onnx.save_model(model, tmp)
    os.replace(tmp, out)
    return out


def main(argv: list[str] | None = None) -> int:
    """Command line: ``python -m train.export POLICY --onnx OUT.onnx [--prior JSON]``."""
    parser = argparse.ArgumentParser(
        prog="python -m train.export", description=__doc__.split("\n")[0]
    )
    parser.add_argument("policy", help="policy file (*.msgpack)")
    parser.add_argument("--onnx", required=True, metavar="OUT", help="ONNX file to write")
    parser.add_argument(
        "--prior",
        metavar="JSON",
        help="the machine's prior constants as a JSON file (PriorConstants.to_dict(), e.g. the "
        "'prior' of packline.deploy.spec.observation_spec); default: the policy's machine "
        "(the one its file records; the reference without a record)",
    )
    args = parser.parse_args(argv)
    try:
        prior = None
        if args.prior:
            prior = PriorConstants.from_dict(json.loads(Path(args.prior).read_text()))
        out = export_onnx(args.policy, args.onnx, prior)
    except (ValueError, OSError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
