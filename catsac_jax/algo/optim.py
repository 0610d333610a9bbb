"""The one gradient helper shared by the actor, critics, temperature table and curiosity model.

Adam is `scale_by_adam` followed by a step of -lr; the learning rate is passed in as a traced
value rather than baked into the transform, so a sweep over it is a vmap, not a recompile.
Together this is exactly `optax.adam(lr)`.
"""

from __future__ import annotations

import jax
import optax

_ADAM = optax.scale_by_adam()


def init(params) -> optax.OptState:
    return _ADAM.init(params)


def step(params, opt_state: optax.OptState, grads, lr):
    """One Adam step; returns (new params, new optimizer state)."""
    updates, opt_state = _ADAM.update(grads, opt_state, params)
    params = optax.apply_updates(params, jax.tree.map(lambda u: -lr * u, updates))
    return params, opt_state
