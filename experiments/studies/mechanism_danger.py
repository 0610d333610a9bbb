"""The danger table of one checkpoint: does curiosity mark the states just before a fall?

    python experiments/studies/mechanism_danger.py RUN_DIR [--step S] [--episodes 30] [--out FILE]

For every run of RUN_DIR (each seed) and three sources of states: `deterministic` and
`sampling` episodes of the run's own policy at checkpoint S (default: the latest), in the
run's own env, `--episodes` of each from the same starts; and `buffer`, the transitions the
replay buffer holds at S, in their order of collection (random phase included). Every state
is scored by the run's own curiosity model as the learner reads it at S: z = (c - mu) / sigma
under its statistics, the level k = clip(round(z), -K, K). Per level, one CSV row: how many
states and their share, the share of them within 10 and within 50 steps of a termination
(the episode's end by the env's `done`, not by the time limit: a state from whose step the
episode terminates is 1 step away), the policy's mean entropy there (-log pi of one fresh
sample per state) and mean temperature alpha(s); a row `all` per source, and each source's
episode and termination counts. SAC runs need a model to be scored by: train them with a
diagnostic one (`algo=sac curiosity=xrnd`, which leaves SAC bitwise as it is).

The experiments/campaigns/mechanism_campaign.py programs run this at 50K, 100K and 200K steps and
publish each table with their results (run directories are not kept); experiments/
mechanism_report.py reads the tables.
"""

from __future__ import annotations

import argparse
import csv
import os
import sys

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
SOURCES = ("deterministic", "sampling", "buffer")
NEAR = (10, 50)  # "within N steps of a termination"
EPISODES = 30  # per source and run
ROLLOUT_SEED = 0  # episodes' starts and sampled actions: fixed, so a table is a function of S
BLOCK = 8192  # states scored per compiled call
COLUMNS = ("step", "seed", "source", "level", "states", "share",
           *(f"within_{n}" for n in NEAR), "entropy", "alpha", "episodes", "terminations")


def steps_to_termination(terminated: np.ndarray, ended: np.ndarray) -> np.ndarray:
    """float [T] for the states of one stream (one env's, in time order) from its flags [T]:
    the steps from each state to the termination that ends its episode (1: the step from it
    terminates); inf where its episode ends by the time limit or not within the stream."""
    terminated, ended = np.asarray(terminated, bool), np.asarray(ended, bool) | terminated
    t = np.arange(len(ended))
    ends = np.flatnonzero(ended)
    after = np.searchsorted(ends, t)  # the first end at or after each step
    left = np.full(len(t), np.inf)
    has = after < len(ends)
    end = ends[after[has]]
    left[has] = np.where(terminated[end], end - t[has] + 1, np.inf)
    return left


def level_rows(levels: np.ndarray, left: np.ndarray, entropy: np.ndarray, alpha: np.ndarray,
               num_levels: int) -> list[dict]:
    """One row per level that has states (k = -K..K, in order), then `all`: states, share,
    within_<n> (share of the level's states at most n steps from a termination), the mean
    entropy and alpha."""
    rows = []
    total = len(levels)
    for level in [*range(-num_levels, num_levels + 1), "all"]:
        mask = np.ones(total, bool) if level == "all" else levels == level
        count = int(mask.sum())
        if count == 0:
            continue
        rows.append({"level": level, "states": count, "share": count / total,
                     **{f"within_{n}": float(np.mean(left[mask] <= n)) for n in NEAR},
                     "entropy": float(np.mean(entropy[mask])), "alpha": float(np.mean(alpha[mask]))})
    return rows


def _text(value) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def write_rows(path: str, rows: list[dict]) -> None:
    """The table as CSV, whole or not at all (a stopped analysis leaves no partial file)."""
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".tmp", "w", newline="") as fh:
        writer = csv.DictWriter(fh, fieldnames=COLUMNS, lineterminator="\n")
        writer.writeheader()
        writer.writerows({k: _text(row[k]) for k in COLUMNS} for row in rows)
    os.replace(path + ".tmp", path)


def read_rows(path: str) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


# ---------------------------------------------------------------- from a checkpoint

