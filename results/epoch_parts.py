"""Where an update's time beyond the env goes (issue 38, item 2): the epochs in parts.

Usage:
    python results/epoch_parts.py [--repeats 5] [--out results/epoch_parts.txt]

The default recipe's learning step (``train.ppo.learn``: 4 epochs x 8 minibatches of
2,048 samples, 64 x 64 actor and critic) on a batch of the default shapes, timed
alone, each part a compiled program of its own, the medians of ``--repeats`` calls
after a warm-up, wall and CPU seconds. The batch's values are random (the time of
these programs does not depend on them). The parts, each for the 32 minibatch steps
of one update:

* ``learn``: what the trainer runs, on the lines' devices (``line_shards``);
* ``learn, one device``: the same on one device (other bits: not what ships);
* ``gathers``: each step's gather of its minibatch from the batch, alone;
* ``forward``: the network's forward pass and the loss on each minibatch;
* ``forward + backward``: the loss's value and gradient on each minibatch;
* ``optimiser``: Adam's update of the parameters from fixed gradients;
* ``make_batch``: GAE, the advantages' normalisation and the flattening;
* ``normaliser``: the observation normaliser's update from the rollout's [T, N] obs.
"""

from __future__ import annotations

import os

from packline import xla_options as _xla_options

if not _xla_options.backend_started():
    _xla_options.add_host_devices(os.cpu_count() or 1)

import argparse  # noqa: E402
import functools  # noqa: E402
import statistics  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
import types  # noqa: E402
from pathlib import Path  # noqa: E402

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import optax  # noqa: E402

from packline import env as penv  # noqa: E402
from train import losses, ppo  # noqa: E402
from train.config import PPOConfig  # noqa: E402
from train.normalize import update_norm  # noqa: E402
from train.rollout import Batch  # noqa: E402


def _timed(fn, args, repeats: int) -> tuple[float, float]:
    """Median wall and CPU seconds of ``fn(*args)`` (compiled first, then timed)."""
    jax.block_until_ready(fn(*args))
    walls, cpus = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(*args))
        walls.append(time.perf_counter() - w)
        cpus.append(time.process_time() - c)
    return statistics.median(walls), statistics.median(cpus)


def _inputs(config: PPOConfig):
    """The train state's params and optimiser state, and a random batch of the
    default shapes."""
    params = penv.make_params(**config.env_kwargs)
    state = ppo.init_train_state(config, penv, params)
    actor_dim, dim = ppo.input_dims(penv, params, config)
    k = jax.random.split(jax.random.PRNGKey(0), 5)
    b = config.batch_size
    batch = Batch(
        obs=jax.random.normal(k[0], (b, dim)),
        action=jax.random.uniform(k[1], (b, 1), minval=-1.0, maxval=1.0),
        log_prob=jax.random.normal(k[2], (b,)) - 1.0,
        advantages=jax.random.normal(k[3], (b,)),
        returns=jax.random.normal(k[4], (b,)),
    )
    return state, batch, actor_dim, dim


def parts(config: PPOConfig) -> dict:
    """``{name: (fn, args)}`` of the module docstring's parts."""
    state, batch, actor_dim, dim = _inputs(config)
    network = ppo.make_network(config, actor_dim)
    optimizer = ppo.make_optimizer(config)
    shards = ppo.line_shards(config)
    key = jax.random.PRNGKey(1)
    steps = config.update_epochs * config.num_minibatches
    idx = jnp.stack(
        [ppo.minibatch_indices(k, config, 1) for k in jax.random.split(key, config.update_epochs)]
    ).reshape(steps, -1)
    loss = functools.partial(
        losses.ppo_loss,
        network=network,
        clip_eps=config.clip_eps,
        vf_coef=config.vf_coef,
        ent_coef=config.ent_coef,
    )

    def learn(s, p, o, k, bt):
        return ppo.learn(p, o, k, bt, network, optimizer, config, s)

    def over_steps(step):  # one scan over the update's minibatch steps
        def run(params, batch, idx):
            def body(acc, i):
                mb = jax.tree_util.tree_map(lambda x: x[i], batch)
                return acc + step(params, mb), None

            return jax.lax.scan(body, jnp.float32(0), idx)[0]

        return jax.jit(run)

    def gathered(_, mb):
        return sum(jnp.sum(x) for x in jax.tree_util.tree_leaves(mb))

    def forward(params, mb):
        return loss(params, batch=mb)[0]

    def backward(params, mb):
        value, grads = jax.value_and_grad(lambda p: loss(p, batch=mb)[0])(params)
        return value + optax.tree.norm(grads)

    grads = jax.tree_util.tree_map(jnp.ones_like, state.params)

    def adam(params, opt_state):
        def body(carry, _):
            p, o = carry
            updates, o = optimizer.update(grads, o, p)
            return (optax.apply_updates(p, updates), o), None

        return jax.lax.scan(body, (params, opt_state), None, length=steps)[0]

    t, n = config.rollout_len, config.num_envs
    tk = jax.random.split(key, 4)
    fake = dict(
        reward=jax.random.normal(tk[0], (t, n)),
        value=jax.random.normal(tk[1], (t, n)),
        next_value=jax.random.normal(tk[2], (t, n)),
        terminated=jnp.zeros((t, n), bool),
        truncated=jnp.zeros((t, n), bool),
        obs=jax.random.normal(tk[3], (t, n, dim)),
        action=jnp.zeros((t, n, 1)),
        log_prob=jnp.zeros((t, n)),
    )

    def make_batch(fields):
        return ppo.make_batch(types.SimpleNamespace(**fields), fields["reward"], config)

    raw = jax.random.normal(tk[3], (t, n, state.norm.mean.shape[-1]))
    return {
        f"learn, {shards} device(s)": (
            jax.jit(functools.partial(learn, shards)),
            (state.params, state.opt_state, key, batch),
        ),
        "learn, one device": (
            jax.jit(functools.partial(learn, 1)),
            (state.params, state.opt_state, key, batch),
        ),
        "gathers": (over_steps(gathered), (state.params, batch, idx)),
        "forward": (over_steps(forward), (state.params, batch, idx)),
        "forward + backward": (over_steps(backward), (state.params, batch, idx)),
        "optimiser": (jax.jit(adam), (state.params, state.opt_state)),
        "make_batch": (jax.jit(make_batch), (fake,)),
        "normaliser": (jax.jit(update_norm), (state.norm, raw)),
    }


def report(rows: dict, config: PPOConfig) -> str:
    """The table of ``rows``: {name: (wall_s, cpu_s)}."""
    head = (
        f"one update's learning parts, default recipe ({config.num_envs} lines x "
        f"{config.rollout_len} steps, {config.update_epochs} epochs x "
        f"{config.num_minibatches} minibatches), {jax.device_count()} CPU device(s), "
        "medians, alone"
    )
    lines = [head, f"{'part':<24} {'wall s':>8} {'CPU s':>8}"]
    lines += [f"{name:<24} {w:8.4f} {c:8.4f}" for name, (w, c) in rows.items()]
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--out", default="results/epoch_parts.txt")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error("--repeats must be at least 1")
    config = PPOConfig()
    rows = {}
    for name, (fn, fargs) in parts(config).items():
        rows[name] = _timed(fn, fargs, args.repeats)
        print(f"{name}: {rows[name][0]:.4f} s", file=sys.stderr, flush=True)
    text = report(rows, config)
    print(text)
    Path(args.out).write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
