"""How fast this machine runs a run's own matmuls in bfloat16 against float32: a probe of about
a second on two cores (1.0-1.1 s at the paper's sizes on an AMD EPYC of family 25, most of it the
two small compilations, run side by side), cached per CPU kind.

Which precision is faster depends on the CPU kind, and no one flag says which: an Intel Xeon's
AMX ran bfloat16 faster, an AMD EPYC of family 25 with AVX2 only ran a bf16 training chunk at
0.62x float32's speed (docs/performance.md), and AMD EPYCs with AVX512-BF16 differ by family.
So a `precision=bfloat16` run on a CPU times the update's shapes (the actor's and one
critic's forward and backward pass at `batch_size` rows) in both precisions, alternating, and
says so only where bfloat16 was measured slower (`notice`). The result is kept in
~/.cache/catsac_jax/precision-probe.json (beside the compilation cache; $CATSAC_JAX_PROBE_CACHE
moves it), keyed by the CPU kind, jax's version and the shapes, so a machine probes each shape
once.
"""

from __future__ import annotations

import concurrent.futures
import json
import os
import statistics
import time
from dataclasses import dataclass

from catsac_jax import rundir

# bfloat16 counts as slower only below this share of float32's speed: the probe's noise.
SLOWER_BELOW = 0.95
# ...and as clearly faster, for precision=auto, from this share on.
FASTER_FROM = 1.15
# Whether bfloat16 has been shown to learn as well as float32 (None: not settled). CAT-SAC in
# bfloat16 ended 12% and 39% below float32 at 100K on halfcheetah and hopper, 4 seeds each,
# p 0.52 and 0.74 (experiments/results/mujoco/precision.md): no difference 4 seeds detect, and
# no reassurance either. The check that settles it is experiments/results/precision/ (make
# precision: SAC and CAT-SAC, 200K); its report's verdict line names the value this must take
# (tests/test_precision_campaign.py holds them together). Until then precision=auto keeps float32.
BF16_LEARNS_AS_WELL: bool | None = None
ROUNDS = 5  # alternating rounds; each times a few calls of each precision
CALLS = 3


@dataclass(frozen=True)
class Shapes:
    """What the probe times: MLPs of `hidden` widths at `batch` rows, from `inputs` to `outputs`
    features each ((obs, 2 x act) for the actor, (obs + act, 1) for a critic)."""

    batch: int
    hidden: tuple[int, ...]
    mlps: tuple[tuple[int, int], ...]

    @classmethod
    def of_run(cls, batch_size: int, hidden: tuple[int, ...], obs_dim: int, act_dim: int) -> Shapes:
        return cls(batch_size, tuple(hidden), ((obs_dim, 2 * act_dim), (obs_dim + act_dim, 1)))

    def key(self) -> str:
        return f"b{self.batch}-h{'x'.join(map(str, self.hidden))}-" + "-".join(
            f"{i}to{o}" for i, o in self.mlps)


def cpu_kind(info: dict[str, str]) -> str:
    """The cache's name for a CPU (`host.resources.cpu_info()`'s fields): model name, family,
    model and whether it has AMX, AVX512-BF16 or AVX2."""
    flags = set(info.get("flags", "").split())
    units = [u for u in ("amx_bf16", "avx512_bf16", "avx2") if u in flags]
    return (f"{info.get('model name', 'unknown CPU')} (family {info.get('cpu family', '?')} "
            f"model {info.get('model', '?')}, {units[0] if units else 'no bf16 unit'})")


def cache_path() -> str:
    return os.environ.get("CATSAC_JAX_PROBE_CACHE") or os.path.join(
        os.path.expanduser("~"), ".cache", "catsac_jax", "precision-probe.json")


