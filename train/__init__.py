"""PPO trainer for the packaging line (Brax-style, one jitted update).

Modules: config (PPOConfig), networks, normalize, rollout, losses, ppo (trainer and
CLI `python -m train.ppo`), checkpoint, policy (deployable deterministic policy),
evaluate (fixed-scenario returns), logger (metrics.csv / TensorBoard).

The package imports nothing heavy, so that `python -m train.ppo` can give XLA both
CPU cores before jax is imported.
"""
