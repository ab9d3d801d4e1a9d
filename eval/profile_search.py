"""A searched bound: the best speed profile found for one trace, the whole trace known.

The search is the cross-entropy method over the profile of commanded speeds, run
with the jitted simulator on the very line that is judged (same warm-up, seed,
delays): each generation replays a population of open-loop profiles in one
compiled call and keeps the best (elitism), so the result is never worse than the
profiles it starts from. It starts from the profiles of given controllers
(``rl``, ``counterff``, ``oracle:6:1`` by default), each made feasible.

With the ``smooth`` objective (``bound:G:P:smooth``) the order is instead the
smoothest profile that meets the constraints: boxes, then the products lost beyond
the 0.2 % that performance >= 99.8 % allows, then mean |a_B| (:func:`smooth_key`),
seeded from the engineered presets too. It asks how smoothly the belt can be run
at all while every constraint holds, the trade a judged target on mean |a_B| is
about.

Feasible means what a controller may command: speeds in [v_min, v_max] and a change
of at most ``RATE_MARGIN * a_max * dk`` from one control step to the next (from
the warm-up's command on), so the executed speed respects a_B,max at every step.
A candidate's perturbation is smooth (linear between knots ``knot_s`` apart), its
rate then clipped. Candidates are ordered lexicographically: lost empty and partly
filled boxes, then lost products, then mean |a_B|.
"""

from __future__ import annotations

import dataclasses
import sys

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from eval import replay
from eval.compare import rank_key  # the order every comparison uses
from eval.tables import PERF_MIN
from packline import env, episode
from packline import trace_scenario as ts

RATE_MARGIN = 0.999  # below a_max: float32 mapping of actions must not cross it
DEFAULT_SEEDS = ("rl", "counterff", "oracle:6:1")
SMOOTH_SEEDS = ("counterff:lp", "counterff:fb")  # added for the smooth objective
OBJECTIVES = ("lost", "smooth")


def excess_lost(row: dict) -> int:
    """Products lost beyond what performance >= 99.8 % allows (0 when it is met)."""
    if row["performance_pct"] >= PERF_MIN:
        return 0
    decided = row["products_packed"] + row["products_lost"]
    allowed = int(decided * (100.0 - PERF_MIN) / 100.0)
    return max(1, row["products_lost"] - allowed)


def smooth_key(row: dict) -> tuple:
    """Boxes (empty + partly filled), then :func:`excess_lost`, then mean |a_B|, then
    lost products: the smoothest profile that meets the constraints comes first."""
    boxes = row["lost_empty_boxes"] + row["lost_partial_boxes"]
    return (boxes, excess_lost(row), row["mean_abs_accel"], row["products_lost"])


@dataclasses.dataclass(frozen=True)
class SearchConfig:
    """Cross-entropy search settings.

    Attributes:
        generations: CEM generations after the seeds.
        population: candidates per generation (one compiled replay).
        elites: candidates whose mean is the next generation's centre.
        sigma: initial std of the knot perturbations [m/s].
        decay: sigma's factor per generation.
        knot_s: seconds between the perturbation's knots.
        seed: PRNG seed of the search's noise.
        objective: ``lost`` (:func:`eval.compare.rank_key`: boxes, lost, mean
            |a_B|) or ``smooth`` (:func:`smooth_key`).
    """

    generations: int = 8
    population: int = 32
    elites: int = 4
    sigma: float = 0.006
    decay: float = 0.7
    knot_s: float = 8.0
    seed: int = 0
    objective: str = "lost"

    def __post_init__(self):
        if self.objective not in OBJECTIVES:
            raise ValueError(f"bound objective {self.objective!r}: use one of {OBJECTIVES}")

    @property
    def key(self):
        """The order candidates are ranked by (smaller first)."""
        return smooth_key if self.objective == "smooth" else rank_key


