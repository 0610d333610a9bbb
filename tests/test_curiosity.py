from types import SimpleNamespace

import chex
import jax
import jax.numpy as jnp
import numpy as np
from absl.testing import parameterized

from catsac_jax.algo import curiosity as cur
from catsac_jax.algo import optim
from catsac_jax.config import CURIOSITIES
from tests.helpers import random_batch

SPEC = cur.CuriositySpec(name="xrnd", obs_dim=5, act_dim=3, hidden=(16, 16), features=8)


def _hp(beta, margin):
    """The traced hyperparameters a model's loss reads (learner.Hyper has these and more)."""
    return SimpleNamespace(beta=beta, margin=margin)


def _params(seed=0, spec=SPEC):
    return cur.MODELS[spec.name].init(jax.random.PRNGKey(seed), spec)


class CuriosityShapeTest(parameterized.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    @parameterized.parameters("rnd", "xrnd", "icm")
    def test_score_and_loss_shapes(self, name):
        spec = cur.CuriositySpec(name=name, obs_dim=5, act_dim=3, hidden=(16, 16), features=8)
        model = cur.MODELS[name]
        trained, fixed = _params(spec=spec)
        batch = random_batch(jax.random.PRNGKey(1))
        c_s, c_next = self.variant(model.score, static_argnums=3)(trained, fixed, batch, spec)
        chex.assert_shape([c_s, c_next], (32,))
        assert jnp.all(c_s >= 0) and jnp.all(c_next >= 0)

        def loss(p):
            return model.loss(p, fixed, batch, jax.random.PRNGKey(2), _hp(0.1, 10.0), spec)

        (value, info), grads = self.variant(jax.value_and_grad(loss, has_aux=True))(trained)
        chex.assert_shape(value, ())
        chex.assert_tree_all_finite((value, info, grads))


def test_rnd_score_is_squared_feature_error():
    trained, fixed = _params()
    batch = random_batch(jax.random.PRNGKey(3))
    net = cur._rnd_net(SPEC)
    c_s, c_next = cur.rnd_score(trained, fixed, batch, SPEC)
    for obs, c in ((batch.obs, c_s), (batch.next_obs, c_next)):
        diff = np.asarray(net.apply(trained, obs)) - np.asarray(net.apply(fixed, obs))
        np.testing.assert_allclose(c, np.sum(diff**2, axis=-1), rtol=1e-5)


def test_synthesised_states_lie_in_the_blend_box():
    """Each s' = s1 + eps (s2 - s1) with eps in [0, 1.5]^d for some partner s2 of the batch."""
    states = jax.random.normal(jax.random.PRNGKey(4), (32, 5))
    synth = np.asarray(cur.synthesize(jax.random.PRNGKey(5), states))
    s = np.asarray(states)
    lo = np.minimum(s[:, None, :], s[:, None, :] + 1.5 * (s[None] - s[:, None]))
    hi = np.maximum(s[:, None, :], s[:, None, :] + 1.5 * (s[None] - s[:, None]))
    inside = np.all((synth[:, None] >= lo - 1e-6) & (synth[:, None] <= hi + 1e-6), axis=-1)
    assert inside.any(axis=1).all()  # [i, j]: s'_i is a blend of s_i with s_j
    # Some coordinates go beyond the partner (eps > 1), as the paper intends.
    assert np.any(np.abs(synth - s) > np.abs(s[np.argmax(inside, axis=1)] - s) + 1e-6)


def test_xrnd_loss_equals_hand_computation():
    trained, fixed = _params(1)
    batch = random_batch(jax.random.PRNGKey(6))
    key, beta, margin = jax.random.PRNGKey(7), 0.3, 40.0
    loss, _ = cur.xrnd_loss(trained, fixed, batch, key, _hp(beta, margin), SPEC)
    synth = cur.synthesize(key, batch.obs)
    c = np.asarray(cur.rnd_curiosity(trained, fixed, batch.obs, SPEC), np.float64)
    c_syn = np.asarray(cur.rnd_curiosity(trained, fixed, synth, SPEC), np.float64)
    expected = c.mean() + beta * np.maximum(margin - c_syn, 0).mean()
    assert (margin - c_syn > 0).any(), "the hinge must be active for this check to bite"
    np.testing.assert_allclose(loss, expected, rtol=1e-5)


def test_hinge_vanishes_once_synthesised_curiosity_reaches_margin():
    """With m below every c(s') (and with beta = 0), X-RND's loss and gradient are RND's."""
    trained, fixed = _params(2)
    batch = random_batch(jax.random.PRNGKey(8))
    key = jax.random.PRNGKey(9)
    c_syn = cur.rnd_curiosity(trained, fixed, cur.synthesize(key, batch.obs), SPEC)
    margin = float(jnp.min(c_syn)) * 0.5
    rnd = jax.value_and_grad(lambda p: cur.rnd_loss(p, fixed, batch, key, _hp(0.5, margin), SPEC)[0])
    for beta, m in ((0.5, margin), (0.0, 100.0)):
        xrnd = jax.value_and_grad(lambda p, b=beta, mm=m: cur.xrnd_loss(p, fixed, batch, key,
                                                                       _hp(b, mm), SPEC)[0])
        chex.assert_trees_all_close(xrnd(trained), rnd(trained), rtol=1e-5, atol=1e-6)


def test_xrnd_keeps_curiosity_outside_a_cluster_higher_than_rnd():
    spec = cur.CuriositySpec(name="xrnd", obs_dim=2, act_dim=1, hidden=(32, 32), features=16)
    trained0, fixed = cur.rnd_init(jax.random.PRNGKey(10), spec)
    key = jax.random.PRNGKey(11)
    cluster = 0.1 * jax.random.normal(key, (2048, 2))
    angle = jnp.linspace(0, 2 * jnp.pi, 64, endpoint=False)
    outside = 1.5 * jnp.stack([jnp.cos(angle), jnp.sin(angle)], axis=-1)

    def train(loss_fn):
        def one(carry, k):
            params, opt = carry
            k_idx, k_loss = jax.random.split(k)
            obs = cluster[jax.random.randint(k_idx, (64,), 0, cluster.shape[0])]
            batch = random_batch(k, batch=64, obs_dim=2, act_dim=1).replace(obs=obs)
            grads = jax.grad(lambda p: loss_fn(p, fixed, batch, k_loss, _hp(0.5, 1.0), spec)[0])(params)
            return optim.step(params, opt, grads, 1e-3), None

        (params, _), _ = jax.lax.scan(one, (trained0, optim.init(trained0)),
                                      jax.random.split(key, 600))
        return params

    c_out = {}
    for name, fn in (("rnd", cur.rnd_loss), ("xrnd", cur.xrnd_loss)):
        params = jax.jit(lambda f=fn: train(f))()
        c_in = float(jnp.mean(cur.rnd_curiosity(params, fixed, cluster, spec)))
        c_out[name] = float(jnp.mean(cur.rnd_curiosity(params, fixed, outside, spec)))
        assert c_out[name] > c_in
    assert c_out["xrnd"] > 1.5 * c_out["rnd"], c_out  # measured: 0.33 vs 0.14


def test_statistics_and_normalisation():
    c = jnp.array([1.0, 2.0, 3.0, 6.0])
    stats = cur.compute_stats(c)
    np.testing.assert_allclose([stats.mu, stats.sigma], [3.0, np.std([1, 2, 3, 6])], rtol=1e-6)
    np.testing.assert_allclose(cur.normalise(jnp.array([3.0, 6.0]), stats),
                               [0.0, 3.0 / np.std([1, 2, 3, 6])], rtol=1e-6)
    np.testing.assert_array_equal(cur.normalise(c, cur.CuriosityStats.empty()), 0.0)
    np.testing.assert_array_equal(cur.bonus(c, cur.CuriosityStats.empty()), 0.0)
    flat = cur.compute_stats(jnp.full((5,), 2.0))
    assert float(flat.sigma) == np.float32(cur.SIGMA_FLOOR)


def test_observation_statistics_and_standardisation():
    obs = jnp.array([[0.0, 10.0, 1.0], [2.0, 10.0, 1.0], [4.0, 10.0, 1.0], [10.0, 10.0, 1.0]])
    stats = cur.compute_obs_stats(obs)
    np.testing.assert_allclose(stats.mean, [4.0, 10.0, 1.0], rtol=1e-6)
    np.testing.assert_allclose(stats.std, [np.std([0, 2, 4, 10]), cur.OBS_STD_FLOOR,
                                           cur.OBS_STD_FLOOR], rtol=1e-6)
    sd = np.std([0, 2, 4, 10])
    probe = jnp.array([[4.0 + sd, 10.0, 1.0], [4.0 - 9 * sd, 10.0 + 1.0, 1.0 - 1e-3]])
    np.testing.assert_allclose(cur.standardise(probe, stats), [[1.0, 0.0, 0.0], [-5.0, 5.0, -5.0]],
                               rtol=1e-5)
    identity = cur.ObsStats.identity(3)
    np.testing.assert_array_equal(cur.standardise(jnp.array([[0.5, -7.0, 6.0]]), identity),
                                  [[0.5, -5.0, 5.0]])


def test_config_choices_are_the_registry():
    """`curiosity=` accepts exactly the registered models (and none)."""
    assert set(CURIOSITIES) == set(cur.MODELS) | {"none"}
