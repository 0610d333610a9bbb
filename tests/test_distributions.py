import chex
import jax
import jax.numpy as jnp
import numpy as np
from absl.testing import parameterized

from catsac_jax.algo import distributions


class DistributionTest(parameterized.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_sample_shapes_and_bounds(self):
        mean = jnp.linspace(-3, 3, 12).reshape(4, 3)
        log_std = jnp.full((4, 3), -0.5)
        action, logp = self.variant(distributions.sample)(jax.random.PRNGKey(0), mean, log_std)
        chex.assert_shape(action, (4, 3))
        chex.assert_shape(logp, (4,))
        chex.assert_tree_all_finite((action, logp))
        assert np.all(np.abs(action) < 1)

    def test_log_prob_matches_change_of_variables(self):
        """log pi(a) = log N(atanh a) - sum log(1 - a^2), computed directly."""
        key = jax.random.PRNGKey(1)
        mean = jax.random.normal(key, (64, 2))
        log_std = jax.random.uniform(key, (64, 2), minval=-1.5, maxval=0.5)
        u = mean + jnp.exp(log_std) * jax.random.normal(jax.random.PRNGKey(2), (64, 2))
        a = np.tanh(np.asarray(u, np.float64))
        std = np.exp(np.asarray(log_std, np.float64))
        normal = -0.5 * ((np.arctanh(a) - np.asarray(mean)) / std) ** 2 - np.log(std * np.sqrt(2 * np.pi))
        direct = np.sum(normal - np.log(1 - a**2), axis=-1)
        np.testing.assert_allclose(distributions.log_prob(mean, log_std, u), direct, rtol=1e-4,
                                   atol=1e-4)

    def test_density_integrates_to_one_in_1d(self):
        mean, log_std = jnp.array([[0.7]]), jnp.array([[-0.3]])
        a = np.linspace(-1 + 1e-7, 1 - 1e-7, 200_001)
        u = jnp.arctanh(jnp.asarray(a, jnp.float32))[:, None]
        density = np.exp(np.asarray(distributions.log_prob(mean, log_std, u), np.float64))
        assert abs(np.trapezoid(density, a) - 1.0) < 1e-3

    def test_log_prob_stable_at_saturation(self):
        """Where tanh(u) rounds to 1 the naive log(1 - tanh^2) is -inf; ours stays finite."""
        u = jnp.array([[30.0, -40.0]])
        logp = distributions.log_prob(jnp.zeros((1, 2)), jnp.zeros((1, 2)), u)
        chex.assert_tree_all_finite(logp)
        expected = np.sum(-0.5 * np.array([30.0, 40.0]) ** 2 - 0.5 * np.log(2 * np.pi)
                          - 2 * (np.log(2) - np.abs([30.0, 40.0])))
        np.testing.assert_allclose(logp[0], expected, rtol=1e-5)

    def test_mode_is_tanh_of_mean(self):
        mean = jnp.array([-2.0, 0.0, 0.3])
        np.testing.assert_allclose(distributions.mode(mean), np.tanh([-2.0, 0.0, 0.3]), rtol=1e-6)
