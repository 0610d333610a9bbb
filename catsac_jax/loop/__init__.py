"""The compiled training loop: `train_chunk` runs `eval_every` env steps of every seed in one
`lax.scan`; `evaluate` runs the deterministic policy. Both are pure.

Seeds are a leading vmap axis of `TrainState`. The global env-step counter `t` is the same
for every seed, so it travels unbatched beside the state: the branches on it (random phase,
learning, curiosity cadence) stay real `lax.cond`s rather than both-sides selects. For the
same reason the environments of all seeds step as one flat batch outside the seed vmap, so
that resets run only on steps where some episode ended.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
from flax import struct

from catsac_jax import envs
from catsac_jax.algo import buffer, learner
from catsac_jax.algo.buffer import ReplayBuffer
from catsac_jax.algo.transition import example_transition
from catsac_jax.config import Config


@dataclass(frozen=True)
class LoopSpec:
    """Static shape of the loop."""

    num_envs: int
    updates_per_step: int
    learning_starts: int
    batch_size: int
    curiosity_batches: int
    curiosity_update_every: int
    episode_length: int
    chunk_steps: int  # loop steps per chunk = eval_every / num_envs
    eval_episodes: int
    cache_curiosity: bool  # keep c(s), c(s') of every stored transition (curiosity_cache=buffer)

    @classmethod
    def from_config(cls, cfg: Config) -> LoopSpec:
        return cls(cfg.num_envs, cfg.updates_per_step, cfg.learning_starts, cfg.batch_size,
                   cfg.curiosity_batches, cfg.curiosity_update_every, cfg.episode_length,
                   cfg.eval_every // cfg.num_envs, cfg.eval_episodes,
                   cfg.curiosity != "none" and cfg.curiosity_cache == "buffer")


NONFINITE = "nonfinite"  # summary entry of the divergence check (see train_chunk)
REFRESH_BLOCK = 4096  # stored states scored per block when the curiosity cache is refreshed


@struct.dataclass
class CuriosityCache:
    """Raw curiosity of every stored transition under the current curiosity model.

    Exact, not approximate: the model changes only at curiosity updates, after which every
    filled slot is rescored (see `refresh_cache`); transitions stored in between are scored
    when stored.
    """

    c_obs: jnp.ndarray  # float32 [capacity]: c(s)
    c_next: jnp.ndarray  # float32 [capacity]: c(s')


@struct.dataclass
class TrainState:
    """Everything one seed's training needs; checkpointing it makes resuming exact."""

    learner: learner.LearnerState
    buffer: ReplayBuffer
    env: envs.EnvState
    key: jax.Array  # raw uint32 [2]
    eval_key: jax.Array  # fixed per seed; folded with the step at each evaluation
    cache: CuriosityCache | None = None  # with curiosity_cache=buffer


def seed_keys(seed: int, seeds: int) -> jax.Array:
    """[seeds, 2] keys; seed i of a K-seed run gets the key of a 1-seed run with seed + i."""
    return jnp.stack([jax.random.PRNGKey(seed + i) for i in range(seeds)])


def init(cfg: Config, env, key: jax.Array, hp: learner.Hyper | None = None) -> TrainState:
    """One seed's fresh state (vmap it over `seed_keys`); `hp` replaces the config's
    hyperparameters (one grid point of a sweep)."""
    k_learner, k_env, k_loop, k_eval = jax.random.split(key, 4)
    learner_state = learner.init(cfg, env.observation_size, env.action_size, k_learner)
    if hp is not None:
        learner_state = learner_state.replace(hp=hp)
    cache = None
    if LoopSpec.from_config(cfg).cache_curiosity:
        cache = CuriosityCache(jnp.zeros((cfg.buffer_size,), jnp.float32),
                               jnp.zeros((cfg.buffer_size,), jnp.float32))
    return TrainState(
        learner=learner_state,
        buffer=buffer.init(example_transition(env.observation_size, env.action_size),
                           cfg.buffer_size),
        env=envs.reset(env, k_env, cfg.num_envs),
        key=k_loop,
        eval_key=k_eval,
        cache=cache,
    )


def _zeros_like_output(fn, *args):
    """Zeros shaped like the metrics `fn(*args)` would return, for the branch that skips it."""
    shapes = jax.eval_shape(functools.partial(fn, *args[:1]), *args[1:])[1]
    return jax.tree.map(lambda s: jnp.zeros(s.shape, s.dtype), shapes)


