import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from absl.testing import parameterized

from catsac_jax.algo import buffer
from catsac_jax.algo.transition import Transition, example_transition


def _transitions(start, n, obs_dim=2, act_dim=1):
    """n transitions whose every field encodes its sequence number start..start+n-1."""
    i = jnp.arange(start, start + n, dtype=jnp.float32)
    return Transition(
        obs=jnp.stack([i, -i], axis=-1)[:, :obs_dim],
        action=i[:, None].repeat(act_dim, axis=1),
        reward=i,
        next_obs=jnp.stack([i + 0.5, -i], axis=-1)[:, :obs_dim],
        terminated=(jnp.arange(start, start + n) % 3) == 0,
        truncated=(jnp.arange(start, start + n) % 5) == 0,
    )


def _empty(capacity):
    return buffer.init(example_transition(2, 1), capacity)


class BufferTest(parameterized.TestCase):
    def test_dtypes_and_shapes(self):
        buf = _empty(7)
        assert buf.capacity == 7
        chex.assert_shape(buf.data.obs, (7, 2))
        assert buf.data.terminated.dtype == jnp.bool_ and buf.data.truncated.dtype == jnp.bool_
        assert buf.data.reward.dtype == jnp.float32
        assert int(buf.size) == 0 and int(buf.ptr) == 0

    @chex.variants(with_jit=True, without_jit=True)
    def test_wraparound_and_fifo_overwrite(self):
        add = self.variant(buffer.add)
        buf = add(_empty(5), _transitions(0, 3))
        assert int(buf.ptr) == 3 and int(buf.size) == 3
        buf = add(buf, _transitions(3, 4))  # slots 3, 4, 0, 1: overwrites the two oldest
        assert int(buf.ptr) == 2 and int(buf.size) == 5
        np.testing.assert_array_equal(buf.data.reward, [5, 6, 2, 3, 4])
        np.testing.assert_array_equal(buf.data.next_obs[:, 0], [5.5, 6.5, 2.5, 3.5, 4.5])
        np.testing.assert_array_equal(buf.data.terminated, [False, True, False, True, False])

    def test_rejects_wrong_dtype_and_oversized_batch(self):
        bad = _transitions(0, 2).replace(terminated=jnp.zeros((2,), jnp.float32))
        with pytest.raises(AssertionError):
            buffer.add(_empty(5), bad)
        with pytest.raises(ValueError, match="capacity"):
            buffer.add(_empty(2), _transitions(0, 3))

    @chex.variants(with_jit=True, without_jit=True)
    def test_samples_only_filled_slots(self):
        buf = buffer.add(_empty(100), _transitions(10, 7))
        batch = self.variant(buffer.sample, static_argnums=2)(buf, jax.random.PRNGKey(0), 512)
        chex.assert_shape(batch.obs, (512, 2))
        rewards = np.asarray(batch.reward)
        assert set(rewards.tolist()) == set(range(10, 17))  # all filled slots, nothing else
        # Rows stay whole transitions.
        np.testing.assert_array_equal(batch.obs[:, 0], rewards)
        np.testing.assert_array_equal(batch.next_obs[:, 0], rewards + 0.5)

    def test_matches_numpy_ring_on_random_adds(self):
        rng = np.random.default_rng(0)
        capacity, count = 13, 0
        ring_obs, ring_term = np.zeros((capacity, 2), np.float32), np.zeros(capacity, bool)
        ptr = size = 0
        buf = _empty(capacity)
        add = jax.jit(buffer.add)
        for _ in range(30):
            n = int(rng.integers(1, capacity + 1))
            batch = _transitions(count, n)
            buf = add(buf, batch)
            for j in range(n):  # the plain one-at-a-time ring
                ring_obs[ptr], ring_term[ptr] = batch.obs[j], batch.terminated[j]
                ptr, size = (ptr + 1) % capacity, min(size + 1, capacity)
            count += n
            np.testing.assert_array_equal(buf.data.obs, ring_obs)
            np.testing.assert_array_equal(buf.data.terminated, ring_term)
            assert (int(buf.ptr), int(buf.size)) == (ptr, size)