def load(run_dir: str, step: int | None):
    """(config, env, learner state batched over the runs, the buffer's leaves, step)."""
    import jax
    import jax.numpy as jnp

    from catsac_jax import envs, rundir
    from catsac_jax.algo import learner
    from catsac_jax.rundir import checkpoints

    cfg = rundir.run_config(run_dir)
    env = envs.from_config(cfg)
    leaves, step = checkpoints.load_leaves(run_dir, ("learner.", "buffer."), step)
    key = jax.ShapeDtypeStruct((2,), jnp.uint32)
    template = jax.eval_shape(
        lambda k: learner.init(cfg, env.observation_size, env.action_size, k), key)
    paths, treedef = jax.tree_util.tree_flatten_with_path(template)
    values = []
    for path, _ in paths:
        name = "learner." + checkpoints.leaf_name(path)
        if name not in leaves:
            raise rundir.RunDirError(f"the checkpoint at step {step} of {run_dir} has no {name}")
        values.append(jnp.asarray(leaves[name]))
    state = jax.tree_util.tree_unflatten(treedef, values)
    if state.spec.curiosity is None:
        raise rundir.RunDirError(f"{run_dir} trains no curiosity model to score its states by: "
                                 "train SAC with a diagnostic one (algo=sac curiosity=xrnd)")
    if learner.state_scorer(state) is None:
        raise rundir.RunDirError(f"{run_dir}'s curiosity model ({state.spec.curiosity.name}) "
                                 "scores transitions, not states")
    buffer = {name[len("buffer."):]: leaves[name] for name in leaves if name.startswith("buffer.")}
    return cfg, env, state, buffer, step


def _scorer(state):
    """Jitted (learner state [R], obs [R, n, d], key [R, 2]) -> levels, entropy, alpha [R, n]."""
    import jax
    import jax.numpy as jnp

    from catsac_jax.algo import distributions, learner, temperature

    spec = state.spec

    def one(ls, obs, key):
        z = learner.normalised_curiosity(ls, learner.state_scorer(ls)(obs))
        mean, log_std = learner.networks(spec).actor.apply(ls.actor.params, obs)
        _, log_pi = distributions.sample(key, mean, log_std)
        la = temperature.log_alpha(ls.temperature.params, z, spec.temperature, spec.num_levels)
        return temperature.level_index(z, spec.num_levels), -log_pi, jnp.exp(la)

    return jax.jit(jax.vmap(one))


def score(state, obs: np.ndarray, key) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Levels, entropy and alpha [R, n] of observations [R, n, d], scored in blocks."""
    import jax

    scorer = _scorer(state)
    runs, n = obs.shape[:2]
    out = [[], [], []]
    for b, start in enumerate(range(0, n, BLOCK)):
        block = obs[:, start:start + BLOCK]
        pad = BLOCK - block.shape[1]
        if pad:
            block = np.concatenate([block, np.zeros((runs, pad, obs.shape[2]), obs.dtype)], axis=1)
        keys = jax.random.split(jax.random.fold_in(key, b), runs)
        for part, value in zip(out, scorer(state, block, keys), strict=True):
            part.append(np.asarray(value)[:, :BLOCK - pad])
    return tuple(np.concatenate(part, axis=1) for part in out)


def rollouts(env, state, episodes: int, episode_length: int, key, deterministic: bool):
    """obs [T, R, E, d], alive and terminated [T, R, E] of each run's policy."""
    import jax

    from catsac_jax import envs
    from catsac_jax.algo import learner

    runs = state.key.shape[0]
    k_start, k_act = jax.random.split(key)
    starts = jax.random.split(k_start, runs)
    policies = jax.vmap(learner.policy_action)

    def policy(obs, t):
        if deterministic:
            return policies(state, obs)
        keys = jax.random.split(jax.random.fold_in(k_act, t), runs)
        return policies(state, obs, keys)

    record = jax.jit(lambda: envs.record_episodes(env, policy, starts, episodes, episode_length))
    return tuple(np.asarray(x) for x in record())