def _timed(shapes: Shapes) -> float:
    """bfloat16's speed as a share of float32's (float32 seconds / bfloat16 seconds) on the
    shapes: medians over alternating rounds, compilation excluded."""
    import jax
    import jax.numpy as jnp
    import numpy as np

    from catsac_jax.algo import precision

    rng = np.random.default_rng(0)
    params = []
    for inputs, outputs in shapes.mlps:
        widths = (inputs, *shapes.hidden, outputs)
        params.append([((rng.normal(size=(a, b)) / np.sqrt(a)).astype(np.float32),
                        np.zeros(b, np.float32)) for a, b in zip(widths[:-1], widths[1:], strict=True)])
    xs = [rng.normal(size=(shapes.batch, i)).astype(np.float32) for i, _ in shapes.mlps]
    # Made in numpy and copied over: a jnp op per array would compile (and cost) one more program.
    params, xs = jax.device_put((params, xs))

    def program(compute: str):
        def loss(params, xs):
            total = 0.0
            for layers, x in zip(params, xs, strict=True):
                for i, (kernel, bias) in enumerate(layers):
                    x = precision.dense(x, kernel, bias, compute)
                    x = jax.nn.relu(x) if i < len(layers) - 1 else x
                total = total + jnp.sum(x * x)
            return total

        return jax.jit(jax.grad(loss)).lower(params, xs)

    # Traced here, compiled side by side: XLA compiles without the GIL, and the two
    # compilations are most of the probe's time.
    lowered = {p: program(p) for p in ("float32", "bfloat16")}
    with concurrent.futures.ThreadPoolExecutor(len(lowered)) as pool:
        compiled = dict(zip(lowered, pool.map(lambda low: low.compile(), lowered.values()),
                            strict=True))
    for fn in compiled.values():
        jax.block_until_ready(fn(params, xs))
    seconds = {p: [] for p in compiled}
    for _ in range(ROUNDS):
        for name, fn in compiled.items():
            start = time.perf_counter()
            for _ in range(CALLS):
                out = fn(params, xs)
            jax.block_until_ready(out)
            seconds[name].append(time.perf_counter() - start)
    return statistics.median(seconds["float32"]) / statistics.median(seconds["bfloat16"])


def _read(path: str) -> dict:
    try:
        with open(path) as fh:
            data = json.load(fh)
        return data if isinstance(data, dict) else {}
    except (OSError, ValueError):
        return {}


def bf16_speed(shapes: Shapes, cpu_kind: str, timer=_timed) -> float:
    """bfloat16's speed as a share of float32's on `shapes` here: cached, else probed and
    cached (a cache that cannot be written costs only the next probe)."""
    import jax

    path, key = cache_path(), f"{cpu_kind} | jax {jax.__version__} | {shapes.key()}"
    cached = _read(path).get(key)
    if isinstance(cached, (int, float)) and cached > 0:
        return float(cached)
    ratio = timer(shapes)
    data = _read(path)
    data[key] = round(ratio, 3)
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        rundir.write_atomically(path, json.dumps(data, indent=1, sort_keys=True))
    except OSError:
        pass
    return ratio


def notice(ratio: float) -> str | None:
    """The line a `precision=bfloat16` run prints where the probe saw bfloat16 slower."""
    if ratio >= SLOWER_BELOW:
        return None
    return (f"note: precision=bfloat16 ran this run's matmuls at {ratio:.2f}x float32's speed on "
            "this CPU (a probe of its shapes; docs/performance.md); going on in bfloat16 as asked")


def auto(ratio: float | None, learns_as_well: bool | None = BF16_LEARNS_AS_WELL) -> tuple[str, str]:
    """(the precision precision=auto picks, the line that says why) from the probe's `ratio`
    (None: not probed, e.g. not on a CPU or several processes)."""
    speed = (f"bfloat16 probed at {ratio:.2f}x float32's speed here" if ratio is not None
             else "bfloat16's speed not probed here")
    if learns_as_well is not True:
        why = ("whether it learns as well as float32 is not settled: docs/usage.md"
               if learns_as_well is None else "it learned worse than float32: docs/usage.md")
        return "float32", f"precision=auto: float32 ({speed}; {why})"
    if ratio is not None and ratio >= FASTER_FROM:
        return "bfloat16", f"precision=auto: bfloat16 ({speed})"
    return "float32", f"precision=auto: float32 ({speed}, not {FASTER_FROM:.2f}x or more)"
