import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized

from catsac_jax.algo import distributions, learner, temperature
from catsac_jax.algo.transition import Transition
from tests.helpers import ACT_DIM, BATCH, OBS_DIM, random_batch, tiny_config

VARIANTS = {
    "sac": dict(algo="sac"),
    "catsac": dict(algo="catsac"),
    "real": dict(algo="catsac", temperature="real"),
    "rnd": dict(algo="catsac", curiosity="rnd"),
    "icm": dict(algo="catsac", curiosity="icm"),
    "rev": dict(algo="catsac", rev=True),
    "bonus_rnd": dict(algo="sac", bonus="rnd"),
    "bonus_icm": dict(algo="sac", bonus="icm"),
}


def _state(seed=0, **overrides):
    return learner.init(tiny_config(**overrides), OBS_DIM, ACT_DIM, jax.random.PRNGKey(seed))


def _batches(n, seed=100):
    return jax.tree.map(lambda *xs: jnp.stack(xs),
                        *[random_batch(jax.random.PRNGKey(seed + i)) for i in range(n)])


update = jax.jit(learner.update)
curiosity_update = jax.jit(learner.curiosity_update)


class UpdateShapeTest(parameterized.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.named_parameters(*[(k, k) for k in VARIANTS])
    def test_metrics_shapes_and_finiteness(self, variant):
        state = _state(**VARIANTS[variant])
        if state.curiosity is not None:
            state, cmetrics = self.variant(learner.curiosity_update)(state, _batches(2))
            chex.assert_tree_all_finite(cmetrics)
            assert bool(state.curiosity.stats.ready)
        new_state, metrics = self.variant(learner.update)(state, random_batch(jax.random.PRNGKey(1)))
        k = state.spec.num_levels
        assert k == ACT_DIM
        chex.assert_shape(metrics["level_fraction"], (2 * k + 1,))
        np.testing.assert_allclose(jnp.sum(metrics["level_fraction"]), 1.0, rtol=1e-6)
        for name, value in metrics.items():
            if name != "level_fraction":
                chex.assert_shape(value, ())
        chex.assert_tree_all_finite((new_state, metrics))
        chex.assert_trees_all_equal_shapes_and_dtypes(new_state, state)
        assert int(new_state.updates) == int(state.updates) + 1


def test_polyak_target_update():
    state = _state(algo="sac", tau=0.25)
    # Make target != online so the average is visible.
    state = state.replace(critic=state.critic.replace(
        target_params=jax.tree.map(lambda p: p + 1.0, state.critic.params)))
    new, _ = update(state, random_batch(jax.random.PRNGKey(2)))
    expected = jax.tree.map(lambda online, old: 0.25 * online + 0.75 * old,
                            new.critic.params, state.critic.target_params)
    chex.assert_trees_all_close(new.critic.target_params, expected, rtol=1e-6, atol=1e-6)


@pytest.mark.parametrize("variant", ["catsac", "rnd", "bonus_rnd"])
def test_rnd_target_network_never_changes(variant):
    state = _state(**VARIANTS[variant])
    fixed = state.curiosity.fixed
    for i in range(3):
        state, _ = curiosity_update(state, _batches(3, seed=10 * i))
        state, _ = update(state, random_batch(jax.random.PRNGKey(i)))
    chex.assert_trees_all_equal(state.curiosity.fixed, fixed)
    assert not jax.tree.all(jax.tree.map(jnp.array_equal, state.curiosity.params,
                                         _state(**VARIANTS[variant]).curiosity.params))


def _levels(state, batch):
    """The discrete curiosity level of each state of the batch, as update computes it."""
    c_s, _ = learner.curiosity_of(state, batch)
    return temperature.level_index(learner.normalised_curiosity(state, c_s), state.spec.num_levels)


def test_curiosity_update_refreshes_statistics_from_its_states():
    state = _state(algo="catsac")
    batches = _batches(3)
    new, metrics = curiosity_update(state, batches)
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batches)
    c = np.asarray(learner.curiosity_of(new, flat)[0])
    np.testing.assert_allclose(new.curiosity.stats.mu, c.mean(), rtol=1e-5)
    np.testing.assert_allclose(new.curiosity.stats.sigma, c.std(), rtol=1e-4)
    np.testing.assert_allclose(metrics["curiosity_mu"], c.mean(), rtol=1e-5)
    assert int(new.curiosity_updates) == 1
    # Before any curiosity update every state sits at level 0.
    np.testing.assert_array_equal(_levels(state, flat), 0)
    assert len(np.unique(_levels(new, flat))) > 1