def _updates(spec: LoopSpec, ts: TrainState, key: jax.Array):
    """`updates_per_step` SAC updates on fresh minibatches; metrics averaged over them."""
    def one(state, k):
        idx = buffer.sample_indices(ts.buffer, k, (spec.batch_size,))
        batch = buffer.gather(ts.buffer, idx)
        cached = None if ts.cache is None else (ts.cache.c_obs[idx], ts.cache.c_next[idx])
        return learner.update(state, batch, cached)

    keys = jax.random.split(key, spec.updates_per_step)
    if spec.updates_per_step == 1:  # the same values; XLA's loop removal drops the ops' metadata
        return one(ts.learner, keys[0])
    state, metrics = jax.lax.scan(one, ts.learner, keys)
    return state, jax.tree.map(lambda m: jnp.mean(m, axis=0), metrics)


def refresh_cache(learner_state: learner.LearnerState, buf: ReplayBuffer, cache: CuriosityCache,
                  num_envs: int) -> CuriosityCache:
    """Rescore the filled slots [0, size) under the current model, in blocks (only as many
    blocks as are filled).

    For a model that scores states (RND, X-RND) each stored observation is scored once: in
    env j's stream, s' of slot i is s of slot i + num_envs, except where the episode ended
    there (s' is then the final observation, not the reset one) or where slot i is among the
    newest num_envs (its successor is not stored yet). Only those few s' are scored apart.
    Other models score every stored transition (s, a, s')."""
    block = min(REFRESH_BLOCK, buf.capacity)
    filled_blocks = lambda count: (count + block - 1) // block  # noqa: E731

    def block_start(b):  # the last block may overlap the one before it
        return jnp.minimum(b * block, buf.capacity - block)

    def rows(b):
        return jax.tree.map(lambda x: jax.lax.dynamic_slice_in_dim(x, block_start(b), block),
                            buf.data)

    def put(values, b, into):
        return jax.lax.dynamic_update_slice_in_dim(into, values, block_start(b), 0)

    score_states = learner.state_scorer(learner_state)
    if score_states is None:
        def transitions_block(b, cache):
            c_obs, c_next = learner.curiosity_of(learner_state, rows(b))
            return CuriosityCache(put(c_obs, b, cache.c_obs), put(c_next, b, cache.c_next))

        return jax.lax.fori_loop(0, filled_blocks(buf.size), transitions_block, cache)

    c_obs = jax.lax.fori_loop(0, filled_blocks(buf.size),
                              lambda b, c: put(score_states(rows(b).obs), b, c), cache.c_obs)
    slots = jnp.arange(buf.capacity, dtype=jnp.int32)
    newest = (slots - buf.ptr) % buf.capacity >= buf.capacity - num_envs
    apart = (buf.data.terminated | buf.data.truncated | newest) & (slots < buf.size)
    # The slots scored apart, first, padded with `capacity` (an index the scatter drops) so
    # that every block slices whole.
    apart_slots = jnp.nonzero(apart, size=buf.capacity + block, fill_value=buf.capacity)[0]

    def apart_block(b, c_next):
        idx = jax.lax.dynamic_slice_in_dim(apart_slots, b * block, block)
        s_next = jnp.take(buf.data.next_obs, idx, axis=0, mode="fill", fill_value=0)
        return c_next.at[idx].set(score_states(s_next), mode="drop")

    c_next = jax.lax.fori_loop(0, filled_blocks(jnp.sum(apart, dtype=jnp.int32)), apart_block,
                               c_obs[(slots + num_envs) % buf.capacity])
    return CuriosityCache(c_obs, c_next)


def _curiosity(spec: LoopSpec, ts: TrainState, key: jax.Array):
    idx = buffer.sample_indices(ts.buffer, key, (spec.curiosity_batches, spec.batch_size))
    batches = buffer.gather(ts.buffer, idx)
    # A model that acts on nothing (diagnostics beside SAC) draws its randomness from the
    # loop's stream, not the learner's: SAC's updates then see the keys they see without it.
    model_key = None if ts.learner.spec.curiosity_acts else jax.random.fold_in(key, 1)
    if ts.cache is None:
        learner_state, metrics = learner.curiosity_update(ts.learner, batches, model_key)
        return (learner_state, None), metrics
    # With the cache, the statistics' states are scored by the refresh anyway: gather them.
    learner_state, metrics = learner.train_curiosity(ts.learner, batches, model_key)
    cache = refresh_cache(learner_state, ts.buffer, ts.cache, spec.num_envs)
    learner_state, stats_metrics = learner.refresh_statistics(learner_state, cache.c_obs[idx])
    return (learner_state, cache), {**metrics, **stats_metrics}


