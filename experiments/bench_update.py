"""Micro-benchmark of the learner's pure steps at Table 2 sizes (ant: obs 27, action 8).

Times one jitted `update` for SAC and CAT-SAC (scoring the batch's curiosity, and with it
given as the buffer cache gives it), and one `curiosity_update` (100 minibatches)
amortised over the 1000 env steps it covers, alternating the variants in rounds so that machine
drift hits all alike. Reports medians over rounds and the CAT-SAC / SAC ratio.

    python experiments/bench_update.py [--rounds 7] [--iters 200] [--out experiments/results/bench_update.md]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
import statistics
import subprocess
import time

import jax
import jax.numpy as jnp

from catsac_jax import learner
from catsac_jax.config import Config
from catsac_jax.transition import Transition

OBS_DIM, ACT_DIM = 27, 8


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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=7)
    parser.add_argument("--iters", type=int, default=200)
    parser.add_argument("--out", default="experiments/results/bench_update.md")
    args = parser.parse_args()

    cfg = Config()
    batches = _batch(jax.random.PRNGKey(1), (args.iters, cfg.batch_size))
    cur_batches = _batch(jax.random.PRNGKey(2), (cfg.curiosity_batches, cfg.batch_size))
    scan_update = jax.jit(lambda s, b: jax.lax.scan(learner.update, s, b))
    cur_update = jax.jit(learner.curiosity_update)
    states = {algo: learner.init(Config(algo=algo), OBS_DIM, ACT_DIM, jax.random.PRNGKey(0))
              for algo in ("sac", "catsac")}
    states["catsac"], _ = cur_update(states["catsac"], cur_batches)

    # Curiosity as the buffer cache hands it to the update (curiosity_cache=buffer).
    cached = (jax.random.uniform(jax.random.PRNGKey(3), (args.iters, cfg.batch_size)),
              jax.random.uniform(jax.random.PRNGKey(4), (args.iters, cfg.batch_size)))
    scan_cached = jax.jit(lambda s, b: jax.lax.scan(
        lambda st, x: learner.update(st, x[0], x[1]), s, (b, cached)))
    states["catsac cached"] = states["catsac"]

    times = {"sac update": [], "catsac update": [], "catsac update (cached curiosity)": [],
             "catsac curiosity_update": []}
    for _ in range(args.rounds):
        for algo in ("sac", "catsac"):
            dt, states[algo] = _timed_updates(scan_update, states[algo], batches)
            times[f"{algo} update"].append(dt)
        dt, states["catsac cached"] = _timed_updates(scan_cached, states["catsac cached"], batches)
        times["catsac update (cached curiosity)"].append(dt)
        jax.block_until_ready(cur_update(states["catsac"], cur_batches))
        start = time.perf_counter()
        jax.block_until_ready(cur_update(states["catsac"], cur_batches))
        times["catsac curiosity_update"].append(time.perf_counter() - start)

    med = {name: statistics.median(v) for name, v in times.items()}
    per_env_step = (med["catsac update (cached curiosity)"]
                    + med["catsac curiosity_update"] / cfg.curiosity_update_every)
    commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True,
                            text=True).stdout.strip()
    lines = [
        "# Learner micro-benchmark (`make bench`)",
        "",
        f"Date {datetime.date.today()}, commit {commit}, {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, jax {jax.__version__} on {jax.devices()[0].platform}; "
        f"ant sizes (obs {OBS_DIM}, action {ACT_DIM}), batch {cfg.batch_size}, "
        f"medians of {args.rounds} alternating rounds of {args.iters} updates.",
        "",
        "| step | median ms |",
        "|---|---|",
        *[f"| {name} | {1e3 * t:.2f} |" for name, t in med.items()],
        f"| catsac per env step (cached update + curiosity_update / {cfg.curiosity_update_every}) "
        f"| {1e3 * per_env_step:.2f} |",
        "",
        f"CAT-SAC / SAC per env step: {per_env_step / med['sac update']:.2f}x",
    ]
    report = "\n".join(lines) + "\n"
    print(report)
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        fh.write(report)


if __name__ == "__main__":
    main()
