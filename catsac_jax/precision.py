"""The networks' dense layer in either precision (config key `precision`).

`float32`: a plain float32 matmul, exactly what `flax.linen.Dense` computes.
`bfloat16`: the matmul's inputs rounded to bfloat16, products accumulated in float32
(`preferred_element_type`), in the forward pass and in both backward products; parameters,
biases, layer outputs and everything computed from them (losses, targets, log-probabilities,
temperatures, curiosity statistics) stay float32. This CPU's AMX / AVX512-BF16 units and GPUs
run such matmuls several times faster than float32 ones.

`grad_rows=n` makes the parameters' gradient count only the first n rows of the input while
the input's gradient still counts every row. Two losses on one network can then share a
single wider matmul (rows [0, n) for the loss that trains the network, rows [n, end) for a loss
that only differentiates through it) and each still gets exactly its own gradient: an MLP's
rows never mix, so a row's cotangent comes from its own loss term alone.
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


@functools.partial(jax.custom_vjp, nondiff_argnums=(3, 4))
def _dense(x, kernel, bias, compute, grad_rows):
    return _dot(x.astype(compute), kernel.astype(compute), _ROWS_BY_COLUMNS) + bias


def _dense_fwd(x, kernel, bias, compute, grad_rows):
    # The rounded operands are what the backward products need: keep them, not the originals.
    x_c, kernel_c = x.astype(compute), kernel.astype(compute)
    return _dot(x_c, kernel_c, _ROWS_BY_COLUMNS) + bias, (x_c, kernel_c)


def _dense_bwd(compute, grad_rows, saved, g):
    x_c, kernel_c = saved
    rows = x_c.shape[0] if grad_rows is None else grad_rows
    g_c = g.astype(compute)
    d_x = _dot(g_c, kernel_c, _BY_TRANSPOSED)
    d_kernel = _dot(x_c[:rows], g_c[:rows], _OVER_ROWS)
    return d_x, d_kernel, jnp.sum(g[:rows], axis=0)


_dense.defvjp(_dense_fwd, _dense_bwd)


def dense(x: jnp.ndarray, kernel: jnp.ndarray, bias: jnp.ndarray, precision: str,
          grad_rows: int | None = None) -> jnp.ndarray:
    """x [..., K] @ kernel [K, N] + bias [N] in `precision`; see the module doc."""
    if precision not in _COMPUTE:
        raise ValueError(f"precision={precision} is not one of: {', '.join(PRECISIONS)}")
    if precision == "float32" and grad_rows is None:
        # flax.linen.Dense's own computation, so float32 results stay bitwise what they were.
        y = lax.dot_general(x, kernel, (((x.ndim - 1,), (0,)), ((), ())))
        return y + jnp.reshape(bias, (1,) * (y.ndim - 1) + (-1,))
    if grad_rows is not None and (x.ndim != 2 or not 0 < grad_rows <= x.shape[0]):
        raise ValueError(f"grad_rows={grad_rows} needs a 2-D input with at least that many rows, "
                         f"got shape {x.shape}")
    lead = x.shape[:-1]
    y = _dense(x.reshape(-1, x.shape[-1]), kernel, bias, _COMPUTE[precision], grad_rows)
    return y.reshape(lead + (kernel.shape[1],))