def _learning(spec: LoopSpec, t_next: jnp.ndarray) -> jnp.ndarray:
    """Whether the loop step ending at env step t_next runs SAC updates."""
    return t_next >= spec.learning_starts


def _curiosity_due(spec: LoopSpec, t: jnp.ndarray, t_next: jnp.ndarray) -> jnp.ndarray:
    """Whether a multiple of curiosity_update_every falls in (t, t_next] with a batch stored."""
    every = spec.curiosity_update_every
    return (t_next // every > t // every) & (t_next >= spec.batch_size)


def _act(spec: LoopSpec, env, ts: TrainState, t: jnp.ndarray):
    """One seed's actions [N, act_dim] at global env step t (unbatched), and the step's keys."""
    key, k_act, k_env, k_update, k_curiosity = jax.random.split(ts.key, 5)
    obs = ts.env.brax.obs
    action = jax.lax.cond(
        t < spec.learning_starts,
        lambda: jax.random.uniform(k_act, (spec.num_envs, env.action_size), jnp.float32, -1.0, 1.0),
        lambda: learner.policy_action(ts.learner, obs, k_act),
    )
    reset_keys = jax.random.split(k_env, spec.num_envs)
    return ts.replace(key=key), action, reset_keys, k_update, k_curiosity


def _store_and_learn(spec: LoopSpec, ts: TrainState, transition, k_update, k_curiosity, t):
    """One seed: store the step's transitions [N], then its updates and curiosity update."""
    cache = ts.cache
    if cache is not None:  # score the new transitions with the current curiosity model
        idx = buffer.write_indices(ts.buffer, spec.num_envs)
        c_obs, c_next = learner.curiosity_of(ts.learner, transition)
        cache = CuriosityCache(cache.c_obs.at[idx].set(c_obs), cache.c_next.at[idx].set(c_next))
    ts = ts.replace(buffer=buffer.add(ts.buffer, transition), cache=cache)
    t_next = t + spec.num_envs

    update_zeros = _zeros_like_output(_updates, spec, ts, k_update)
    learner_state, update_metrics = jax.lax.cond(
        _learning(spec, t_next),
        lambda: _updates(spec, ts, k_update),
        lambda: (ts.learner, update_zeros),
    )
    ts = ts.replace(learner=learner_state)

    curiosity_metrics = {}
    if ts.learner.spec.curiosity is not None:
        curiosity_zeros = _zeros_like_output(_curiosity, spec, ts, k_curiosity)
        (learner_state, cache), curiosity_metrics = jax.lax.cond(
            _curiosity_due(spec, t, t_next), lambda: _curiosity(spec, ts, k_curiosity),
            lambda: ((ts.learner, ts.cache), curiosity_zeros))
        ts = ts.replace(learner=learner_state, cache=cache)
    return ts, dict(update=update_metrics, curiosity=curiosity_metrics)


def _loop_step(spec: LoopSpec, env, ts: TrainState, t: jnp.ndarray):
    """Every seed acts (vmapped), all seeds' envs step as one flat batch (so that resets run
    only on steps where an episode ended), then every seed stores and learns (vmapped)."""
    seeds, n = ts.key.shape[0], spec.num_envs
    ts, action, reset_keys, k_update, k_curiosity = jax.vmap(
        lambda s: _act(spec, env, s, t))(ts)
    flat = lambda x: x.reshape((seeds * n,) + x.shape[2:])  # noqa: E731
    per_seed = lambda x: x.reshape((seeds, n) + x.shape[1:])  # noqa: E731
    env_state, transition, done, episode_return = envs.step(
        env, jax.tree.map(flat, ts.env), flat(action), flat(reset_keys), spec.episode_length)
    ts = ts.replace(env=jax.tree.map(per_seed, env_state))
    transition = jax.tree.map(per_seed, transition)
    ts, out = jax.vmap(lambda s, tr, ku, kc: _store_and_learn(spec, s, tr, ku, kc, t))(
        ts, transition, k_update, k_curiosity)
    out.update(done=per_seed(done), episode_return=per_seed(episode_return),
               transition_finite=jax.vmap(_all_finite)(transition))
    return ts, out


def _all_finite(tree) -> jnp.ndarray:
    """Whether every floating-point value in `tree` is finite (a scalar bool)."""
    leaves = [jnp.all(jnp.isfinite(x)) for x in jax.tree.leaves(tree)
              if jnp.issubdtype(x.dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves)) if leaves else jnp.bool_(True)


NO_STEP = -1  # in the `nonfinite` summary: no non-finite value in the chunk


def _first_nonfinite(values: jnp.ndarray, active: jnp.ndarray, steps: jnp.ndarray) -> jnp.ndarray:
    """values [K, S, ...] per loop step and seed, counted where active [K]: the env step
    (from steps [K]) of each seed's first non-finite value, or NO_STEP. [S] int32."""
    finite = values if values.dtype == jnp.bool_ else jnp.isfinite(values)
    bad = ~jnp.all(finite.reshape(finite.shape[:2] + (-1,)), axis=2) & active[:, None]
    return jnp.where(jnp.any(bad, axis=0), steps[jnp.argmax(bad, axis=0)], NO_STEP).astype(jnp.int32)


def _masked_mean(values: jnp.ndarray, mask: jnp.ndarray) -> jnp.ndarray:
    """Mean over axis 0 (the K steps) where mask [K] holds; NaN where it never does."""
    m = mask.reshape(mask.shape + (1,) * (values.ndim - 1)).astype(values.dtype)
    count = jnp.sum(m, axis=0)
    return jnp.where(count > 0, jnp.sum(values * m, axis=0) / jnp.maximum(count, 1), jnp.nan)


def train_chunk(spec: LoopSpec, env, ts: TrainState, t: jnp.ndarray):
    """`spec.chunk_steps` loop steps of every seed (ts batched over seeds, t unbatched int32).

    Returns (state, t + chunk env steps, summary): per-seed means over the chunk of the update
    metrics (over steps that learned), the curiosity metrics (over curiosity updates) and
    `train_return` (over episodes that ended); NaN where there were none. `summary[NONFINITE]`
    maps each checked quantity (the env's transitions, every metric, the parameters at the
    end) to the env step of its first non-finite value per seed, NO_STEP if none.
    """
    def body(carry, _):
        ts, t = carry
        ts, out = _loop_step(spec, env, ts, t)
        t_next = t + spec.num_envs
        out["learned"] = _learning(spec, t_next)
        out["curiosity_due"] = _curiosity_due(spec, t, t_next)
        out["t_next"] = t_next
        return (ts, t_next), out

    (ts, t_end), out = jax.lax.scan(body, (ts, t), None, length=spec.chunk_steps)
    # Divergence is detected here, on device, and reported once per chunk: no host sync.
    steps, always = out["t_next"], jnp.ones_like(out["learned"])
    nonfinite = {"transition": _first_nonfinite(out["transition_finite"], always, steps)}
    nonfinite.update({name: _first_nonfinite(v, out["learned"], steps)
                      for name, v in out["update"].items()})
    nonfinite.update({name: _first_nonfinite(v, out["curiosity_due"], steps)
                      for name, v in out["curiosity"].items()})
    nonfinite["parameters"] = jnp.where(jax.vmap(_all_finite)(ts.learner), NO_STEP,
                                        t_end).astype(jnp.int32)
    summary = {name: _masked_mean(v, out["learned"]) for name, v in out["update"].items()}
    summary.update({name: _masked_mean(v, out["curiosity_due"])
                    for name, v in out["curiosity"].items()})
    summary[NONFINITE] = nonfinite
    done = out["done"].astype(jnp.float32)  # [K steps, S seeds, N envs]
    finished = jnp.sum(done, axis=(0, 2))
    summary["train_return"] = jnp.where(
        finished > 0, jnp.sum(out["episode_return"] * done, axis=(0, 2)) / jnp.maximum(finished, 1),
        jnp.nan)
    summary["episodes"] = finished
    return ts, t_end, summary


def evaluate(spec: LoopSpec, env, ts: TrainState, t: jnp.ndarray) -> jnp.ndarray:
    """Returns [seeds, eval_episodes] of the deterministic policy, all run in parallel."""
    keys = jax.vmap(lambda k: jax.random.fold_in(k, t))(ts.eval_key)
    policies = jax.vmap(learner.policy_action)  # each seed's policy on its own episodes
    returns, _ = envs.evaluate(env, lambda obs: policies(ts.learner, obs), keys,
                               spec.eval_episodes, spec.episode_length)
    return returns
