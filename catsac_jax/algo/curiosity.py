"""Curiosity models (docs/algorithm.md sec. 2 and 4; paper Eq. 6, 7, 10) and their statistics.

A model is three pure functions in `MODELS`, and a fourth for models that score states:
  init(key, spec)                          -> (trained params, fixed params)
  score(trained, fixed, batch, spec)       -> (c(s) [B], c(s') [B])
  loss(trained, fixed, batch, key, hp, spec) -> (scalar, info)
  score_states(trained, fixed, obs, spec)  -> c(s) [B], or None where c depends on more than
                                              the state (ICM scores transitions)
`fixed` holds what no update may touch (the RND target); `hp` holds the traced
hyperparameters (`learner.Hyper`), of which each model reads its own (X-RND: beta, margin).
A new model is its three functions (in a module of its own if they are long) and one entry
in `MODELS`, plus its name in `config.CURIOSITIES` (a test checks that the two agree).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from catsac_jax.algo.networks import ICM, MLP
from catsac_jax.algo.transition import Transition

SIGMA_FLOOR = 1e-6
SYNTH_EPS_HIGH = 1.5  # eps ~ U[0, 1.5]^d (paper Sec. 4.3)
ICM_FORWARD_WEIGHT = 0.2  # loss = 0.2 * forward + 0.8 * inverse [choice: ICM's usual weighting]


@dataclass(frozen=True)
class CuriositySpec:
    """Static description of a curiosity model: which one and its sizes."""

    name: str
    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...]
    features: int
    precision: str = "float32"  # of the networks' matmuls (catsac_jax/algo/precision.py)


@struct.dataclass
class CuriosityStats:
    """mu, sigma of c over the states of the last curiosity update (Alg. 1 line 12)."""

    mu: jnp.ndarray  # float32 scalar
    sigma: jnp.ndarray  # float32 scalar, floored at SIGMA_FLOOR
    ready: jnp.ndarray  # bool scalar: False until the first curiosity update

    @classmethod
    def empty(cls) -> CuriosityStats:
        return cls(mu=jnp.zeros((), jnp.float32), sigma=jnp.ones((), jnp.float32),
                   ready=jnp.zeros((), jnp.bool_))


OBS_CLIP = 5.0  # standardised observations are clipped to [-5, 5], as RND does
OBS_STD_FLOOR = 1e-6


@struct.dataclass
class ObsStats:
    """Per-dimension mean and std of the observations of the last curiosity update, which the
    model's inputs are standardised by (obs_norm; not in the paper: RND whitens its inputs)."""

    mean: jnp.ndarray  # float32 [obs_dim]
    std: jnp.ndarray  # float32 [obs_dim], floored at OBS_STD_FLOOR

    @classmethod
    def identity(cls, obs_dim: int) -> ObsStats:
        """Before the first curiosity update: observations as they are (only clipped)."""
        return cls(mean=jnp.zeros((obs_dim,), jnp.float32), std=jnp.ones((obs_dim,), jnp.float32))


def compute_obs_stats(obs: jnp.ndarray) -> ObsStats:
    """Statistics of observations [n, obs_dim]."""
    return ObsStats(mean=jnp.mean(obs, axis=0),
                    std=jnp.maximum(jnp.std(obs, axis=0), OBS_STD_FLOOR))


def standardise(obs: jnp.ndarray, stats: ObsStats) -> jnp.ndarray:
    """clip((obs - mean) / std, -5, 5) [..., obs_dim]."""
    return jnp.clip((obs - stats.mean) / stats.std, -OBS_CLIP, OBS_CLIP)


def compute_stats(c: jnp.ndarray) -> CuriosityStats:
    """Statistics of a flat array of curiosity values."""
    return CuriosityStats(mu=jnp.mean(c), sigma=jnp.maximum(jnp.std(c), SIGMA_FLOOR),
                          ready=jnp.ones((), jnp.bool_))


def normalise(c: jnp.ndarray, stats: CuriosityStats) -> jnp.ndarray:
    """z = (c - mu) / sigma; zero (every state at level 0) before the first curiosity update."""
    return jnp.where(stats.ready, (c - stats.mu) / stats.sigma, jnp.zeros_like(c))


def bonus(c: jnp.ndarray, stats: CuriosityStats) -> jnp.ndarray:
    """c / sigma for the intrinsic-reward baselines (sec. 5); zero before the first update."""
    return jnp.where(stats.ready, c / stats.sigma, jnp.zeros_like(c))


# ---- RND (Burda et al. 2018b, Eq. 6) and X-RND (Eq. 10) ----

def _rnd_net(spec: CuriositySpec) -> MLP:
    return MLP(spec.hidden, spec.features, spec.precision)


