import chex
import jax
import jax.numpy as jnp
from absl.testing import parameterized

from catsac_jax.algo.networks import ICM, LOG_STD_MAX, LOG_STD_MIN, MLP, Actor, TwinCritic

OBS, ACT, B = 7, 3, 5


class NetworkShapeTest(parameterized.TestCase):
    def setUp(self):
        self.obs = jax.random.normal(jax.random.PRNGKey(0), (B, OBS))
        self.act = jnp.tanh(jax.random.normal(jax.random.PRNGKey(1), (B, ACT)))

    @chex.variants(with_jit=True, without_jit=True)
    def test_actor(self):
        net = Actor((16, 16), ACT)
        params = net.init(jax.random.PRNGKey(2), self.obs)
        # Large weights push the raw log-std beyond both clamps.
        params = jax.tree.map(lambda p: p * 50.0, params)
        mean, log_std = self.variant(net.apply)(params, self.obs)
        chex.assert_shape([mean, log_std], (B, ACT))
        chex.assert_tree_all_finite((mean, log_std))
        assert jnp.all(log_std >= LOG_STD_MIN) and jnp.all(log_std <= LOG_STD_MAX)

    @chex.variants(with_jit=True, without_jit=True)
    def test_twin_critic_has_two_independent_heads(self):
        net = TwinCritic((16, 16))
        params = net.init(jax.random.PRNGKey(3), self.obs, self.act)
        q = self.variant(net.apply)(params, self.obs, self.act)
        chex.assert_shape(q, (B, 2))
        assert set(params["params"]) == {"q1", "q2"}
        assert not jnp.allclose(q[:, 0], q[:, 1])

    @chex.variants(with_jit=True, without_jit=True)
    def test_mlp_and_icm(self):
        mlp = MLP((16,) * 4, 8)
        p = mlp.init(jax.random.PRNGKey(4), self.obs)
        chex.assert_shape(self.variant(mlp.apply)(p, self.obs), (B, 8))
        assert len(p["params"]) == 5  # 4 hidden layers + output

        icm = ICM((16, 16), 8, ACT)
        p = icm.init(jax.random.PRNGKey(5), self.obs, self.act, self.obs)
        pred, target, act_pred = self.variant(icm.apply)(p, self.obs, self.act, self.obs)
        chex.assert_shape([pred, target], (B, 8))
        chex.assert_shape(act_pred, (B, ACT))
        chex.assert_tree_all_finite((pred, target, act_pred))
