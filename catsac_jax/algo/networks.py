"""Flax modules: tanh-Gaussian actor, twin critics, RND and ICM networks (Table 2 sizes).

The twin critics are two plain MLPs rather than an `nn.vmap` ensemble: measured on this CPU a
full SAC update was 18% slower with the ensemble (4.96 vs 4.21 ms).
"""

from __future__ import annotations

from collections.abc import Sequence

import flax.linen as nn
import jax.numpy as jnp

from catsac_jax.algo import precision as prec

LOG_STD_MIN = -20.0  # docs/algorithm.md sec. 1 [choice: as in rlkit / tianshou]
LOG_STD_MAX = 2.0


class Dense(nn.Module):
    """`flax.linen.Dense` (same parameters, names and initialisation) computed in `precision`."""

    features: int
    precision: str = "float32"

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        kernel = self.param("kernel", nn.initializers.lecun_normal(),
                            (x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros_init(), (self.features,), jnp.float32)
        return prec.dense(x, kernel, bias, self.precision)


class MLP(nn.Module):
    """ReLU hidden layers, linear output."""

    hidden: Sequence[int]
    out: int
    precision: str = "float32"

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        for width in self.hidden:
            x = nn.relu(Dense(width, self.precision)(x))
        return Dense(self.out, self.precision)(x)


class Actor(nn.Module):
    """Gaussian policy head before the tanh squash: returns (mean, log_std), each [..., act_dim]."""

    hidden: Sequence[int]
    act_dim: int
    precision: str = "float32"

    @nn.compact
    def __call__(self, obs: jnp.ndarray) -> tuple[jnp.ndarray, jnp.ndarray]:
        out = MLP(self.hidden, 2 * self.act_dim, self.precision)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        return mean, jnp.clip(log_std, LOG_STD_MIN, LOG_STD_MAX)


class TwinCritic(nn.Module):
    """Q1 and Q2 as two independent MLPs on [obs, action]; returns [..., 2]."""

    hidden: Sequence[int]
    precision: str = "float32"

    @nn.compact
    def __call__(self, obs: jnp.ndarray, action: jnp.ndarray) -> jnp.ndarray:
        x = jnp.concatenate([obs, action], axis=-1)
        q1 = MLP(self.hidden, 1, self.precision, name="q1")(x)
        q2 = MLP(self.hidden, 1, self.precision, name="q2")(x)
        return jnp.concatenate([q1, q2], axis=-1)


class ICM(nn.Module):
    """Pathak et al. (2017): encoder phi, forward model (phi(s), a) -> phi(s'), inverse model
    (phi(s), phi(s')) -> a. The forward and inverse models have two hidden layers [choice]."""

    hidden: Sequence[int]
    features: int
    act_dim: int
    precision: str = "float32"

    def setup(self):
        self.encoder = MLP(self.hidden, self.features, self.precision)
        head = tuple(self.hidden[:1]) * 2
        self.forward_model = MLP(head, self.features, self.precision)
        self.inverse_model = MLP(head, self.act_dim, self.precision)

    def __call__(self, obs, action, next_obs):
        """Returns (predicted phi(s'), phi(s'), predicted action)."""
        phi = self.encoder(obs)
        phi_next = self.encoder(next_obs)
        phi_next_pred = self.forward_model(jnp.concatenate([phi, action], axis=-1))
        action_pred = self.inverse_model(jnp.concatenate([phi, phi_next], axis=-1))
        return phi_next_pred, phi_next, action_pred