def test_first_update_moves_only_the_table_entries_of_hit_levels():
    state, _ = curiosity_update(_state(algo="catsac"), _batches(3))
    batch = random_batch(jax.random.PRNGKey(5))
    hit = np.unique(np.asarray(_levels(state, batch))) + state.spec.num_levels
    new, _ = update(state, batch)
    moved = np.nonzero(np.asarray(new.temperature.params != state.temperature.params))[0]
    np.testing.assert_array_equal(moved, hit)


def test_bonus_adds_normalised_curiosity_of_next_state():
    state, _ = curiosity_update(_state(algo="sac", bonus="rnd", bonus_scale=0.5), _batches(2))
    batch = random_batch(jax.random.PRNGKey(6))
    _, c_next = learner.curiosity_of(state, batch)
    _, metrics = update(state, batch)
    expected = np.mean(batch.reward) + 0.5 * np.mean(c_next / state.curiosity.stats.sigma)
    np.testing.assert_allclose(metrics["reward_mean"], expected, rtol=1e-5)


def test_rev_and_real_change_the_targets():
    batch = random_batch(jax.random.PRNGKey(7))
    metrics = {}
    for name in ("catsac", "rev", "real"):
        state, _ = curiosity_update(_state(**VARIANTS[name]), _batches(2))
        metrics[name] = update(state, batch)[1]
    base = -float(ACT_DIM)
    gap = metrics["catsac"]["target_entropy"] - base
    assert abs(gap) > 1e-3
    np.testing.assert_allclose(metrics["rev"]["target_entropy"] - base, -gap, rtol=1e-5)
    assert metrics["real"]["target_entropy"] != metrics["catsac"]["target_entropy"]


def test_pure_and_one_trace_per_shape():
    state = _state(algo="catsac")
    state, _ = curiosity_update(state, _batches(2))
    traced = jax.jit(chex.assert_max_traces(learner.update, n=2))
    a = traced(state, random_batch(jax.random.PRNGKey(8)))
    b = traced(state, random_batch(jax.random.PRNGKey(8)))
    chex.assert_trees_all_equal(a, b)  # bitwise
    traced(a[0], random_batch(jax.random.PRNGKey(9)))  # same shapes: no new trace
    traced(state, random_batch(jax.random.PRNGKey(9), batch=2 * BATCH))  # new shape: one more
    with pytest.raises(AssertionError):
        traced(state, random_batch(jax.random.PRNGKey(9), batch=3 * BATCH))


def test_different_keys_give_different_params():
    a, b = _state(seed=0), _state(seed=1)
    assert not np.array_equal(a.actor.params["params"]["MLP_0"]["Dense_0"]["kernel"],
                              b.actor.params["params"]["MLP_0"]["Dense_0"]["kernel"])
    chex.assert_trees_all_equal(_state(seed=0), a)