def project(commands: np.ndarray, v0: float, params) -> np.ndarray:
    """The feasible profile nearest step by step: rate-limited from ``v0``, in the limits.

    Args:
        commands: float [..., n] commanded speeds by control step from t = 0.
        v0: the warm-up's command (what executes before the first of them).
        params: machine parameters (v_min, v_max, a_max, the control step).

    Returns:
        float32 [..., n] feasible commands.
    """
    r = RATE_MARGIN * float(params.a_max) * params.cfg.control_s
    lo, hi = float(params.v_min), float(params.v_max)
    out = np.empty(commands.shape, np.float64)
    prev = np.full(commands.shape[:-1], v0, np.float64)
    for k in range(commands.shape[-1]):
        prev = np.clip(np.clip(commands[..., k], prev - r, prev + r), lo, hi)
        out[..., k] = prev
    return out.astype(np.float32)


def make_scorer():
    """Jitted ``score(params, n_steps, key, actions [P, n]) -> summaries [P]``: the P
    candidates one after another in one program (``packline.episode.over_lines``)."""

    def one(params, n_steps, key, actions):
        last = actions.shape[0] - 1

        def act(state, p):
            return actions[jnp.clip(state.step, 0, last)]

        return replay.final_summary(params, act, n_steps, key)

    def score(params, n_steps, key, actions):
        return episode.over_lines(lambda a: one(params, n_steps, key, a), True)(actions)

    return jax.jit(score)


def _noise(rng: np.random.Generator, count: int, n: int, cfg: SearchConfig, sigma: float):
    """Smooth perturbations float [count, n]: linear between knots ``knot_s`` apart."""
    knots = np.arange(0, n + cfg.knot_s, cfg.knot_s)
    values = rng.normal(0.0, sigma, (count, knots.size))
    steps = np.arange(n)
    return np.stack([np.interp(steps, knots, v) for v in values])


def _scores(scorer, params, n, key, commands: np.ndarray) -> list[dict]:
    actions = np.asarray(env.action_of_speed(jnp.asarray(commands), params), np.float32)
    out = jax.device_get(scorer(params, n, key, jnp.asarray(actions)))
    return [{k: replay.to_python(v[i]) for k, v in out.items()} for i in range(len(commands))]


def search(params, n: int, key, seeds: dict[str, np.ndarray], v0: float, cfg: SearchConfig,
           scorer=None, progress: bool = True):  # fmt: skip
    """Cross-entropy search of one trace's profile.

    Args:
        params: the line's params (the trace's scenario, the policy's delays).
        n: control steps replayed.
        key: the run's PRNG key (the same warm-up and jitter as the judged run).
        seeds: name -> commanded speeds float [n] of a profile to start from.
        v0: the warm-up's command.
        cfg: search settings.
        scorer: a :func:`make_scorer` to reuse (compiles once per shapes).
        progress: show a bar over the generations.

    Returns:
        (commands float32 [n], metrics, history): the best profile, its metrics,
        and per generation the best key so far (``cfg.key``; the seeds' first).
    """
    scorer, rk = scorer or make_scorer(), cfg.key
    rng = np.random.default_rng(cfg.seed)
    names = list(seeds)
    cands = project(np.stack([seeds[s] for s in names]), v0, params)
    pad = -len(cands) % cfg.population
    scored = _scores(scorer, params, n, key, np.concatenate([cands, cands[:1].repeat(pad, 0)]))
    scored = scored[: len(cands)]
    order = sorted(range(len(cands)), key=lambda i: rk(scored[i]))
    best, best_m = cands[order[0]], scored[order[0]]
    history = [dict(generation=0, start=names[order[0]], key=rk(best_m))]
    centre, sigma = best.astype(np.float64), cfg.sigma
    bar = tqdm(range(1, cfg.generations + 1), desc="bound", disable=not progress, file=sys.stderr)
    for g in bar:
        pop = project(centre + _noise(rng, cfg.population - 1, n, cfg, sigma), v0, params)
        pop = np.concatenate([best[None], pop])  # the best so far stays in (elitism)
        scored = _scores(scorer, params, n, key, pop)
        order = sorted(range(len(pop)), key=lambda i: rk(scored[i]))
        if rk(scored[order[0]]) < rk(best_m):
            best, best_m = pop[order[0]], scored[order[0]]
        centre = pop[order[: cfg.elites]].astype(np.float64).mean(axis=0)
        sigma *= cfg.decay
        history.append(dict(generation=g, key=rk(best_m)))
        k = history[-1]["key"]
        bar.set_postfix_str(
            f"boxes={k[0]} lost={k[1]}"
            if cfg.objective == "lost"
            else f"boxes={k[0]} over={k[1]} |a|={k[2]:.2e}"
        )
    return best, best_m, history


