import chex
import jax
import jax.numpy as jnp
import numpy as np
from absl.testing import parameterized

from catsac_jax.algo import temperature as T

K = 3


def test_num_levels_is_ceil_of_abs_target():
    assert T.num_levels(-8.0) == 8  # ant: 17 table entries
    assert T.num_levels(-1.0) == 1
    assert T.num_levels(-2.5) == 3
    assert T.init_table("discrete", 8, 1.0).shape == (17,)
    assert T.init_table("global", 8, 1.0).shape == (1,)
    np.testing.assert_allclose(T.init_table("real", 2, 0.5), np.log(0.5) * np.ones(5), rtol=1e-6)


def test_level_rounding_and_clipping():
    z = jnp.array([-10.0, -3.4, -0.6, -0.4, 0.0, 0.49, 0.51, 2.6, 3.0, 99.0])
    np.testing.assert_array_equal(T.level_index(z, K), [-3, -3, -1, 0, 0, 0, 1, 3, 3, 3])


def test_discrete_picks_table_entry_and_target():
    table = jnp.arange(2 * K + 1, dtype=jnp.float32)  # entry k + K holds k + K
    z = jnp.array([-5.0, -1.2, 0.3, 2.7])
    np.testing.assert_allclose(T.log_alpha(table, z, "discrete", K), [0, 2, 3, 6])
    np.testing.assert_allclose(T.target_entropy(z, -3.0, "discrete", K, rev=False),
                               [-6, -4, -3, 0])
    # rev flips the offset, same index.
    np.testing.assert_allclose(T.target_entropy(z, -3.0, "discrete", K, rev=True), [0, -2, -3, -6])


def test_level_scale_multiplies_the_offset_not_the_level():
    z = jnp.array([-5.0, -1.2, 0.3, 2.7])  # levels -3, -1, 0, 3 (K = 3)
    # h = H~ + lambda k, capped at H~ + K = 0: the paper's highest target (its level +3)
    np.testing.assert_allclose(T.target_entropy(z, -3.0, "discrete", K, rev=False, scale=2.0),
                               [-9, -5, -3, 0])
    np.testing.assert_allclose(T.target_entropy(z, -3.0, "discrete", K, rev=True, scale=4.0),
                               [0, 0, -3, -15])
    np.testing.assert_allclose(T.target_entropy(z, -3.0, "real", K, rev=False, scale=2.0),
                               [-9, -5.4, -2.4, 0], rtol=1e-6)
    np.testing.assert_allclose(T.target_entropy(z, -3.0, "discrete", K, rev=False, scale=0.5),
                               [-4.5, -3.5, -3, -1.5])  # below the cap: untouched
    # the table entry stays the level's own
    table = jnp.arange(2 * K + 1, dtype=jnp.float32)
    np.testing.assert_allclose(T.log_alpha(table, z, "discrete", K), [0, 2, 3, 6])


def test_the_papers_lambda_builds_the_program_built_without_it():
    """level_scale = 1 (the default) traces to the same program as before the key existed,
    so the default CAT-SAC is bitwise what it was."""
    def without(z):
        return -3.0 + T.SCHEMES["discrete"].offset(z, K)

    def with_one(z):
        return T.target_entropy(z, -3.0, "discrete", K, rev=False, scale=1.0)

    z = jnp.zeros((4,))
    assert str(jax.make_jaxpr(with_one)(z)) == str(jax.make_jaxpr(without)(z))
    assert str(jax.make_jaxpr(with_one)(z)) != str(jax.make_jaxpr(
        lambda z: T.target_entropy(z, -3.0, "discrete", K, rev=False, scale=2.0))(z))


def test_global_ignores_curiosity():
    table = jnp.array([0.7])
    z = jnp.array([-5.0, 0.0, 9.0])
    np.testing.assert_allclose(T.log_alpha(table, z, "global", K), [0.7] * 3)
    np.testing.assert_allclose(T.target_entropy(z, -3.0, "global", K, rev=False), [-3] * 3)


def test_real_interpolation_weights_reproduce_z():
    z = jnp.linspace(-5.0, 5.0, 101)
    k0, w = T.interpolation(z, K)
    np.testing.assert_allclose(k0 + w, np.clip(z, -K, K), atol=1e-6)
    assert np.all((w >= 0) & (w <= 1))
    assert np.all((k0 >= -K) & (k0 <= K - 1))
    k0_top, w_top = T.interpolation(jnp.array([float(K)]), K)
    assert int(k0_top[0]) == K - 1 and float(w_top[0]) == 1.0
    # With a table linear in the level, the interpolated log alpha is linear in z.
    table = 2.0 * jnp.arange(-K, K + 1, dtype=jnp.float32)
    np.testing.assert_allclose(T.log_alpha(table, z, "real", K), 2.0 * np.clip(z, -K, K),
                               atol=1e-5)
    np.testing.assert_allclose(T.target_entropy(z, -3.0, "real", K, rev=False),
                               -3.0 + np.clip(z, -K, K), atol=1e-6)


class TemperatureGradientTest(parameterized.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_gradient_sign_and_untouched_entries(self):
        """Entropy below h(s) raises that level's alpha; above, lowers it; others get zero."""
        table = jnp.zeros(2 * K + 1)
        z = jnp.array([-1.0, -1.0, 2.0, 2.0])
        h = T.target_entropy(z, -3.0, "discrete", K, rev=False)  # [-4, -4, -1, -1]
        # Level -1: entropy -log pi = -5 < h = -4 (too low).  Level 2: entropy 0 > h = -1.
        log_pi = jnp.array([5.0, 5.0, 0.0, 0.0])
        grad_fn = self.variant(jax.grad(lambda t: T.loss(t, z, log_pi, h, "discrete", K)[0]))
        grad = grad_fn(table)
        step = -grad  # gradient descent direction
        assert step[-1 + K] > 0, "too little entropy must raise alpha"
        assert step[2 + K] < 0, "too much entropy must lower alpha"
        untouched = [i for i in range(2 * K + 1) if i not in (-1 + K, 2 + K)]
        np.testing.assert_array_equal(np.asarray(grad)[untouched], 0.0)
        # Value: d/dt_k = -mean(1[k] * (log pi + h)) = -(2/4) * (5 - 4) at level -1.
        np.testing.assert_allclose(grad[-1 + K], -0.5, rtol=1e-6)
        np.testing.assert_allclose(grad[2 + K], 0.5, rtol=1e-6)

    def test_real_gradient_splits_between_neighbours(self):
        table = jnp.zeros(2 * K + 1)
        z = jnp.array([0.25])
        log_pi, h = jnp.array([1.0]), jnp.array([0.0])  # gap = 1
        grad = jax.grad(lambda t: T.loss(t, z, log_pi, h, "real", K)[0])(table)
        np.testing.assert_allclose(grad[K], -0.75, rtol=1e-6)
        np.testing.assert_allclose(grad[K + 1], -0.25, rtol=1e-6)
        assert np.count_nonzero(np.asarray(grad)) == 2


def test_config_choices_are_the_registry():
    """`temperature=` accepts exactly the registered schemes."""
    from catsac_jax.config import TEMPERATURES

    assert set(TEMPERATURES) == set(T.SCHEMES)