@pytest.mark.parametrize("algo", ["sac", "catsac"])
def test_learns_a_one_dimensional_bandit(algo):
    """Reward -(a - 0.5)^2, every step terminal: the policy's mode must move near 0.5."""
    cfg = tiny_config(algo=algo, hidden_size=32, lr=3e-3, batch_size=128)
    state = learner.init(cfg, 1, 1, jax.random.PRNGKey(0))
    key = jax.random.PRNGKey(1)
    actions = jax.random.uniform(key, (4096, 1), minval=-1.0, maxval=1.0)
    obs = jax.random.normal(jax.random.PRNGKey(2), (4096, 1))  # the state carries no signal
    data = Transition(obs=obs, action=actions, reward=-((actions[:, 0] - 0.5) ** 2),
                      next_obs=obs, terminated=jnp.ones((4096,), bool),
                      truncated=jnp.zeros((4096,), bool))

    def sample(k, n):
        idx = jax.random.randint(k, (n,), 0, 4096)
        return jax.tree.map(lambda x: x[idx], data)

    @jax.jit
    def train(state):
        def block(state, k):
            if state.curiosity is not None:
                ks = jax.random.split(k, 4)
                batches = jax.tree.map(lambda *xs: jnp.stack(xs), *[sample(x, 128) for x in ks])
                state, _ = learner.curiosity_update(state, batches)

            def step(state, k):
                return learner.update(state, sample(k, 128))

            return jax.lax.scan(step, state, jax.random.split(k, 100))

        return jax.lax.scan(block, state, jax.random.split(key, 5))

    state, metrics = train(state)
    mode = learner.policy_action(state, jnp.linspace(-2, 2, 9)[:, None])
    np.testing.assert_allclose(mode, 0.5, atol=0.1)
    assert metrics["critic_loss"][-1, -1] < metrics["critic_loss"][0, 0]


def test_critic_target_uses_alpha_of_next_state_and_bootstraps_truncations():
    """learner.update's critic loss against a hand-wired Eq. 2-3: the soft value of s' uses
    alpha at s' (its own curiosity level), only termination stops the bootstrap (a truncated
    transition bootstraps from its true s'), and the target critics give Q(s', a')."""
    state = _state(3, algo="catsac")
    k = state.spec.num_levels
    stats = state.curiosity.stats.replace(mu=jnp.float32(0.0), sigma=jnp.float32(1.0),
                                          ready=jnp.bool_(True))
    table = jnp.log(jnp.linspace(0.1, 3.0, 2 * k + 1)).astype(jnp.float32)  # every level its own alpha
    target_params = jax.tree.map(lambda p: p * 0.7 + 0.01, state.critic.params)  # targets differ
    state = state.replace(curiosity=state.curiosity.replace(stats=stats),
                          temperature=state.temperature.replace(params=table),
                          critic=state.critic.replace(target_params=target_params))
    batch = random_batch(jax.random.PRNGKey(4))
    flags = jnp.arange(BATCH) % 4
    batch = batch.replace(terminated=flags == 1, truncated=flags == 2)
    c_s = jnp.full((BATCH,), -2.0, jnp.float32)  # level -2 for every s
    c_next = jnp.full((BATCH,), 1.0, jnp.float32)  # level +1 for every s'
    _, metrics = update(state, batch, (c_s, c_next))

    nets = learner.networks(state.spec)
    _, k_next, _ = jax.random.split(state.key, 3)
    mean, log_std = nets.actor.apply(state.actor.params, batch.next_obs)
    a_next, log_pi_next = distributions.sample(k_next, mean, log_std)
    q_next = np.min(np.asarray(nets.critic.apply(target_params, batch.next_obs, a_next)), axis=-1)
    q = np.asarray(nets.critic.apply(state.critic.params, batch.obs, batch.action))
    gamma, r = float(state.hp.gamma), np.asarray(batch.reward)

    def loss(alpha, stop):
        y = r + gamma * (1.0 - stop) * (q_next - alpha * np.asarray(log_pi_next))
        return np.sum(np.mean((q - y[:, None]) ** 2, axis=0))

    alpha_next, alpha_s = float(np.exp(table[1 + k])), float(np.exp(table[-2 + k]))
    terminated = np.asarray(batch.terminated, np.float64)
    np.testing.assert_allclose(metrics["critic_loss"], loss(alpha_next, terminated), rtol=1e-5)
    # The check bites: alpha of s, or truncation treated as termination, give other values.
    for wrong in (loss(alpha_s, terminated),
                  loss(alpha_next, np.asarray(batch.terminated | batch.truncated, np.float64))):
        assert abs(wrong - float(metrics["critic_loss"])) > 1e-3 * abs(wrong)


