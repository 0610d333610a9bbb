"""Micro-benchmark of the learner's pure steps at Table 2 sizes (ant: obs 27, action 8).

Times, in each precision, one jitted `update` for SAC and CAT-SAC (scoring the batch's
curiosity, and with it given as the buffer cache gives it), one `curiosity_update` (100
minibatches) and the curiosity cache refresh at a few buffer fills, the last two amortised over
the 1000 env steps they cover, alternating the variants in rounds so that machine drift hits
all alike. Reports medians over rounds and the CAT-SAC / SAC ratio.

    python experiments/benchmarks/bench_update.py [--rounds 7] [--iters 200] [--fills 50000 200000]
                                       [--out experiments/results/bench_update.md]
"""

from __future__ import annotations

import argparse
import datetime
import functools
import os
import platform
import statistics
import sys
import time

import jax
import jax.numpy as jnp

if not __package__:  # run as a file (python experiments/<folder>/<script>.py): experiments.*
    sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__)))))

from catsac_jax import loop
from catsac_jax.algo import buffer, learner
from catsac_jax.algo.transition import Transition
from catsac_jax.config import PRECISIONS, Config
from experiments import revision

OBS_DIM, ACT_DIM = 27, 8
STEPS = ["sac update", "catsac update", "catsac update (cached curiosity)",
         "catsac curiosity_update"]


def _batch(key, shape):
    k = jax.random.split(key, 4)
    return Transition(
        obs=jax.random.normal(k[0], shape + (OBS_DIM,)),
        action=jnp.tanh(jax.random.normal(k[1], shape + (ACT_DIM,))),
        reward=jax.random.normal(k[2], shape),
        next_obs=jax.random.normal(k[3], shape + (OBS_DIM,)),
        terminated=jnp.zeros(shape, bool),
        truncated=jnp.zeros(shape, bool),
    )


def _timed_updates(step, state, batches):
    """Mean seconds per step over `batches` [iters, B] run as one compiled scan."""
    state, _ = step(state, batches)  # compile and warm
    jax.block_until_ready(state)
    start = time.perf_counter()
    state, _ = step(state, batches)
    jax.block_until_ready(state)
    return (time.perf_counter() - start) / batches.reward.shape[0], state


def _refresh_inputs(cfg: Config, fill: int):
    """A buffer of `fill` random transitions (one env, an episode end every 1000 steps) and
    an empty curiosity cache of its size."""
    obs = jax.random.normal(jax.random.PRNGKey(5), (fill, OBS_DIM))
    data = Transition(obs=obs, action=jnp.zeros((fill, ACT_DIM)), reward=jnp.zeros((fill,)),
                      next_obs=jnp.roll(obs, -1, axis=0), terminated=jnp.zeros((fill,), bool),
                      truncated=jnp.arange(fill) % cfg.episode_length == cfg.episode_length - 1)
    buf = buffer.ReplayBuffer(data=data, ptr=jnp.int32(0), size=jnp.int32(fill))
    return buf, loop.CuriosityCache(jnp.zeros((fill,)), jnp.zeros((fill,)))