def buffer_streams(buffer: dict, num_envs: int):
    """obs [R, n, d], steps to a termination [R, n] and (episodes, terminations) per run of the
    stored transitions, oldest first. Each loop step writes one slot per env, so the order's
    positions p of one residue p % num_envs are one env's transitions in time order, whether
    or not num_envs divides the capacity (which env a residue is changes no row)."""
    size, ptr = np.asarray(buffer["size"]), np.asarray(buffer["ptr"])
    data_obs, term, trunc = (np.asarray(buffer[f"data.{f}"]) for f in ("obs", "terminated", "truncated"))
    if len(set(size.tolist())) != 1:
        raise ValueError("the runs' buffers hold different numbers of transitions")
    filled, capacity = int(size[0]), data_obs.shape[1]
    obs, left, counts = [], [], []
    for r in range(data_obs.shape[0]):
        start = int(ptr[r]) if filled == capacity else 0  # a full buffer's oldest slot is ptr
        order = (start + np.arange(filled)) % capacity
        stream_term, stream_trunc = term[r, order], trunc[r, order]
        run_left = np.empty(filled)
        for j in range(num_envs):
            run_left[j::num_envs] = steps_to_termination(stream_term[j::num_envs],
                                                         stream_trunc[j::num_envs])
        obs.append(data_obs[r, order])
        left.append(run_left)
        counts.append((int(np.sum(stream_term | stream_trunc)), int(np.sum(stream_term))))
    return np.stack(obs), np.stack(left), counts


def table(run_dir: str, step: int | None = None, episodes: int = EPISODES) -> list[dict]:
    """The danger rows of every run of RUN_DIR at checkpoint `step` (default: the latest)."""
    import jax

    from catsac_jax.config import members

    cfg, env, state, buffer, step = load(run_dir, step)
    seeds = [seed for _, seed in members(cfg)]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"{run_dir} is a sweep: the table names runs by seed only")
    num_levels = state.spec.num_levels
    base = jax.random.PRNGKey(ROLLOUT_SEED)
    rows = []
    for source in SOURCES:
        k_source = jax.random.fold_in(base, SOURCES.index(source))
        if source == "buffer":
            obs, left, counts = buffer_streams(buffer, cfg.num_envs)
            masks = [np.ones(obs.shape[1], bool)] * obs.shape[0]
        else:
            # both policies from the same starts: only the actions differ
            rec_obs, alive, terminated = rollouts(env, state, episodes, cfg.episode_length, base,
                                                  source == "deterministic")
            obs = np.moveaxis(rec_obs, 0, 2).reshape(rec_obs.shape[1], -1, rec_obs.shape[-1])
            per_episode = np.moveaxis(terminated, 0, 2)  # [R, E, T]
            left = np.stack([np.stack([steps_to_termination(e, e) for e in run])
                             for run in per_episode]).reshape(obs.shape[0], -1)
            masks = list(np.moveaxis(alive, 0, 2).reshape(obs.shape[0], -1))
            counts = [(episodes, int(np.sum(np.any(run, axis=1)))) for run in per_episode]
        levels, entropy, alpha = score(state, obs, k_source)
        for r, seed in enumerate(seeds):
            m = masks[r]
            for row in level_rows(levels[r][m], left[r][m], entropy[r][m], alpha[r][m], num_levels):
                rows.append({"step": step, "seed": seed, "source": source, **row,
                             "episodes": counts[r][0], "terminations": counts[r][1]})
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("run_dir", metavar="RUN_DIR")
    parser.add_argument("--step", type=int, help="a kept checkpoint (default: the latest)")
    parser.add_argument("--episodes", type=int, default=EPISODES,
                        help=f"deterministic and sampling episodes per run (default {EPISODES})")
    parser.add_argument("--out", help="the CSV to write (default RUN_DIR/danger-<step>.csv)")
    args = parser.parse_args(argv)
    sys.path.insert(0, REPO)  # this checkout's catsac_jax
    from catsac_jax import enable_compilation_cache, rundir
    from catsac_jax.config import ConfigError

    run_dir = rundir.user_path(args.run_dir)
    if args.episodes < 1:
        print(f"error: --episodes {args.episodes} must be >= 1", file=sys.stderr)
        return 2
    enable_compilation_cache()
    try:
        rows = table(run_dir, args.step, args.episodes)
    except (rundir.RunDirError, ConfigError, ValueError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 2
    out = args.out or os.path.join(run_dir, f"danger-{rows[0]['step']}.csv")
    write_rows(out, rows)
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