class Searcher:
    """The bound of each trace in turn, compiling the seeds' runners and the scorer once.

    Args:
        seed_specs: controller specs (``eval.controller_specs.parse``) to start from.
        log_len: the runners' log length (the longest trace's steps).
        cfg: search settings.
        progress: show the generations' bar.
    """

    def __init__(self, seed_specs, log_len: int, cfg: SearchConfig, progress: bool = True):
        self.seed_specs = list(seed_specs)
        self.runners = [replay.make_runner(s.make, log_len) for s in self.seed_specs]
        self.scorer = make_scorer()
        self.cfg = cfg
        self.progress = progress

    def __call__(self, trace, params, seed_params: list, seed: int):
        """Search ``trace``'s profile on ``params``.

        Args:
            trace: a :class:`packline.traces.Trace`.
            params: the bound's line (the trace, the policy's delays).
            seed_params: each seed controller's params for the trace (its own
                observation options and delays).
            seed: the run's PRNG seed.

        Returns:
            (actions float32 [n], metrics, history) as :func:`search`, actions for
            ``params``.
        """
        n = ts.replay_steps(trace.times_s, params.cfg)
        seeds, v0 = {}, None
        for spec, runner, p in zip(self.seed_specs, self.runners, seed_params):
            log = replay.run_trace(runner, p, trace, seed, 0).log
            seeds[spec.name] = np.asarray(log["command"], np.float64)
            v0 = float(log["warmup"]["executing"][-1])
        key = jax.random.PRNGKey(seed)
        best, metrics, history = search(
            params, n, key, seeds, v0, self.cfg, self.scorer, self.progress
        )
        actions = np.asarray(env.action_of_speed(jnp.asarray(best), params), np.float32)
        return actions, metrics, history


class BoundInputs:
    """Each trace's best profile, as :func:`eval.replay.evaluate` asks for a ``bound`` spec.

    Args:
        cfg: search settings.
        seed_specs: controller specs to start from (each with its own delays).
        traces: the traces to be replayed (the seeds' runners fit the longest).
        log_len: the runners' log length.
        opts: the replay options (``eval.replay.ReplayOptions``).
    """

    def __init__(self, cfg: SearchConfig, seed_specs, traces, log_len: int, opts):
        self.seed = opts.seed
        self.setups = [
            replay.replay_setup(
                traces, replay.controller_overrides(s, opts), opts.dt, opts.warmup_s
            )
            for s in seed_specs
        ]
        self.searcher = Searcher(seed_specs, log_len, cfg, progress=opts.progress)
        self.log_len = log_len

    def __call__(self, trace, params) -> dict:
        """The best profile's actions (padded to the log length) and what the row reports."""
        seed_params = [replay.trace_params(trace, c, cap, **o) for c, o, cap in self.setups]
        actions, _, history = self.searcher(trace, params, seed_params, self.seed)
        padded = np.full((self.log_len,), actions[-1], np.float32)
        padded[: actions.size] = actions
        return dict(
            inputs=padded,
            bound_start=history[0]["start"],
            bound_start_key=list(history[0]["key"]),
            bound_generations=len(history) - 1,
        )
