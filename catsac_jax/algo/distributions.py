"""The tanh-squashed diagonal Gaussian policy distribution (docs/algorithm.md sec. 1)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

# A Python float, not a jnp constant: importing the package must not start JAX's backends
# (jax.distributed.initialize has to come first in a multi-process run).
_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)


def tanh_log_det(u: jnp.ndarray) -> jnp.ndarray:
    """log |d tanh(u) / du| = log(1 - tanh(u)^2), summed over the last axis.

    Uses 2 * (log 2 - u - softplus(-2u)), which stays finite where tanh(u) rounds to +-1.
    """
    return jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), axis=-1)


def gaussian_log_prob(mean: jnp.ndarray, log_std: jnp.ndarray, u: jnp.ndarray) -> jnp.ndarray:
    """Diagonal Gaussian log-density of pre-squash u, summed over the last axis."""
    z = (u - mean) * jnp.exp(-log_std)
    return jnp.sum(-0.5 * z**2 - log_std - _HALF_LOG_2PI, axis=-1)


def log_prob(mean: jnp.ndarray, log_std: jnp.ndarray, u: jnp.ndarray) -> jnp.ndarray:
    """log pi(tanh(u)) by change of variables: Gaussian log-density minus the tanh Jacobian."""
    return gaussian_log_prob(mean, log_std, u) - tanh_log_det(u)


def sample(key: jax.Array, mean: jnp.ndarray, log_std: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
    """Reparameterised sample a = tanh(mean + std * eps) and its log-probability [...]."""
    u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape, mean.dtype)
    return jnp.tanh(u), log_prob(mean, log_std, u)


def mode(mean: jnp.ndarray) -> jnp.ndarray:
    """The deterministic action used for evaluation: tanh of the Gaussian mean."""
    return jnp.tanh(mean)
