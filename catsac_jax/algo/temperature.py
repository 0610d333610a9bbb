"""Entropy temperatures (docs/algorithm.md sec. 3; paper Eq. 7-9, Fig. 6).

A temperature scheme maps the normalised curiosity z = (c - mu) / sigma of each state to a
log-temperature and a target entropy h(s). The parameters are a table `log_alpha` of 2K + 1
scalars for levels k = -K..K (entry k + K), K = ceil(|H~|); `global` (plain SAC) has one entry.

- global:   log alpha(s) = log_alpha[0];                 h(s) = H~
- discrete: k = clip(round(z), -K, K); log alpha = log_alpha[k];    h(s) = H~ + k  (rev: H~ - k)
            (with level_scale lambda, not in the paper: h(s) = min(H~ + lambda k, H~ + K), rev
            min(H~ - lambda k, H~ + K): no target above the paper's highest)
- real:     z' = clip(z, -K, K), k0 = floor(z'), w = z' - k0 (at z' = K: k0 = K-1, w = 1);
            log alpha = (1-w) log_alpha[k0] + w log_alpha[k0+1] [choice: interpolate in log
            space];                                              h(s) = H~ + z' (rev: H~ - z')
`round` is jnp.round (ties to even); ties have probability zero for real-valued curiosity.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp


def num_levels(target_entropy: float) -> int:
    """K = ceil(|H~|): levels run from -K to K."""
    return int(math.ceil(abs(target_entropy)))


def level_index(z: jnp.ndarray, num_levels_k: int) -> jnp.ndarray:
    """The discrete level k = clip(round(z), -K, K) of each state, as int32 [...]."""
    return jnp.clip(jnp.round(z), -num_levels_k, num_levels_k).astype(jnp.int32)


def interpolation(z: jnp.ndarray, num_levels_k: int) -> tuple[jnp.ndarray, jnp.ndarray]:
    """For `real`: the lower level k0 (int32) and weight w with k0 + w = clip(z, -K, K)."""
    zc = jnp.clip(z, -num_levels_k, num_levels_k)
    k0 = jnp.minimum(jnp.floor(zc), num_levels_k - 1)
    return k0.astype(jnp.int32), zc - k0


def _real_log_alpha(table, z, num_levels_k):
    k0, w = interpolation(z, num_levels_k)
    return (1.0 - w) * table[k0 + num_levels_k] + w * table[k0 + 1 + num_levels_k]


class Scheme(NamedTuple):
    """A temperature scheme: the table size for K levels, the per-state log alpha from the
    table and normalised curiosity z, and the offset of h(s) from H~ (negated with rev)."""

    table_size: Callable[[int], int]
    log_alpha: Callable[[jnp.ndarray, jnp.ndarray, int], jnp.ndarray]
    offset: Callable[[jnp.ndarray, int], jnp.ndarray]


# A new scheme is one entry here, plus its name in `config.TEMPERATURES` (a test checks that
# the two agree).
SCHEMES: dict[str, Scheme] = {
    "global": Scheme(lambda k: 1,
                     lambda table, z, k: jnp.broadcast_to(table[0], z.shape),
                     lambda z, k: jnp.zeros_like(z)),
    "discrete": Scheme(lambda k: 2 * k + 1,
                       lambda table, z, k: table[level_index(z, k) + k],
                       lambda z, k: level_index(z, k).astype(z.dtype)),
    "real": Scheme(lambda k: 2 * k + 1, _real_log_alpha,
                   lambda z, k: jnp.clip(z, -k, k)),
}


def _scheme(name: str) -> Scheme:
    if name not in SCHEMES:
        raise ValueError(f"unknown temperature scheme {name!r}")
    return SCHEMES[name]


def init_table(scheme: str, num_levels_k: int, init_alpha: float) -> jnp.ndarray:
    """The log-temperature table ([1] for `global`, else [2K + 1]), all log(init_alpha)."""
    return jnp.full((_scheme(scheme).table_size(num_levels_k),), math.log(init_alpha), jnp.float32)


def log_alpha(
    table: jnp.ndarray, z: jnp.ndarray, scheme: str, num_levels_k: int
) -> jnp.ndarray:
    """Per-state log-temperature [...] for normalised curiosity z [...]."""
    return _scheme(scheme).log_alpha(table, z, num_levels_k)


def target_entropy(
    z: jnp.ndarray, base: float, scheme: str, num_levels_k: int, rev: bool,
    scale: float = 1.0,
) -> jnp.ndarray:
    """The curiosity-augmented target entropy h(s) [...] (Eq. 7 with the scheme's offset,
    times `scale`, lambda: not in the paper, whose lambda is 1). With lambda != 1 no target
    exceeds the paper's highest, H~ + K: a target above the squashed Gaussian's entropy (at
    most |A| log 2) cannot be met, and its level's temperature would grow without bound."""
    offset = _scheme(scheme).offset(z, num_levels_k)
    if scale == 1.0:  # the paper's lambda = 1 compiles to the same program as without it
        return base - offset if rev else base + offset
    offset = offset * scale
    return jnp.minimum(base - offset if rev else base + offset, base + num_levels_k)


def loss(
    table: jnp.ndarray, z: jnp.ndarray, log_pi: jnp.ndarray, h: jnp.ndarray, scheme: str,
    num_levels_k: int,
) -> tuple[jnp.ndarray, dict]:
    """Eq. 8 on log alpha (tianshou style): mean[-log alpha(s) * sg(log pi(a|s) + h(s))].

    Entropy below h(s) (log pi + h > 0) raises alpha at that state's level; entries no state
    hits get exactly zero gradient.
    """
    la = log_alpha(table, z, scheme, num_levels_k)
    gap = jax.lax.stop_gradient(log_pi + h)
    return jnp.mean(-la * gap), {"entropy_gap": jnp.mean(gap)}
