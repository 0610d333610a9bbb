"""Vectorised Brax environments with auto-reset that keep termination and truncation apart.

Brax's own wrappers replace the observation of a finished episode with the reset one, so the
true s' of a time-limit truncation is lost. Here `step` returns the transition with the true
next observation first, then resets the finished environments (from a fresh `reset` draw).
"""

from __future__ import annotations

import contextlib
import io
import warnings

import jax
import jax.numpy as jnp
from flax import struct

# MJX prints a notice about its optional warp backend on import; it is not ours to show.
with contextlib.redirect_stdout(io.StringIO()):
    from brax import envs as brax_envs

from catsac_jax.config import ConfigError
from catsac_jax.transition import Transition

BACKENDS = ("mjx", "generalized", "positional", "spring")


def names() -> list[str]:
    """Every environment brax.envs registers."""
    return sorted(brax_envs._envs)  # brax keeps its registry here; there is no public getter


def check(name: str, backend: str) -> None:
    """ConfigError (one line) unless `name` is a Brax environment and `backend` a backend."""
    if name not in brax_envs._envs:
        raise ConfigError(f"env={name} is not a Brax environment; choose one of: {', '.join(names())}")
    if backend not in BACKENDS:
        raise ConfigError(f"backend={backend} is not one of: {', '.join(BACKENDS)}")


class _SizedEnv(brax_envs.Wrapper):
    """A Brax environment whose observation size is worked out once, from shapes: Brax's own
    property runs a whole reset each time it is read (eagerly outside a trace: ~40 s for
    ant/mjx on a slow CPU; traced again inside every program that reads it)."""

    def __init__(self, env: brax_envs.Env):
        super().__init__(env)
        key = jax.ShapeDtypeStruct((2,), jnp.uint32)
        self._observation_size = jax.eval_shape(env.reset, key).obs.shape[-1]

    @property
    def observation_size(self) -> int:
        return self._observation_size


def make(name: str, backend: str) -> brax_envs.Env:
    """A Brax environment, unbatched and without Brax's training wrappers (whose auto-reset
    loses the true s' of a truncation); only its observation size is read once, from shapes."""
    check(name, backend)
    with warnings.catch_warnings():  # brax warns on every load that it is unmaintained
        warnings.filterwarnings("ignore", message="Brax System", category=UserWarning)
        return _SizedEnv(brax_envs.get_environment(name, backend=backend))


@struct.dataclass
class EnvState:
    """N environments of one seed."""

    brax: brax_envs.State  # batched [N]
    steps: jnp.ndarray  # int32 [N]: steps taken in the current episode
    episode_return: jnp.ndarray  # float32 [N]: reward summed over the current episode


def _strong(tree):
    """Drop weak types (Brax resets return some) so the scan carry has one fixed type."""
    return jax.tree.map(lambda x: jnp.asarray(x, x.dtype), tree)


def _obs(state: brax_envs.State) -> jnp.ndarray:
    return state.obs.astype(jnp.float32)


def _reset_brax(env: brax_envs.Env, keys: jax.Array) -> brax_envs.State:
    brax_state = _strong(jax.vmap(env.reset)(keys))
    return brax_state.replace(obs=_obs(brax_state))


def reset(env: brax_envs.Env, key: jax.Array, num_envs: int) -> EnvState:
    return EnvState(brax=_reset_brax(env, jax.random.split(key, num_envs)),
                    steps=jnp.zeros((num_envs,), jnp.int32),
                    episode_return=jnp.zeros((num_envs,), jnp.float32))


def _select(mask: jnp.ndarray, on_true, on_false):
    """Per-environment select over matching pytrees with leading axis N."""
    def pick(a, b):
        return jnp.where(mask.reshape(mask.shape + (1,) * (a.ndim - 1)), a, b)

    return jax.tree.map(pick, on_true, on_false)


def step(env: brax_envs.Env, state: EnvState, action: jnp.ndarray, reset_keys: jax.Array,
         episode_length: int) -> tuple[EnvState, Transition, jnp.ndarray, jnp.ndarray]:
    """Step N envs with action [N, act_dim].

    Returns (next state, transitions [N], done [N], return of the episode that just ended [N]).
    An episode ends by termination (the env's `done`) or by truncation at `episode_length`
    steps; finished environment j restarts from a fresh reset drawn with `reset_keys[j]`.
    The resets are computed only on steps where some episode ended (call this outside any
    vmap, over all environments at once, so that the branch stays a real `lax.cond`).
    """
    stepped = _strong(jax.vmap(env.step)(state.brax, action))
    stepped = stepped.replace(obs=_obs(stepped))
    steps = state.steps + 1
    terminated = stepped.done > 0.5
    truncated = (steps >= episode_length) & ~terminated
    transition = Transition(
        obs=state.brax.obs, action=action.astype(jnp.float32),
        reward=stepped.reward.astype(jnp.float32), next_obs=stepped.obs,
        terminated=terminated, truncated=truncated,
    )
    episode_return = state.episode_return + transition.reward
    done = terminated | truncated
    brax_next = jax.lax.cond(jnp.any(done),
                             lambda: _select(done, _reset_brax(env, reset_keys), stepped),
                             lambda: stepped)
    next_state = EnvState(
        brax=brax_next,
        steps=jnp.where(done, 0, steps),
        episode_return=jnp.where(done, 0.0, episode_return),
    )
    return next_state, transition, done, episode_return


def evaluate(env: brax_envs.Env, policy, key: jax.Array, episodes: int,
             episode_length: int) -> jnp.ndarray:
    """Returns [episodes] of full episodes (up to `episode_length` steps, stopping at
    termination) of the deterministic `policy(obs [E, obs_dim]) -> action [E, act_dim]`,
    run in parallel."""
    start = reset(env, key, episodes).brax

    def one_step(carry, _):
        brax_state, total, alive = carry
        nxt = _strong(jax.vmap(env.step)(brax_state, policy(_obs(brax_state))))
        total = total + jnp.where(alive, nxt.reward, 0.0)
        alive = alive & (nxt.done < 0.5)
        return (nxt, total, alive), None

    init = (start, jnp.zeros((episodes,), jnp.float32), jnp.ones((episodes,), jnp.bool_))
    (_, total, _), _ = jax.lax.scan(one_step, init, None, length=episode_length)
    return total
