"""One environment transition (or a batch of them): what the envs produce, the replay buffer
stores and the learner trains on."""

from __future__ import annotations

import jax.numpy as jnp
from flax import struct


@struct.dataclass
class Transition:
    """One transition, or a batch of them along leading axes.

    `terminated` (the MDP ended: no bootstrap) and `truncated` (time limit: bootstrap from the
    true `next_obs`) are kept apart all the way into the critic target.
    """

    obs: jnp.ndarray  # [..., obs_dim] float32
    action: jnp.ndarray  # [..., act_dim] float32
    reward: jnp.ndarray  # [...] float32
    next_obs: jnp.ndarray  # [..., obs_dim] float32
    terminated: jnp.ndarray  # [...] bool
    truncated: jnp.ndarray  # [...] bool


def example_transition(obs_dim: int, act_dim: int) -> Transition:
    """An unbatched zero transition with the stored dtypes: the buffer's per-field layout."""
    return Transition(
        obs=jnp.zeros((obs_dim,), jnp.float32),
        action=jnp.zeros((act_dim,), jnp.float32),
        reward=jnp.zeros((), jnp.float32),
        next_obs=jnp.zeros((obs_dim,), jnp.float32),
        terminated=jnp.zeros((), jnp.bool_),
        truncated=jnp.zeros((), jnp.bool_),
    )
