"""The learner: one state pytree and the pure steps `update` and `curiosity_update`.

`update` is one SAC step (Alg. 1 lines 15-21) with the per-state temperature and target
entropy of the configured scheme. All three gradients (critic, actor, temperature) are taken
at the pre-update parameters, as in Brax's SAC [choice]: the actor loss uses the pre-update
critics and the temperature table that the critic target used, so the three are independent
given the batch. The target critics then move by Polyak averaging.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from catsac_jax.algo import curiosity as cur
from catsac_jax.algo import distributions, losses, optim, temperature
from catsac_jax.algo.networks import Actor, TwinCritic
from catsac_jax.algo.transition import Transition
from catsac_jax.config import Config, resolve


@dataclass(frozen=True)
class LearnerSpec:
    """Everything static about the learner: shapes, sizes and which variant."""

    obs_dim: int
    act_dim: int
    hidden: tuple[int, ...]
    temperature: str  # global | discrete | real
    rev: bool
    target_entropy: float  # H~
    num_levels: int  # K
    curiosity: cur.CuriositySpec | None  # None: no curiosity model at all
    bonus: bool  # add the intrinsic reward (algo=sac bonus=rnd|icm)
    init_alpha: float
    precision: str  # of every network's matmuls: float32 | bfloat16
    level_scale: float = 1.0  # lambda: h(s) = H~ + lambda k (not in the paper)
    obs_norm: bool = False  # the curiosity model sees standardised observations (not in the paper)

    @property
    def curiosity_acts(self) -> bool:
        """Whether the curiosity model changes what SAC learns (CAT-SAC's temperatures, or a
        bonus); a model that does not (algo=sac curiosity=<model>) only scores states, for
        diagnostics, and draws its randomness apart so that SAC trains as without it."""
        return self.curiosity is not None and (self.temperature != "global" or self.bonus)

    @classmethod
    def from_config(cls, cfg: Config, obs_dim: int, act_dim: int) -> LearnerSpec:
        cfg = resolve(cfg)
        base = -float(act_dim) if cfg.target_entropy is None else float(cfg.target_entropy)
        cspec = None
        if cfg.curiosity != "none":
            cspec = cur.CuriositySpec(
                name=cfg.curiosity, obs_dim=obs_dim, act_dim=act_dim,
                hidden=(cfg.curiosity_hidden_size,) * cfg.curiosity_layers,
                features=cfg.curiosity_features, precision=cfg.precision,
            )
        return cls(
            obs_dim=obs_dim, act_dim=act_dim, hidden=(cfg.hidden_size,) * cfg.hidden_layers,
            temperature=cfg.temperature, rev=cfg.rev, target_entropy=base,
            num_levels=temperature.num_levels(base), curiosity=cspec, bonus=cfg.bonus != "none",
            init_alpha=cfg.init_alpha, precision=cfg.precision, level_scale=cfg.level_scale,
            obs_norm=cfg.curiosity_obs_norm,
        )


@struct.dataclass
class Hyper:
    """Hyperparameters as traced leaves, so that a grid over them is a vmap."""

    lr: jnp.ndarray
    gamma: jnp.ndarray
    tau: jnp.ndarray
    beta: jnp.ndarray
    margin: jnp.ndarray
    bonus_scale: jnp.ndarray

    @classmethod
    def from_config(cls, cfg: Config) -> Hyper:
        f32 = lambda v: jnp.asarray(v, jnp.float32)  # noqa: E731
        return cls(lr=f32(cfg.lr), gamma=f32(cfg.gamma), tau=f32(cfg.tau), beta=f32(cfg.beta),
                   margin=f32(cfg.margin), bonus_scale=f32(cfg.bonus_scale))


@struct.dataclass
class Trained:
    """Parameters with their Adam state."""

    params: Any
    opt_state: optax.OptState


@struct.dataclass
class CriticState:
    params: Any
    target_params: Any
    opt_state: optax.OptState


@struct.dataclass
class CuriosityState:
    params: Any  # trained (RND predictor / ICM)
    fixed: Any  # never updated (RND target network); None for ICM
    opt_state: optax.OptState
    stats: cur.CuriosityStats
    obs_stats: cur.ObsStats | None = None  # with obs_norm: what the model's inputs are scaled by


@struct.dataclass
class LearnerState:
    spec: LearnerSpec = struct.field(pytree_node=False)
    actor: Trained = None
    critic: CriticState = None
    temperature: Trained = None  # params: the log-alpha table [1] or [2K + 1]
    curiosity: CuriosityState | None = None
    hp: Hyper = None
    key: jax.Array = None
    updates: jnp.ndarray = None  # int32: SAC updates done
    curiosity_updates: jnp.ndarray = None  # int32: curiosity refreshes done


class Networks(NamedTuple):
    actor: Actor
    critic: TwinCritic


def networks(spec: LearnerSpec) -> Networks:
    return Networks(Actor(spec.hidden, spec.act_dim, spec.precision),
                    TwinCritic(spec.hidden, spec.precision))


def init(cfg: Config, obs_dim: int, act_dim: int, key: jax.Array) -> LearnerState:
    """Fresh learner state; everything random is drawn from `key`."""
    spec = LearnerSpec.from_config(cfg, obs_dim, act_dim)
    nets = networks(spec)
    k_actor, k_critic, k_curiosity, k_state = jax.random.split(key, 4)
    obs = jnp.zeros((1, obs_dim), jnp.float32)
    act = jnp.zeros((1, act_dim), jnp.float32)
    actor_params = nets.actor.init(k_actor, obs)
    critic_params = nets.critic.init(k_critic, obs, act)
    table = temperature.init_table(spec.temperature, spec.num_levels, spec.init_alpha)
    curiosity_state = None
    if spec.curiosity is not None:
        trained, fixed = cur.MODELS[spec.curiosity.name].init(k_curiosity, spec.curiosity)
        obs_stats = cur.ObsStats.identity(obs_dim) if spec.obs_norm else None
        curiosity_state = CuriosityState(trained, fixed, optim.init(trained),
                                         cur.CuriosityStats.empty(), obs_stats)
    return LearnerState(
        spec=spec,
        actor=Trained(actor_params, optim.init(actor_params)),
        # A copy, not an alias: the state is donated, and one buffer cannot be donated twice.
        critic=CriticState(critic_params, jax.tree.map(jnp.copy, critic_params),
                           optim.init(critic_params)),
        temperature=Trained(table, optim.init(table)),
        curiosity=curiosity_state,
        hp=Hyper.from_config(cfg),
        key=k_state,
        updates=jnp.zeros((), jnp.int32),
        curiosity_updates=jnp.zeros((), jnp.int32),
    )


def _model_inputs(curiosity: CuriosityState, batch: Transition) -> Transition:
    """The batch as the curiosity model sees it: its observations standardised where the
    model uses observation statistics (obs_norm), else unchanged."""
    if curiosity.obs_stats is None:
        return batch
    return batch.replace(obs=cur.standardise(batch.obs, curiosity.obs_stats),
                         next_obs=cur.standardise(batch.next_obs, curiosity.obs_stats))


def curiosity_of(state: LearnerState, batch: Transition):
    """Raw curiosity (c(s), c(s')) [B] each under the current model; zeros without one."""
    if state.spec.curiosity is None:
        zeros = jnp.zeros_like(batch.reward)
        return zeros, zeros
    model = cur.MODELS[state.spec.curiosity.name]
    c_s, c_next = model.score(state.curiosity.params, state.curiosity.fixed,
                              _model_inputs(state.curiosity, batch), state.spec.curiosity)
    return jax.lax.stop_gradient(c_s), jax.lax.stop_gradient(c_next)


def state_scorer(state: LearnerState):
    """c(s) [B] of observations [B, obs_dim] under the current model, or None where the
    model scores whole transitions (ICM) or there is none."""
    spec = state.spec.curiosity
    score_states = None if spec is None else cur.MODELS[spec.name].score_states
    if score_states is None:
        return None
    obs_stats = state.curiosity.obs_stats
    scale = (lambda obs: obs) if obs_stats is None else (  # noqa: E731
        lambda obs: cur.standardise(obs, obs_stats))
    return lambda obs: jax.lax.stop_gradient(
        score_states(state.curiosity.params, state.curiosity.fixed, scale(obs), spec))


def normalised_curiosity(state: LearnerState, c: jnp.ndarray) -> jnp.ndarray:
    """z = (c - mu) / sigma under the state's statistics; zero without a curiosity model."""
    if state.spec.curiosity is None:
        return jnp.zeros_like(c)
    return cur.normalise(c, state.curiosity.stats)


def update(state: LearnerState, batch: Transition,
           curiosity: tuple[jnp.ndarray, jnp.ndarray] | None = None) -> tuple[LearnerState, dict]:
    """One SAC / CAT-SAC gradient step on a batch [B]; returns (new state, metrics).

    `curiosity` optionally gives the raw (c(s), c(s')) [B] of the batch under the current
    curiosity model (e.g. cached when the states were stored); by default it is computed.
    """
    spec, hp = state.spec, state.hp
    nets = networks(spec)
    key, k_next, k_actor = jax.random.split(state.key, 3)
    table = state.temperature.params

    c_s, c_next = curiosity_of(state, batch) if curiosity is None else curiosity
    z_s = normalised_curiosity(state, c_s)
    z_next = normalised_curiosity(state, c_next)
    reward = batch.reward
    if spec.bonus:
        reward = reward + hp.bonus_scale * cur.bonus(c_next, state.curiosity.stats)
    alpha_s = jnp.exp(temperature.log_alpha(table, z_s, spec.temperature, spec.num_levels))
    alpha_next = jnp.exp(temperature.log_alpha(table, z_next, spec.temperature, spec.num_levels))
    h_s = temperature.target_entropy(z_s, spec.target_entropy, spec.temperature,
                                     spec.num_levels, spec.rev, spec.level_scale)

    # Critic (Eq. 2-3), with a' ~ pi(.|s') from the current actor and the target critics.
    next_mean, next_log_std = nets.actor.apply(state.actor.params, batch.next_obs)
    next_action, next_log_pi = distributions.sample(k_next, next_mean, next_log_std)
    next_q = jnp.min(nets.critic.apply(state.critic.target_params, batch.next_obs, next_action),
                     axis=-1)
    target = losses.critic_target(reward, batch.terminated, hp.gamma, next_q, alpha_next,
                                  next_log_pi)
    (critic_loss, critic_info), critic_grads = jax.value_and_grad(
        losses.critic_loss, has_aux=True)(state.critic.params, nets.critic, batch, target)

    # Actor (Eq. 4) against the pre-update critics.
    (actor_loss, actor_info), actor_grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        state.actor.params, nets.actor, nets.critic, state.critic.params, batch.obs, alpha_s,
        k_actor)
    log_pi = actor_info["log_pi"]

    # Temperature table (Eq. 8) on the actor's fresh sample.
    (alpha_loss, _), table_grads = jax.value_and_grad(temperature.loss, has_aux=True)(
        table, z_s, log_pi, h_s, spec.temperature, spec.num_levels)

    critic_params, critic_opt = optim.step(state.critic.params, state.critic.opt_state,
                                           critic_grads, hp.lr)
    actor_params, actor_opt = optim.step(state.actor.params, state.actor.opt_state,
                                         actor_grads, hp.lr)
    table, table_opt = optim.step(table, state.temperature.opt_state, table_grads, hp.lr)
    target_params = optax.incremental_update(critic_params, state.critic.target_params, hp.tau)

    k = temperature.level_index(z_s, spec.num_levels)
    level_fraction = jnp.mean(
        jax.nn.one_hot(k + spec.num_levels, 2 * spec.num_levels + 1), axis=0)
    metrics = {
        "critic_loss": critic_loss,
        "actor_loss": actor_loss,
        "alpha_loss": alpha_loss,
        "q_mean": critic_info["q_mean"],
        "entropy": -jnp.mean(log_pi),
        "target_entropy": jnp.mean(h_s),
        "alpha_mean": jnp.mean(alpha_s),
        "alpha_min": jnp.min(alpha_s),
        "alpha_max": jnp.max(alpha_s),
        "curiosity_mean": jnp.mean(c_s),
        "curiosity_std": jnp.std(c_s),
        "reward_mean": jnp.mean(reward),
        "level_fraction": level_fraction,  # [2K + 1], levels -K..K
    }
    new_state = state.replace(
        actor=Trained(actor_params, actor_opt),
        critic=CriticState(critic_params, target_params, critic_opt),
        temperature=Trained(table, table_opt),
        key=key,
        updates=state.updates + 1,
    )
    return new_state, metrics


def train_curiosity(state: LearnerState, batches: Transition,
                    key: jax.Array | None = None) -> tuple[LearnerState, dict]:
    """Train the curiosity model on minibatches [n, B] (Alg. 1 lines 10-11); the statistics
    of c are left as they were (see `refresh_statistics`). With obs_norm the observation
    statistics are first set from the batches' states. The randomness comes from the
    learner's key, or from `key` where given (the learner's key is then left as it was)."""
    spec, hp = state.spec, state.hp
    if spec.curiosity is None:
        raise ValueError("this learner has no curiosity model (algo=sac without bonus)")
    model = cur.MODELS[spec.curiosity.name]
    fixed = state.curiosity.fixed
    if key is None:
        key, k_loop = jax.random.split(state.key)
    else:
        key, k_loop = state.key, key
    if state.curiosity.obs_stats is not None:
        observed = batches.obs.reshape((-1, batches.obs.shape[-1]))
        state = state.replace(curiosity=state.curiosity.replace(
            obs_stats=cur.compute_obs_stats(observed)))
    batches = _model_inputs(state.curiosity, batches)

    def one_batch(carry, batch):
        params, opt_state, k = carry
        k, k_loss = jax.random.split(k)
        (loss, info), grads = jax.value_and_grad(model.loss, has_aux=True)(
            params, fixed, batch, k_loss, hp, spec.curiosity)
        params, opt_state = optim.step(params, opt_state, grads, hp.lr)
        return (params, opt_state, k), dict(info, curiosity_loss=loss)

    init_carry = (state.curiosity.params, state.curiosity.opt_state, k_loop)
    (params, opt_state, _), infos = jax.lax.scan(one_batch, init_carry, batches)
    new_state = state.replace(
        curiosity=state.curiosity.replace(params=params, opt_state=opt_state),
        key=key,
        curiosity_updates=state.curiosity_updates + 1,
    )
    return new_state, {name: jnp.mean(v) for name, v in infos.items()}


def refresh_statistics(state: LearnerState, c: jnp.ndarray) -> tuple[LearnerState, dict]:
    """Set mu, sigma from the curiosity values c [...] of the last update's states (line 12)."""
    stats = cur.compute_stats(c.reshape(-1))
    new_state = state.replace(curiosity=state.curiosity.replace(stats=stats))
    return new_state, {"curiosity_mu": stats.mu, "curiosity_sigma": stats.sigma}


def curiosity_update(state: LearnerState, batches: Transition,
                     key: jax.Array | None = None) -> tuple[LearnerState, dict]:
    """Train the curiosity model on minibatches [n, B] (Alg. 1 lines 10-11), then refresh
    mu, sigma from the curiosity of all their states under the updated model (line 12).
    `key` as for `train_curiosity`."""
    state, metrics = train_curiosity(state, batches, key)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batches)
    state, stats_metrics = refresh_statistics(state, curiosity_of(state, flat)[0])
    return state, {**metrics, **stats_metrics}


def policy_action(state: LearnerState, obs: jnp.ndarray, key: jax.Array | None = None):
    """The policy's action for obs [..., obs_dim]: sampled with `key`, else the deterministic
    mode (evaluation)."""
    mean, log_std = networks(state.spec).actor.apply(state.actor.params, obs)
    if key is None:
        return distributions.mode(mean)
    return distributions.sample(key, mean, log_std)[0]
