"""The networks' dense layer in either precision (config key `precision`).

`float32`: a plain float32 matmul, exactly what `flax.linen.Dense` computes.
`bfloat16`: the matmul's inputs rounded to bfloat16, products accumulated in float32
(`preferred_element_type`), in the forward pass and in both backward products; parameters,
biases, layer outputs and everything computed from them (losses, targets, log-probabilities,
temperatures, curiosity statistics) stay float32. An Intel Xeon's AMX units and GPUs run such
matmuls several times faster than float32 ones; on some CPUs without AMX XLA ran them slower,
and a bf16 run on a CPU measures which (catsac_jax.host.precision_probe).
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
from jax import lax

from catsac_jax.config import PRECISIONS

_COMPUTE = {"float32": jnp.float32, "bfloat16": jnp.bfloat16}


_ROWS_BY_COLUMNS = (((1,), (0,)), ((), ()))  # x [M, K] @ w [K, N]
_BY_TRANSPOSED = (((1,), (1,)), ((), ()))  # g [M, N] @ w [K, N]^T
_OVER_ROWS = (((0,), (0,)), ((), ()))  # x [M, K]^T @ g [M, N]


def _dot(a, b, dims):
    """A matmul of operands already in the compute dtype, accumulated in float32."""
    return lax.dot_general(a, b, dims, preferred_element_type=jnp.float32)


@functools.partial(jax.custom_vjp, nondiff_argnums=(3,))
def _dense(x, kernel, bias, compute):
    return _dot(x.astype(compute), kernel.astype(compute), _ROWS_BY_COLUMNS) + bias


def _dense_fwd(x, kernel, bias, compute):
    # The rounded operands are what the backward products need: keep them, not the originals
    # (JAX's own rule would round them again and run the products on float32 cotangents).
    x_c, kernel_c = x.astype(compute), kernel.astype(compute)
    return _dot(x_c, kernel_c, _ROWS_BY_COLUMNS) + bias, (x_c, kernel_c)


def _dense_bwd(compute, saved, g):
    x_c, kernel_c = saved
    g_c = g.astype(compute)
    return (_dot(g_c, kernel_c, _BY_TRANSPOSED), _dot(x_c, g_c, _OVER_ROWS),
            jnp.sum(g, axis=0))


_dense.defvjp(_dense_fwd, _dense_bwd)


def dense(x: jnp.ndarray, kernel: jnp.ndarray, bias: jnp.ndarray, precision: str) -> jnp.ndarray:
    """x [..., K] @ kernel [K, N] + bias [N] in `precision`; see the module doc."""
    if precision not in _COMPUTE:
        raise ValueError(f"precision={precision} is not one of: {', '.join(PRECISIONS)}")
    if precision == "float32":
        # flax.linen.Dense's own computation, so float32 results stay bitwise what they were.
        y = lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
        return y + jnp.reshape(bias, (1,) * (y.ndim - 1) + (-1,))
    lead = x.shape[:-1]
    y = _dense(x.reshape(-1, x.shape[-1]), kernel, bias, _COMPUTE[precision])
    return y.reshape(lead + (kernel.shape[1],))