def test_a_diagnostic_model_beside_sac_changes_nothing_sac_learns():
    """algo=sac curiosity=xrnd: the model is trained and scores the batch (its level
    fractions), but SAC's update and key are bitwise plain SAC's, and the model's update draws
    from the key it is given, leaving the learner's key as it was."""
    sac, diag = _state(algo="sac"), _state(algo="sac", curiosity="xrnd")
    assert not diag.spec.curiosity_acts and _state(algo="catsac").spec.curiosity_acts
    assert _state(algo="sac", bonus="rnd").spec.curiosity_acts
    trained, _ = curiosity_update(diag, _batches(2), jax.random.PRNGKey(5))
    np.testing.assert_array_equal(trained.key, diag.key)
    assert not np.array_equal(jax.tree.leaves(trained.curiosity.params)[0],
                              jax.tree.leaves(diag.curiosity.params)[0])
    batch = random_batch(jax.random.PRNGKey(8))
    (after_sac, m_sac), (after_diag, m_diag) = update(sac, batch), update(trained, batch)
    for part in ("actor", "critic", "temperature", "key"):
        chex.assert_trees_all_equal(getattr(after_diag, part), getattr(after_sac, part))
    for name in ("critic_loss", "actor_loss", "alpha_loss", "entropy", "target_entropy"):
        assert m_diag[name] == m_sac[name], name
    # ...while its level fractions are the model's, not all at level 0 as SAC's are
    assert float(m_sac["level_fraction"][ACT_DIM]) == 1.0
    assert float(m_diag["level_fraction"][ACT_DIM]) < 1.0


def test_observation_standardisation_feeds_the_model_and_is_set_by_its_update():
    plain, normed = _state(algo="catsac"), _state(algo="catsac", curiosity_obs_norm=True)
    assert plain.curiosity.obs_stats is None  # the default's checkpoint has no new leaves
    batches = _batches(3)
    state, _ = curiosity_update(normed, batches)
    observed = np.asarray(batches.obs).reshape(-1, OBS_DIM)
    np.testing.assert_allclose(state.curiosity.obs_stats.mean, observed.mean(0), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(state.curiosity.obs_stats.std, observed.std(0), rtol=1e-5)
    # scoring sees clip((obs - mean) / std, -5, 5): the model's own score on those inputs
    batch = random_batch(jax.random.PRNGKey(9))
    batch = batch.replace(obs=batch.obs * 40.0)  # far outside: the clip matters
    scaled = batch.replace(
        obs=np.clip((batch.obs - observed.mean(0)) / observed.std(0), -5, 5),
        next_obs=np.clip((batch.next_obs - observed.mean(0)) / observed.std(0), -5, 5))
    c_s, c_next = learner.curiosity_of(state, batch)
    model = learner.cur.MODELS["xrnd"]
    want_s, want_next = model.score(state.curiosity.params, state.curiosity.fixed, scaled,
                                    state.spec.curiosity)
    np.testing.assert_allclose(c_s, want_s, rtol=1e-4)
    np.testing.assert_allclose(c_next, want_next, rtol=1e-4)
    np.testing.assert_allclose(learner.state_scorer(state)(batch.obs), want_s, rtol=1e-4)
    # mu, sigma refreshed from the update's states as the model sees them
    flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[2:]), batches)
    c_flat = learner.curiosity_of(state, flat)[0]
    np.testing.assert_allclose(state.curiosity.stats.mu, np.mean(c_flat), rtol=1e-5)
