"""The slot balance (``packline.env.slot_balance``, products) under counterff on each
shipped machine's randomised line: mean and spread over 4 lines x 900 s, the first 120 s
left out, and how far the default feedback prior (kp 0.005, ref 56: counterff:fb's
reference preset) would put each machine's prior from its matched speed.

Usage: ``python results/steady_balance.py`` (about 40 s on 2 cores).
"""

import jax
import numpy as np

from packline import controllers as pc
from packline import env


def run(machine: str, seed: int = 0, steps: int = 900):
    """Balances [4, steps - 120] of four counterff lines, the capacity and the pitch."""
    p = env.make_params(machine=machine, obs_imbalance=True)
    act = pc.counter_feed_forward()

    def body(s, _):
        b = env.slot_balance(s, p)
        s, *_ = env.step(s, act(s, p), p)
        return s, b

    @jax.jit
    def roll(key):
        _, bs = jax.lax.scan(body, env.reset(key, p), None, length=steps)
        return bs

    out = np.stack([np.asarray(roll(jax.random.PRNGKey(seed + i)))[120:] for i in range(4)])
    return out, float(p.box_capacity_products), float(p.box_pitch)


if __name__ == "__main__":
    for m in ("reference", "tray", "tall"):
        b, cap, pitch = run(m)
        dv = -0.005 * (b.mean() - 56.0) * pitch / cap  # the prior less the matched speed
        print(
            f"{m:10s} balance mean {b.mean():6.1f} std {b.std():4.1f} products "
            f"(capacity {cap:.0f}); the default prior sits {dv:+.5f} m/s from the "
            "matched speed"
        )
