import chex
import jax
import jax.numpy as jnp
import numpy as np
from absl.testing import parameterized

from catsac_jax.algo import losses
from catsac_jax.algo.networks import Actor, TwinCritic
from tests.helpers import random_batch


def test_critic_target_hand_computed():
    """Three transitions: ordinary, terminated (no bootstrap), truncated (bootstraps)."""
    reward = jnp.array([1.0, 2.0, -1.0])
    terminated = jnp.array([False, True, False])
    next_q = jnp.array([10.0, 10.0, 4.0])
    alpha = jnp.array([0.5, 0.5, 2.0])
    log_pi = jnp.array([-2.0, -2.0, 1.0])
    y = losses.critic_target(reward, terminated, 0.9, next_q, alpha, log_pi)
    # 1 + 0.9 * (10 + 1) = 10.9;  2 (terminated);  -1 + 0.9 * (4 - 2) = 0.8 (truncated bootstraps)
    np.testing.assert_allclose(y, [10.9, 2.0, 0.8], rtol=1e-6)


def test_critic_loss_hand_computed():
    """With zero weights the critics output their biases; the loss is sum_i mean (b_i - y)^2."""
    batch = random_batch(jax.random.PRNGKey(0), batch=4)
    net = TwinCritic((8,))
    params = net.init(jax.random.PRNGKey(1), batch.obs, batch.action)
    params = jax.tree.map(jnp.zeros_like, params)
    params["params"]["q1"]["Dense_1"]["bias"] = jnp.array([1.0])
    params["params"]["q2"]["Dense_1"]["bias"] = jnp.array([-1.0])
    y = jnp.array([0.0, 1.0, 2.0, 3.0])
    loss, _ = losses.critic_loss(params, net, batch, y)
    expected = np.mean((1 - np.asarray(y)) ** 2) + np.mean((-1 - np.asarray(y)) ** 2)
    np.testing.assert_allclose(loss, expected, rtol=1e-6)


class ActorLossTest(parameterized.TestCase):
    @chex.variants(with_jit=True, without_jit=True)
    def test_shapes_and_alpha_is_constant(self):
        batch = random_batch(jax.random.PRNGKey(2))
        actor, critic = Actor((16, 16), 3), TwinCritic((16, 16))
        a_params = actor.init(jax.random.PRNGKey(3), batch.obs)
        c_params = critic.init(jax.random.PRNGKey(4), batch.obs, batch.action)
        alpha = jnp.full((32,), 0.3)

        def loss_fn(params, alpha):
            return losses.actor_loss(params, actor, critic, c_params, batch.obs, alpha,
                                     jax.random.PRNGKey(5))

        (loss, info), grads = self.variant(jax.value_and_grad(loss_fn, has_aux=True))(
            a_params, alpha)
        chex.assert_shape(loss, ())
        chex.assert_shape(info["log_pi"], (32,))
        chex.assert_tree_all_finite((loss, grads))
        alpha_grad = jax.grad(lambda al: loss_fn(a_params, al)[0])(alpha)
        np.testing.assert_array_equal(alpha_grad, np.zeros(32))