def main() -> None:
    commit = revision.stamp()  # the code that makes the figures: taken before they are made
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--fills", nargs="+", type=int, default=[50_000, 200_000],
                        help="buffer fills at which the curiosity cache refresh is timed")
    parser.add_argument("--out", default="experiments/results/bench_update.md")
    args = parser.parse_args()

    cfg = Config()
    batches = _batch(jax.random.PRNGKey(1), (args.iters, cfg.batch_size))
    cur_batches = _batch(jax.random.PRNGKey(2), (cfg.curiosity_batches, cfg.batch_size))
    scan_update = jax.jit(lambda s, b: jax.lax.scan(learner.update, s, b))
    cur_update = jax.jit(learner.curiosity_update)
    # Curiosity as the buffer cache hands it to the update (curiosity_cache=buffer).
    cached = (jax.random.uniform(jax.random.PRNGKey(3), (args.iters, cfg.batch_size)),
              jax.random.uniform(jax.random.PRNGKey(4), (args.iters, cfg.batch_size)))
    scan_cached = jax.jit(lambda s, b: jax.lax.scan(
        lambda st, x: learner.update(st, x[0], x[1]), s, (b, cached)))
    refresh = jax.jit(functools.partial(loop.refresh_cache, num_envs=1))
    refresh_inputs = {fill: _refresh_inputs(cfg, fill) for fill in args.fills}

    states, times = {}, {}
    for p in PRECISIONS:
        for algo in ("sac", "catsac"):
            states[p, algo] = learner.init(Config(algo=algo, precision=p), OBS_DIM, ACT_DIM,
                                           jax.random.PRNGKey(0))
        states[p, "catsac"], _ = cur_update(states[p, "catsac"], cur_batches)
        states[p, "catsac cached"] = states[p, "catsac"]
        for step in STEPS + [f"cache refresh, {fill} stored" for fill in args.fills]:
            times[p, step] = []

    def timed_once(fn, *fn_args):
        jax.block_until_ready(fn(*fn_args))  # compile (first round) and warm
        start = time.perf_counter()
        jax.block_until_ready(fn(*fn_args))
        return time.perf_counter() - start

    for _ in range(args.rounds):
        for p in PRECISIONS:
            for algo in ("sac", "catsac"):
                dt, states[p, algo] = _timed_updates(scan_update, states[p, algo], batches)
                times[p, f"{algo} update"].append(dt)
            dt, states[p, "catsac cached"] = _timed_updates(scan_cached, states[p, "catsac cached"],
                                                            batches)
            times[p, "catsac update (cached curiosity)"].append(dt)
            times[p, "catsac curiosity_update"].append(
                timed_once(cur_update, states[p, "catsac"], cur_batches))
            for fill in args.fills:
                times[p, f"cache refresh, {fill} stored"].append(
                    timed_once(refresh, states[p, "catsac"], *refresh_inputs[fill]))

    med = {key: statistics.median(v) for key, v in times.items()}

    def per_env_step(p, fill):
        """CAT-SAC's learning cost per env step with `fill` transitions stored: the cached
        update plus the curiosity update and the cache refresh, amortised over their period."""
        return (med[p, "catsac update (cached curiosity)"]
                + (med[p, "catsac curiosity_update"] + med[p, f"cache refresh, {fill} stored"])
                / cfg.curiosity_update_every)
    rows = STEPS + [f"cache refresh, {fill} stored" for fill in args.fills]
    lines = [
        "# Learner micro-benchmark (`make bench-update`)",
        "",
        f"Date {datetime.date.today()}, commit {commit}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, jax {jax.__version__} on {jax.devices()[0].platform} (one device); "
        f"ant sizes (obs {OBS_DIM}, action {ACT_DIM}), batch {cfg.batch_size}, medians of "
        f"{args.rounds} alternating rounds (updates: scans of {args.iters}). The refresh rescores "
        "a curiosity cache of that many stored transitions (an episode end every "
        f"{cfg.episode_length}).",
        "",
        "| step | " + " | ".join(f"{p} ms" for p in PRECISIONS) + " |",
        "|---|" + "---|" * len(PRECISIONS),
        *[f"| {step} | " + " | ".join(f"{1e3 * med[p, step]:.2f}" for p in PRECISIONS) + " |"
          for step in rows],
        *[f"| catsac per env step, {fill} stored (cached update + (curiosity_update + refresh) "
          f"/ {cfg.curiosity_update_every}) | "
          + " | ".join(f"{1e3 * per_env_step(p, fill):.2f}" for p in PRECISIONS) + " |"
          for fill in args.fills],
        "",
    ]
    for p in PRECISIONS:
        ratios = ", ".join(f"{per_env_step(p, fill) / med[p, 'sac update']:.2f}x with {fill} stored"
                           for fill in args.fills)
        lines.append(f"{p}: CAT-SAC / SAC per env step (learning cost only): {ratios}.")
    if "bfloat16" in PRECISIONS:
        lines += ["", "bfloat16 / float32 time: " + ", ".join(
            f"{step} {med['bfloat16', step] / med['float32', step]:.2f}x" for step in rows) + "."]
    report = "\n".join(lines) + "\n"
    print(report)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        fh.write(report)


if __name__ == "__main__":
    main()
