"""Training checkpoints as msgpack (flax.serialization), never pickle.

File layout (one msgpack map):
    format:  "packline.train.checkpoint"
    version: FORMAT_VERSION
    meta:    JSON string {config, env, update, env_steps, treedef, shapes, dtypes}
    leaves:  {"000000": array, ...} the flattened TrainState leaves in order.

A file is restored into a template (a TrainState or its `jax.eval_shape`): the leaf
count, shapes and dtypes must match exactly, or a ValueError says what differs.
"""

from __future__ import annotations

import glob
import json
import os
import re
from typing import Any

import jax
import numpy as np
from flax import serialization

FORMAT = "packline.train.checkpoint"
FORMAT_VERSION = 1
_NAME = "ckpt_{:09d}.msgpack"
_NAME_RE = re.compile(r"ckpt_(\d{9})\.msgpack$")


def _is_key(x) -> bool:
    return jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def _dtype_name(x) -> str:
    return str(x.dtype) if _is_key(x) else np.dtype(x.dtype).name


def _encode(x) -> np.ndarray:
    """Leaf -> numpy array (typed PRNG keys as their raw key data)."""
    return np.asarray(jax.random.key_data(x)) if _is_key(x) else np.asarray(x)


def _leaf_specs(tree) -> tuple[list[list[int]], list[str]]:
    leaves = jax.tree_util.tree_leaves(tree)
    return [list(np.shape(x)) for x in leaves], [_dtype_name(x) for x in leaves]


def write_atomic(path: str, data: bytes) -> None:
    """Writes `data` to `path` via a temporary file and a rename."""
    tmp = path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def save_checkpoint(directory: str, state, meta: dict[str, Any], update: int, keep: int = 3) -> str:
    """Saves `state` as `ckpt_<update>.msgpack` in `directory`.

    Args:
        directory: output folder (created if needed).
        state: TrainState pytree.
        meta: JSON-compatible metadata (must include "config").
        update: update index used in the file name.
        keep: newest checkpoints kept; older ones are deleted (0 keeps all).

    Returns:
        The path written.
    """
    os.makedirs(directory, exist_ok=True)
    leaves, treedef = jax.tree_util.tree_flatten(state)
    shapes, dtypes = _leaf_specs(state)
    full_meta = {
        **meta,
        "update": int(update),
        "treedef": str(treedef),
        "shapes": shapes,
        "dtypes": dtypes,
    }
    payload = {
        "format": FORMAT,
        "version": FORMAT_VERSION,
        "meta": json.dumps(full_meta, sort_keys=True),
        "leaves": {f"{i:06d}": _encode(x) for i, x in enumerate(leaves)},
    }
    path = os.path.join(directory, _NAME.format(int(update)))
    write_atomic(path, serialization.to_bytes(payload))
    if keep > 0:
        for old in list_checkpoints(directory)[:-keep]:
            os.remove(old)
    return path


def list_checkpoints(directory: str) -> list[str]:
    """Checkpoint files in `directory`, oldest first."""
    paths = [p for p in glob.glob(os.path.join(directory, "ckpt_*.msgpack")) if _NAME_RE.search(p)]
    return sorted(paths, key=lambda p: int(_NAME_RE.search(p).group(1)))


def latest_checkpoint(path: str) -> str:
    """The newest checkpoint of a run folder, or `path` itself if it is a file.

    Raises:
        ValueError: no checkpoint there.
    """
    if os.path.isfile(path):
        return path
    found = list_checkpoints(path)
    if not found:
        raise ValueError(f"no checkpoint (ckpt_*.msgpack) in {path!r}")
    return found[-1]


def read_payload(path: str, expected_format: str, expected_version: int) -> dict[str, Any]:
    """Reads and checks a msgpack payload of `expected_format` / version.

    Raises:
        ValueError: unreadable, another format, or another version.
    """
    with open(path, "rb") as f:
        data = f.read()
    try:
        payload = serialization.msgpack_restore(data)
    except Exception as e:  # msgpack raises several types on garbage
        raise ValueError(f"{path!r} is not a readable msgpack file ({e})") from e
    if not isinstance(payload, dict) or payload.get("format") != expected_format:
        got = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise ValueError(f"{path!r} is not a {expected_format} file (format {got!r})")
    if payload.get("version") != expected_version:
        raise ValueError(
            f"{path!r} has format version {payload.get('version')!r}; this code reads "
            f"version {expected_version} only"
        )
    return payload


def read_checkpoint(path: str) -> tuple[dict[str, Any], list[np.ndarray]]:
    """Reads a checkpoint file (or the newest in a folder).

    Returns:
        (metadata dict incl. "config" and "update", list of leaf arrays).

    Raises:
        ValueError: unreadable file, wrong format or version, damaged contents.
    """
    path = latest_checkpoint(path)
    payload = read_payload(path, FORMAT, FORMAT_VERSION)
    try:
        meta = json.loads(payload["meta"])
        leaves_map = payload["leaves"]
        leaves = [np.asarray(leaves_map[f"{i:06d}"]) for i in range(len(leaves_map))]
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f"checkpoint {path!r} is damaged ({e!r})") from e
    return meta, leaves


def restore_into(template, leaves: list[np.ndarray], what: str = "checkpoint"):
    """Unflattens `leaves` into the structure of `template`, checking every shape.

    Args:
        template: pytree of arrays or `jax.ShapeDtypeStruct`s.
        leaves: arrays in `tree_flatten` order.
        what: name used in error messages.

    Raises:
        ValueError: leaf count, shape or dtype differs.
    """
    t_leaves, treedef = jax.tree_util.tree_flatten(template)
    if len(t_leaves) != len(leaves):
        raise ValueError(
            f"{what} has {len(leaves)} arrays, the current model/env state has "
            f"{len(t_leaves)} (different network, env or format)"
        )
    out = []
    for i, (t, x) in enumerate(zip(t_leaves, leaves, strict=True)):
        if _is_key(t):
            want = jax.eval_shape(jax.random.key_data, t)
            ok = tuple(want.shape) == tuple(x.shape) and np.dtype(want.dtype) == x.dtype
            value = jax.random.wrap_key_data(x) if ok else None  # default impl
            ok = ok and value.dtype == t.dtype
        else:
            ok = tuple(np.shape(t)) == tuple(x.shape) and np.dtype(t.dtype) == x.dtype
            value = jax.numpy.asarray(x) if ok else None
        if not ok:
            raise ValueError(
                f"{what} array {i} has shape {tuple(x.shape)} {x.dtype}, expected "
                f"{tuple(np.shape(t))} {_dtype_name(t)} (different config, network or env)"
            )
        out.append(value)
    return jax.tree_util.tree_unflatten(treedef, out)
