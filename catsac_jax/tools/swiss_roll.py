"""The Swiss Roll maze: RND versus X-RND on feature inputs (paper Sec. 5.2, App. B; docs/algorithm.md
sec. 7).

A square grid whose free cells form one spiral corridor, walls one cell thick between its turns,
from the outer corner (start) to the centre (goal). The agent walks the only path; each time it
reaches a new cell, the curiosity model trains on the (x, y) positions of all cells visited so
far, and then scores every cell of the corridor. Curiosity models, their losses and the Adam step
are the learner's own (`curiosity.MODELS`, `optim.step`).

`run(cfg, method)` is one jitted program, vmapped over seeds; `metrics` turns its curiosity
tensor into the three numbers per visit count that the experiment reports.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from catsac_jax.algo import curiosity as cur
from catsac_jax.algo import optim
from catsac_jax.algo.transition import Transition

METHODS = ("rnd", "xrnd")
FAR_AHEAD = 10  # "unvisited cells at least 10 cells further along the path"
_HEADINGS = ((0, 1), (1, 0), (0, -1), (-1, 0))  # (row, col) steps: right, down, left, up


@dataclass(frozen=True)
class SwissRollConfig:
    """The experiment's settings: Table 2's (S.R.) values, the rest marked [choice]."""

    size: int = 15  # grid side in cells, odd [choice]
    seeds: int = 8
    steps_per_cell: int = 100  # Adam steps after each new cell [choice: Table 2's #batch, 100]
    batch_size: int = 64  # (S.R.)
    hidden_layers: int = 1  # (S.R.)
    hidden_size: int = 16  # (S.R.)
    features: int = 16  # (S.R.)
    beta: float = 0.5  # (S.R.)
    margin: float = 0.2  # (S.R.)
    lr: float = 3e-4  # Table 2
    seed: int = 0

    def __post_init__(self):
        for name in ("seeds", "steps_per_cell", "batch_size", "hidden_layers", "hidden_size",
                     "features"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if self.size < 5 or self.size % 2 == 0:
            raise ValueError(f"size must be an odd number >= 5 (a spiral needs a wall between "
                             f"its turns), got {self.size}")
        if self.margin <= 0 or self.beta < 0 or self.lr <= 0:
            raise ValueError(f"need margin > 0, beta >= 0 and lr > 0, got margin={self.margin}, "
                             f"beta={self.beta}, lr={self.lr}")

    def replace(self, **changes) -> SwissRollConfig:
        return dataclasses.replace(self, **changes)


def spiral_path(size: int) -> np.ndarray:
    """The corridor's cells in walking order, int [L, 2] of (row, col), from the corner (0, 0)
    to the centre. Walks straight while the cell ahead is free and the one beyond it is not
    corridor (which keeps a wall between the turns), otherwise turns clockwise."""
    carved = np.zeros((size, size), bool)

    def free(r, c):
        return 0 <= r < size and 0 <= c < size and not carved[r, c]

    def beyond_is_corridor(r, c):
        return 0 <= r < size and 0 <= c < size and carved[r, c]

    row, col, heading = 0, 0, 0
    carved[row, col] = True
    path = [(row, col)]
    while True:
        for turn in range(2):  # straight on, else clockwise; a second turn would double back
            dr, dc = _HEADINGS[(heading + turn) % 4]
            if free(row + dr, col + dc) and not beyond_is_corridor(row + 2 * dr, col + 2 * dc):
                heading = (heading + turn) % 4
                row, col = row + dr, col + dc
                carved[row, col] = True
                path.append((row, col))
                break
        else:
            return np.asarray(path, np.int32)


def positions(path: np.ndarray, size: int) -> np.ndarray:
    """Feature of each cell: its (x, y) centre scaled to [-1, 1]^2, float32 [L, 2]."""
    x = path[:, 1] / (size - 1) * 2.0 - 1.0
    y = 1.0 - path[:, 0] / (size - 1) * 2.0
    return np.stack([x, y], axis=-1).astype(np.float32)


def _spec(cfg: SwissRollConfig, method: str) -> cur.CuriositySpec:
    return cur.CuriositySpec(name=method, obs_dim=2, act_dim=0,
                             hidden=(cfg.hidden_size,) * cfg.hidden_layers, features=cfg.features)


def _states(obs: jnp.ndarray) -> Transition:
    """Positions as the Transition batch the curiosity models read (only `obs` is used)."""
    n = obs.shape[0]
    zeros = jnp.zeros((n,), jnp.float32)
    flags = jnp.zeros((n,), jnp.bool_)
    return Transition(obs=obs, action=jnp.zeros((n, 0), jnp.float32), reward=zeros,
                      next_obs=obs, terminated=flags, truncated=flags)


def run(cfg: SwissRollConfig, method: str) -> jnp.ndarray:
    """Curiosity of every cell after each new cell, float32 [seeds, L visit counts, L cells]:
    entry [s, n - 1, i] is c(cell i) once the agent has visited cells 0..n-1 and trained.

    Seed s uses the same initial networks and minibatches for both methods, so RND and X-RND
    differ only in their loss."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    cells = jnp.asarray(positions(spiral_path(cfg.size), cfg.size))  # [L, 2]
    spec = _spec(cfg, method)
    model = cur.MODELS[method]
    every_cell = _states(cells)

    def one_seed(key):
        k_init, k_train = jax.random.split(key)
        trained, fixed = model.init(k_init, spec)

        def loss(params, batch, k_loss):
            return model.loss(params, fixed, batch, k_loss, cfg, spec)  # cfg has beta, margin

        def after_new_cell(carry, visited):
            def adam_step(carry, _):
                params, opt_state, key = carry
                key, k_batch, k_loss = jax.random.split(key, 3)
                batch = _states(cells[jax.random.randint(k_batch, (cfg.batch_size,), 0, visited)])
                grads, _ = jax.grad(loss, has_aux=True)(params, batch, k_loss)
                params, opt_state = optim.step(params, opt_state, grads, cfg.lr)
                return (params, opt_state, key), None

            carry, _ = jax.lax.scan(adam_step, carry, None, length=cfg.steps_per_cell)
            curiosity, _ = model.score(carry[0], fixed, every_cell, spec)
            return carry, curiosity

        carry = (trained, optim.init(trained), k_train)
        _, curiosity = jax.lax.scan(after_new_cell, carry, jnp.arange(1, cells.shape[0] + 1))
        return curiosity

    keys = jax.random.split(jax.random.PRNGKey(cfg.seed), cfg.seeds)
    return jax.jit(jax.vmap(one_seed))(keys)


