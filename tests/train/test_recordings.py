"""Training on a user's own recordings (issue 27 item 4): windows replayed exactly, a
short recording truncates its episode, the shipped traces are refused."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from packline import critic_features as pv
from packline import env as penv
from packline import scenarios as sc
from packline import tracegen
from packline import traces as tr
from packline.config import make_params
from train import ppo, recordings
from train.config import PPOConfig


def _write(folder, name, times, lanes):
    trace = tr.Trace(name=name, path="", times_s=times, lanes=lanes)
    return tracegen.write_trace(trace, folder / f"{name}.csv")


def _recording(seed, seconds, **spec):
    t = tracegen.make_trace(seed, tracegen.TraceSpec(duration_s=seconds, **spec))
    return np.asarray(t.times_s), np.asarray(t.lanes)


@pytest.mark.parametrize("suite, index", [("validation", 0), ("stoppages", 2)])
def test_a_shipped_trace_shifted_inside_a_longer_recording_is_refused(tmp_path, suite, index):
    shipped = tr.load_suite(suite)[index]
    times, lanes = _recording(11, 1500.0)
    shift, end = 37.5, 37.5 + shipped.duration_s + 1.0
    keep = (times < shift - 0.5) | (times > end)
    all_t = np.concatenate([times[keep], np.asarray(shipped.times_s) + shift])
    all_l = np.concatenate([lanes[keep], np.asarray(shipped.lanes)])
    order = np.lexsort((all_l, all_t))
    _write(tmp_path, "mine", all_t[order], all_l[order])
    with pytest.raises(recordings.ShippedTraceError, match=f"{suite}/{shipped.name}"):
        recordings.load_recordings(tmp_path)
    with pytest.raises(recordings.ShippedTraceError):
        ppo.training_params(penv, PPOConfig(train_traces=str(tmp_path), trace_fraction=0.5))


def test_own_recordings_load_and_the_fraction_sets_how_many_episodes_replay(tmp_path):
    _write(tmp_path, "a", *_recording(1, 400.0))
    _write(tmp_path, "b", *_recording(2, 900.0, stop_s=12.0, catchup=1.2))
    assert [r.name for r in recordings.load_recordings(tmp_path)] == ["a", "b"]
    p, _ = recordings.with_recordings(make_params(), tmp_path, 0.4)
    kind = jax.vmap(lambda s: sc.episode_kind(s, p))(jnp.arange(3000, dtype=jnp.uint32))
    use = np.asarray(kind.use_rec)
    assert use.mean() == pytest.approx(0.4, abs=0.03)
    assert 0.4 < (np.asarray(kind.rec)[use] == 1).mean() < 0.6
    # windows fit in their recording; an 1800-s episode is cut to the shorter ones
    span = np.asarray(p.scenario.rec_span_s)[np.asarray(kind.rec)]
    window = np.asarray(kind.window_s)
    assert (np.asarray(kind.rec_start_s)[use] + window[use] <= span[use]).all()
    assert (window[use] == span[use]).all() and (window[~use] == 1800).all()
    with pytest.raises(ValueError, match="go together"):
        PPOConfig(train_traces=str(tmp_path))


def _episode_detections(params, steps):
    """``detect(key) -> (kind, detection ticks of each lane from t = 0)`` of one episode;
    one jitted episode for every key (traced and compiled once)."""

    @jax.jit
    def go(key):
        s = penv.reset(key, params)

        def body(s, _):
            s, _, _, _, _, info = penv.step(s, jnp.float32(-0.05), params)
            return s, info["detections"]

        return s, jax.lax.scan(body, s, None, length=steps)[1]

    def detect(key):
        s0 = jax.jit(penv.reset)(key, params)
        _, det = go(key)
        det = np.asarray(det).reshape(-1, 2)
        return sc.episode_kind(s0.inflow.seed, params), [np.flatnonzero(det[:, k]) for k in (0, 1)]

    return detect


def test_an_episode_from_a_recording_detects_exactly_the_window(tmp_path):
    times, lanes = _recording(3, 700.0, stop_s=10.0, stop_at_s=150.0, catchup=1.2)
    _write(tmp_path, "long", times, lanes)
    p, recs = recordings.with_recordings(make_params(episode_s=200.0), tmp_path, 1.0)
    dt, steps = p.cfg.dt, 200
    per = p.cfg.ticks_per_step
    starts = set()
    detect = _episode_detections(p, steps)
    for seed in range(3):
        kind, got = detect(jax.random.PRNGKey(seed))
        assert bool(kind.use_rec) and int(kind.window_s) == 200
        start = int(kind.rec_start_s)
        starts.add(start)
        for lane in (0, 1):
            t = np.rint(recs[0].times_s[recs[0].lanes == lane] / dt).astype(int)
            want = t[(t >= round(start / dt)) & (t < round(start / dt) + steps * per)]
            np.testing.assert_array_equal(got[lane], want - round(start / dt))
    assert len(starts) == 3  # windows from different places of the recording


def test_brief_training_replays_the_windows_and_truncates_a_short_recording(tmp_path):
    times, lanes = _recording(5, 45.0)
    times, lanes = times[times < 44.5], lanes[times < 44.5]
    _write(tmp_path, "short", times, lanes)
    cfg = PPOConfig(
        episode_s=60.0,
        num_envs=2,
        rollout_len=16,
        num_minibatches=2,
        update_epochs=1,
        total_env_steps=2 * 16 * 6,
        hidden_sizes=(16, 16),
        log_every=1,
        train_traces=str(tmp_path),
        trace_fraction=1.0,
    )
    assert cfg.to_dict()["trace_fraction"] == 1.0
    result = ppo.train(cfg, env=penv, save=False, progress=False, tensorboard=False)
    es = result.state.rollout.env_state
    params = ppo.training_params(penv, cfg)
    kind = jax.vmap(lambda s: sc.episode_kind(s, params))(es.inflow.seed)
    assert np.asarray(kind.use_rec).all() and (np.asarray(kind.window_s) == 45).all()
    # 96 steps a line: two 45-step episodes (truncated at the recording's end), then 6
    assert (np.asarray(es.step) == 96 - 2 * 45).all()
    ticks = np.rint(times / params.cfg.dt).astype(int)
    want = np.count_nonzero(ticks < 6 * params.cfg.ticks_per_step)
    assert (np.asarray(es.counters.detected)[:, 0] == want).all()
    # the source (the counter) leads the vision by counter_lead_s
    lead = round(float(params.counter_lead_s) / params.cfg.dt)
    counted = np.count_nonzero(ticks < 6 * params.cfg.ticks_per_step + lead)
    assert (np.asarray(es.inflow.count).sum(axis=1) == counted).all()


def test_the_critic_sees_no_generator_future_in_an_episode_of_a_recording(tmp_path):
    """The privileged critic's coming-inflow block is the generator's; a recording's
    window is not generated, so the block is zero there (as for a replayed trace)."""
    _write(tmp_path, "long", *_recording(3, 700.0, stop_s=10.0, stop_at_s=150.0, catchup=1.2))
    p, _ = recordings.with_recordings(make_params(episode_s=200.0), tmp_path, 1.0)
    generated = p.replace(scenario=p.scenario.replace(rec_fraction=jnp.float32(0.0)))
    reset, extra = jax.jit(penv.reset), jax.jit(penv.critic_extra)
    n = 4 * pv.FUTURE_S + 2
    key = jax.random.PRNGKey(0)
    from_rec = np.asarray(extra(reset(key, p), p))[-n:]
    from_gen = np.asarray(extra(reset(key, generated), generated))[-n:]
    assert (from_rec == 0.0).all()
    assert (from_gen != 0.0).any()  # the generator's rates are shown