def rnd_init(key: jax.Array, spec: CuriositySpec) -> tuple[Any, Any]:
    k_pred, k_targ = jax.random.split(key)
    dummy = jnp.zeros((1, spec.obs_dim), jnp.float32)
    net = _rnd_net(spec)
    return net.init(k_pred, dummy), net.init(k_targ, dummy)


def rnd_curiosity(predictor, target, obs: jnp.ndarray, spec: CuriositySpec) -> jnp.ndarray:
    """c(s) = ||f_w(s) - f^(s)||^2 summed over features; the target gets no gradient."""
    net = _rnd_net(spec)
    target_features = jax.lax.stop_gradient(net.apply(target, obs))
    return jnp.sum((net.apply(predictor, obs) - target_features) ** 2, axis=-1)


def rnd_score(predictor, target, batch: Transition, spec: CuriositySpec):
    both = jnp.concatenate([batch.obs, batch.next_obs], axis=0)  # one [2B, obs] forward
    c = rnd_curiosity(predictor, target, both, spec)
    return jnp.split(c, 2)


def rnd_loss(predictor, target, batch: Transition, key, hp, spec: CuriositySpec):
    del key, hp
    c = rnd_curiosity(predictor, target, batch.obs, spec)
    return jnp.mean(c), {"curiosity_loss_visited": jnp.mean(c)}


def synthesize(key: jax.Array, states: jnp.ndarray) -> jnp.ndarray:
    """'Unvisited' states s' = s1 + eps * (s2 - s1), eps ~ U[0, 1.5]^d elementwise.

    s2 is s1 under a random permutation of the batch; pairs the permutation leaves fixed
    (s1 == s2) are not re-drawn [choice].
    """
    k_perm, k_eps = jax.random.split(key)
    partners = states[jax.random.permutation(k_perm, states.shape[0])]
    eps = jax.random.uniform(k_eps, states.shape, states.dtype, 0.0, SYNTH_EPS_HIGH)
    return states + eps * (partners - states)


def xrnd_loss(predictor, target, batch: Transition, key, hp, spec: CuriositySpec):
    """E_s[c(s)] + beta * E_s'[max(m - c(s'), 0)] (Eq. 10); beta and m from `hp`."""
    beta, margin = hp.beta, hp.margin
    synth = synthesize(key, batch.obs)
    c = rnd_curiosity(predictor, target, jnp.concatenate([batch.obs, synth], axis=0), spec)
    c_visited, c_synth = jnp.split(c, 2)
    hinge = jnp.maximum(margin - c_synth, 0.0)
    loss = jnp.mean(c_visited) + beta * jnp.mean(hinge)
    return loss, {
        "curiosity_loss_visited": jnp.mean(c_visited),
        "curiosity_hinge": jnp.mean(hinge),
        "curiosity_synth_mean": jnp.mean(c_synth),
    }


# ---- ICM (Pathak et al. 2017), ablation ----

def _icm_net(spec: CuriositySpec) -> ICM:
    return ICM(spec.hidden, spec.features, spec.act_dim, spec.precision)


def icm_init(key: jax.Array, spec: CuriositySpec) -> tuple[Any, None]:
    obs = jnp.zeros((1, spec.obs_dim), jnp.float32)
    act = jnp.zeros((1, spec.act_dim), jnp.float32)
    return _icm_net(spec).init(key, obs, act, obs), None


def _icm_errors(params, batch: Transition, spec: CuriositySpec):
    phi_next_pred, phi_next, action_pred = _icm_net(spec).apply(
        params, batch.obs, batch.action, batch.next_obs
    )
    forward = jnp.sum((phi_next_pred - phi_next) ** 2, axis=-1)
    inverse = jnp.sum((action_pred - batch.action) ** 2, axis=-1)
    return forward, inverse


def icm_score(params, fixed, batch: Transition, spec: CuriositySpec):
    """The forward error of the stored transition (s, a, s') serves as the curiosity of both
    s and s' [choice: ICM scores transitions, not states]."""
    del fixed
    forward, _ = _icm_errors(params, batch, spec)
    return forward, forward


def icm_loss(params, fixed, batch: Transition, key, hp, spec: CuriositySpec):
    del fixed, key, hp
    forward, inverse = _icm_errors(params, batch, spec)
    loss = ICM_FORWARD_WEIGHT * jnp.mean(forward) + (1 - ICM_FORWARD_WEIGHT) * jnp.mean(inverse)
    return loss, {"curiosity_forward": jnp.mean(forward), "curiosity_inverse": jnp.mean(inverse)}


class CuriosityModel(NamedTuple):
    init: Callable
    score: Callable
    loss: Callable
    score_states: Callable | None = None


MODELS: dict[str, CuriosityModel] = {
    "rnd": CuriosityModel(rnd_init, rnd_score, rnd_loss, rnd_curiosity),
    "xrnd": CuriosityModel(rnd_init, rnd_score, xrnd_loss, rnd_curiosity),
    "icm": CuriosityModel(icm_init, icm_score, icm_loss),
}
