"""How hard each anchor interval is for a random policy (what picks the anchor task's mild and
hard intervals): uniform random actions, as in a run's first `learning_starts` steps, on a
Brax env for whole episodes; per interval, the share of episodes that pass at least one anchor
and the mean anchors passed (anchors every interval metres along x, from x = 0; anchors.py).

    python experiments/studies/anchor_drift.py [--env halfcheetah] [--episodes 256] [--intervals ...]

Writes experiments/results/ablations/anchors.md.
"""

from __future__ import annotations

import argparse
import os
import sys
import time

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, REPO)
OUT = os.path.join(REPO, "experiments", "results", "ablations", "anchors.md")


def furthest_x(env_name: str, episodes: int, length: int, seed: int):
    """([episodes] start x, [episodes] furthest torso x) of random-action episodes (episodes
    that terminate stop counting there)."""
    import jax
    import jax.numpy as jnp

    from catsac_jax import envs
    from catsac_jax.envs import anchors

    envs.check(env_name, "mjx", "anchors")
    env = envs.make(env_name, "mjx")

    def rollout(key):
        reset_key, action_key = jax.random.split(key)
        state = jax.vmap(env.reset)(jax.random.split(reset_key, episodes))

        def one(carry, k):
            state, furthest, alive = carry
            action = jax.random.uniform(k, (episodes, env.action_size), minval=-1.0, maxval=1.0)
            state = jax.vmap(env.step)(state, action)
            x = jax.vmap(anchors.torso_xz)(state.pipeline_state)[:, 0]
            return (state, jnp.where(alive, jnp.maximum(furthest, x), furthest),
                    alive & (state.done < 0.5)), None

        start = jax.vmap(anchors.torso_xz)(state.pipeline_state)[:, 0]
        init = (state, start, jnp.ones((episodes,), bool))
        (_, furthest, _), _ = jax.lax.scan(one, init, jax.random.split(action_key, length))
        return start, furthest

    return jax.jit(rollout)(jax.random.PRNGKey(seed))


def main(argv: list[str] | None = None) -> int:
    import numpy as np

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", default="halfcheetah")
    parser.add_argument("--episodes", type=int, default=256)
    parser.add_argument("--length", type=int, default=1000, help="steps per episode")
    parser.add_argument("--intervals", type=float, nargs="+", default=[0.25, 0.5, 1, 2, 4, 8])
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--out", default=OUT)
    args = parser.parse_args(argv)
    from catsac_jax.config import ConfigError
    from catsac_jax.envs.anchors import anchors_behind

    began = time.time()
    try:
        start, furthest = map(np.asarray, furthest_x(args.env, args.episodes, args.length, args.seed))
    except ConfigError as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    lines = [f"# The anchor task on {args.env}: what a random policy reaches", "",
             f"`python experiments/studies/anchor_drift.py --env {args.env} --episodes {args.episodes} "
             f"--length {args.length} --seed {args.seed}`: uniform random actions (a run's first "
             f"learning_starts steps) for {args.episodes} episodes of {args.length} steps. "
             f"Furthest torso x per episode: median {np.median(furthest):.2f} m, 90th percentile "
             f"{np.percentile(furthest, 90):.2f} m, max {furthest.max():.2f} m "
             f"({time.time() - began:.0f} s here).", "",
             "| anchor interval (m) | episodes passing >= 1 anchor | mean anchors passed |",
             "|---|---|---|"]
    for interval in args.intervals:
        # as the wrapper counts: anchors at or behind the start pay nothing
        passed = np.asarray(anchors_behind(furthest, interval) - anchors_behind(start, interval))
        lines.append(f"| {interval:g} | {np.mean(passed >= 1):.1%} | {passed.mean():.2f} |")
    os.makedirs(os.path.dirname(args.out), exist_ok=True)
    with open(args.out, "w") as fh:
        fh.write("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
