"""SAC losses (paper Eq. 2-4; docs/algorithm.md sec. 1). They know nothing about loops or devices."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from catsac_jax.algo import distributions
from catsac_jax.algo.networks import Actor, TwinCritic
from catsac_jax.algo.transition import Transition


def critic_target(
    reward: jnp.ndarray, terminated: jnp.ndarray, gamma, next_q_min: jnp.ndarray,
    next_alpha: jnp.ndarray, next_log_pi: jnp.ndarray,
) -> jnp.ndarray:
    """Eq. 3: y = r + gamma (1 - terminated) (min_i Qtarg_i(s', a') - alpha(s') log pi(a'|s')).

    Only termination stops the bootstrap; a time-limit truncation bootstraps from s'.
    All arguments [B]; the result is a constant for the critic loss.
    """
    not_done = 1.0 - terminated.astype(reward.dtype)
    soft_value = next_q_min - next_alpha * next_log_pi
    return jax.lax.stop_gradient(reward + gamma * not_done * soft_value)


def critic_loss(params, critic: TwinCritic, batch: Transition, target: jnp.ndarray):
    """Eq. 2 for both critics: sum_i mean_B (Q_i(s, a) - y)^2."""
    q = critic.apply(params, batch.obs, batch.action)  # [B, 2]
    loss = jnp.sum(jnp.mean((q - target[:, None]) ** 2, axis=0))
    return loss, {"q_mean": jnp.mean(q)}


def actor_loss(params, actor: Actor, critic: TwinCritic, critic_params, obs: jnp.ndarray,
               alpha: jnp.ndarray, key: jax.Array):
    """Eq. 4: mean_B[alpha(s) log pi(a|s) - min_i Q_i(s, a)], a ~ pi(.|s) reparameterised.

    `alpha` [B] is a constant here; the critic parameters receive no gradient.
    """
    mean, log_std = actor.apply(params, obs)
    action, log_pi = distributions.sample(key, mean, log_std)
    q_min = jnp.min(critic.apply(critic_params, obs, action), axis=-1)
    loss = jnp.mean(jax.lax.stop_gradient(alpha) * log_pi - q_min)
    return loss, {"log_pi": log_pi}