@jax.jit
def roc_auc(scores: jnp.ndarray, positive: jnp.ndarray) -> jnp.ndarray:
    """P(score of a random positive > that of a random negative), ties counting one half
    (Mann-Whitney); NaN when either class is empty. scores float [N], positive bool [N]."""
    above = (scores[:, None] > scores[None, :]) + 0.5 * (scores[:, None] == scores[None, :])
    pairs = positive[:, None] & ~positive[None, :]  # [pos i, neg j]
    n_pairs = jnp.sum(pairs)
    return jnp.where(n_pairs > 0, jnp.sum(above * pairs) / jnp.maximum(n_pairs, 1), jnp.nan)


@jax.jit
def _metrics(curiosity: jnp.ndarray, margin) -> dict[str, jnp.ndarray]:
    num_cells = curiosity.shape[-1]
    cell = jnp.arange(num_cells)
    visits = jnp.arange(1, num_cells + 1)
    visited = cell[None, :] < visits[:, None]  # [n, i]
    far = cell[None, :] >= visits[:, None] - 1 + FAR_AHEAD  # the agent stands on cell n - 1
    clipped = jnp.minimum(curiosity, margin)

    def masked_mean(values, mask):
        count = jnp.sum(mask, axis=-1)
        return jnp.where(count > 0, jnp.sum(values * mask, axis=-1) / jnp.maximum(count, 1),
                         jnp.nan)

    auc = jax.vmap(jax.vmap(roc_auc, in_axes=(0, 0)), in_axes=(0, None))(curiosity, ~visited)
    return {
        "auc": auc,
        "far_unvisited_fraction": masked_mean(clipped, far) / margin,
        "visited_clipped": masked_mean(clipped, visited),
    }


METRICS = {  # name: (short label, description)
    "auc": ("AUC", "ROC-AUC, unvisited vs visited cells (raw curiosity; higher is better)"),
    "far_unvisited_fraction": (
        "far unvisited min(c, m) / m",
        f"mean clipped curiosity of unvisited cells >= {FAR_AHEAD} cells ahead, as a fraction "
        "of m (higher is better)"),
    "visited_clipped": ("visited min(c, m)",
                        "mean clipped curiosity of visited cells (lower is better)"),
}
HIGHER_IS_BETTER = {"auc": True, "far_unvisited_fraction": True, "visited_clipped": False}


def metrics(curiosity: jnp.ndarray, margin: float) -> dict[str, np.ndarray]:
    """Per seed and visit count n = 1..L, float [seeds, L] each, NaN where undefined (AUC once
    every cell is visited; the far fraction when no cell lies FAR_AHEAD beyond the agent)."""
    return {k: np.asarray(v) for k, v in _metrics(curiosity, margin).items()}
