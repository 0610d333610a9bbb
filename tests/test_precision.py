"""The dense layer in both precisions, and one bf16 learner update against float32's."""

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from catsac_jax import train
from catsac_jax.algo import learner, losses, precision
from catsac_jax.algo.networks import Actor, Dense, TwinCritic
from catsac_jax.config import Config, ConfigError, resolve
from catsac_jax.host import precision_probe, resources
from tests.helpers import TINY, metrics, random_batch, tiny_config

M, K, N = 12, 9, 5


def _operands(seed=0):
    k = jax.random.split(jax.random.PRNGKey(seed), 4)
    return (jax.random.normal(k[0], (M, K)), jax.random.normal(k[1], (K, N)),
            jax.random.normal(k[2], (N,)), jax.random.normal(k[3], (M, N)))


def _rounded(x):
    """x rounded to bfloat16 and back, in float64 for the hand computation."""
    return np.asarray(jnp.asarray(x).astype(jnp.bfloat16).astype(jnp.float32), np.float64)


def test_float32_dense_is_flax_dense_bitwise():
    """Same parameter names, initialisation, outputs and gradients as flax.linen.Dense."""
    x = jax.random.normal(jax.random.PRNGKey(0), (7, K))
    ours, flax_dense = Dense(N), nn.Dense(N)
    p_ours, p_flax = ours.init(jax.random.PRNGKey(1), x), flax_dense.init(jax.random.PRNGKey(1), x)
    assert jax.tree.structure(p_ours) == jax.tree.structure(p_flax)
    for a, b in zip(jax.tree.leaves(p_ours), jax.tree.leaves(p_flax), strict=True):
        np.testing.assert_array_equal(a, b)
    loss = lambda net: lambda p, x: jnp.sum(jnp.sin(net.apply(p, x)))  # noqa: E731
    np.testing.assert_array_equal(ours.apply(p_ours, x), flax_dense.apply(p_flax, x))
    for a, b in zip(jax.tree.leaves(jax.grad(loss(ours), (0, 1))(p_ours, x)),
                    jax.tree.leaves(jax.grad(loss(flax_dense), (0, 1))(p_flax, x)), strict=True):
        np.testing.assert_array_equal(a, b)


def test_bfloat16_dense_against_hand_computation():
    """Forward and both backward products: bf16-rounded operands, float32 (here: exact)
    accumulation; the bias and the bias gradient untouched by rounding."""
    x, w, b, g = _operands()
    y, vjp = jax.vjp(lambda x, w, b: precision.dense(x, w, b, "bfloat16"), x, w, b)
    d_x, d_w, d_b = vjp(g)
    assert {a.dtype for a in (y, d_x, d_w, d_b)} == {np.dtype(np.float32)}
    np.testing.assert_allclose(y, _rounded(x) @ _rounded(w) + np.asarray(b), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(d_x, _rounded(g) @ _rounded(w).T, rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(d_w, _rounded(x).T @ _rounded(g), rtol=1e-5, atol=1e-5)
    np.testing.assert_allclose(d_b, np.asarray(g).sum(0), rtol=1e-6, atol=1e-6)
    # and it is not the float32 product: the rounding is really there
    assert np.max(np.abs(np.asarray(y) - (np.asarray(x) @ np.asarray(w) + b))) > 1e-3


def test_dense_refuses_an_unknown_precision():
    x, w, b, _ = _operands()
    with pytest.raises(ValueError, match="precision=float16 is not one of: float32, bfloat16"):
        precision.dense(x, w, b, "float16")


def test_config_precision_values():
    assert resolve(Config(precision="bfloat16")).precision == "bfloat16"
    assert Config().precision == "float32"  # the paper's protocol stays the default
    with pytest.raises(ConfigError, match="precision=half is not one of: float32, bfloat16"):
        resolve(Config(precision="half"))


# Stated tolerance of one bf16 step against float32 at Table 2 sizes (2x256): bf16 keeps 8
# mantissa bits, so each rounded operand is off by up to 2^-9 relative; summed over 256-wide
# products the errors mostly cancel. Losses within 1%, each gradient leaf within 5% of its
# float32 norm and pointing the same way (cosine > 0.99).
LOSS_RTOL, GRAD_RTOL, GRAD_COSINE = 1e-2, 5e-2, 0.99


@functools.partial(jax.jit, static_argnums=0)  # as the trainer runs it: one program, not op by op
def _grads_and_losses(prec):
    cfg = Config(precision=prec, algo="sac")
    batch = random_batch(jax.random.PRNGKey(0), batch=256, obs_dim=27, act_dim=8)
    state = learner.init(cfg, 27, 8, jax.random.PRNGKey(1))
    nets = learner.networks(state.spec)
    target = batch.reward + 0.99 * jax.random.normal(jax.random.PRNGKey(2), batch.reward.shape)
    alpha = jnp.full_like(batch.reward, 0.2)
    (c_loss, _), c_grads = jax.value_and_grad(losses.critic_loss, has_aux=True)(
        state.critic.params, nets.critic, batch, target)
    (a_loss, _), a_grads = jax.value_and_grad(losses.actor_loss, has_aux=True)(
        state.actor.params, nets.actor, nets.critic, state.critic.params, batch.obs, alpha,
        jax.random.PRNGKey(3))
    _, metrics = learner.update(state, batch)
    return (c_loss, a_loss, metrics["critic_loss"], metrics["actor_loss"]), (c_grads, a_grads)


def test_bfloat16_update_matches_float32_within_tolerance():
    f32_losses, f32_grads = _grads_and_losses("float32")
    bf16_losses, bf16_grads = _grads_and_losses("bfloat16")
    np.testing.assert_allclose(bf16_losses, f32_losses, rtol=LOSS_RTOL)
    for a, b in zip(jax.tree.leaves(bf16_grads), jax.tree.leaves(f32_grads), strict=True):
        a, b = np.ravel(a), np.ravel(b)
        assert np.linalg.norm(a - b) <= GRAD_RTOL * np.linalg.norm(b)
        assert a @ b / (np.linalg.norm(a) * np.linalg.norm(b)) > GRAD_COSINE
    # bf16 really ran: the numbers are close, not equal
    assert not np.array_equal(bf16_losses[0], f32_losses[0])


def test_bfloat16_networks_keep_float32_parameters():
    """The precision changes the matmuls only: same parameter tree, float32 leaves."""
    obs, act = jnp.zeros((2, 5)), jnp.zeros((2, 3))
    for net, args in ((Actor((8,), 3, "bfloat16"), (obs,)),
                      (TwinCritic((8,), "bfloat16"), (obs, act))):
        params = net.init(jax.random.PRNGKey(0), *args)
        assert {leaf.dtype for leaf in jax.tree.leaves(params)} == {np.dtype(np.float32)}
        assert {o.dtype for o in jax.tree.leaves(net.apply(params, *args))} == {np.dtype(np.float32)}


def test_bfloat16_dense_under_vmap_and_with_leading_axes():
    """As the loop uses it: vmapped over seeds (own parameters each), and on inputs with
    leading axes (evaluation batches); values and gradients equal the item-by-item ones."""
    x, w, b, _ = _operands()
    xs, ws, bs = jnp.stack([x, 2 * x]), jnp.stack([w, -w]), jnp.stack([b, b + 1])
    loss = lambda x, w, b: jnp.sum(jnp.sin(precision.dense(x, w, b, "bfloat16")))  # noqa: E731
    batched = jax.vmap(jax.value_and_grad(loss, (0, 1, 2)))(xs, ws, bs)
    for i in range(2):
        single = jax.value_and_grad(loss, (0, 1, 2))(xs[i], ws[i], bs[i])
        for a, s in zip(jax.tree.leaves(batched), jax.tree.leaves(single), strict=True):
            np.testing.assert_allclose(a[i], s, rtol=1e-5, atol=1e-5)
    x3 = x.reshape(3, 4, K)
    np.testing.assert_array_equal(precision.dense(x3, w, b, "bfloat16"),
                                  precision.dense(x, w, b, "bfloat16").reshape(3, 4, N))
    g3 = jax.grad(loss, (0, 1))(x3, w, b)
    g2 = jax.grad(loss, (0, 1))(x, w, b)
    np.testing.assert_allclose(g3[0].reshape(M, K), g2[0], rtol=1e-6, atol=1e-6)
    np.testing.assert_allclose(g3[1], g2[1], rtol=1e-6, atol=1e-6)


# /proc/cpuinfo's fields of the CPU kinds this project has run on
KINDS = {
    "AMD EPYC (family 25 model 1, avx2)": {"model name": "AMD EPYC", "cpu family": "25",
                                           "model": "1", "flags": "fpu avx avx2"},
    "AMD EPYC (family 26 model 2, avx512_bf16)": {"model name": "AMD EPYC", "cpu family": "26",
                                                  "model": "2", "flags": "avx2 avx512f avx512_bf16"},
    "Intel Xeon (family 6 model 143, amx_bf16)": {"model name": "Intel Xeon", "cpu family": "6",
                                                  "model": "143",
                                                  "flags": "avx2 avx512_bf16 amx_bf16 amx_tile"},
}


@pytest.mark.parametrize("kind", sorted(KINDS))
def test_each_cpu_kind_has_its_own_probe_cache_entry(kind, tmp_path, monkeypatch):
    assert precision_probe.cpu_kind(KINDS[kind]) == kind
    monkeypatch.setenv("CATSAC_JAX_PROBE_CACHE", str(tmp_path / "probe.json"))
    shapes = precision_probe.Shapes.of_run(256, (256, 256), 17, 6)
    calls = []
    timer = lambda s: calls.append(s) or 0.62
    assert precision_probe.bf16_speed(shapes, kind, timer) == 0.62
    assert precision_probe.bf16_speed(shapes, kind, timer) == 0.62  # read back, not timed again
    assert calls == [shapes]
    other = precision_probe.Shapes.of_run(256, (64, 64), 17, 6)
    assert precision_probe.bf16_speed(other, kind, lambda s: 1.3) == 1.3  # other shapes: probed
    assert precision_probe.bf16_speed(shapes, "another CPU", lambda s: 1.4) == 1.4


def test_the_notice_says_only_what_the_probe_saw():
    """No claim of a slowdown the probe did not measure: a bf16 that ran as fast or faster
    (or within the probe's noise) gets no line."""
    for ratio in (0.95, 1.0, 1.31, 3.0):
        assert precision_probe.notice(ratio) is None
    line = precision_probe.notice(0.62)
    assert line.startswith("note: precision=bfloat16 ran this run's matmuls at 0.62x float32's "
                           "speed on this CPU") and "\n" not in line


def test_auto_keeps_float32_until_bf16_is_shown_to_learn_as_well():
    for ratio in (0.62, 1.31, None):
        chosen, line = precision_probe.auto(ratio)  # the shipped setting: not settled
        assert chosen == "float32" and line.startswith("precision=auto: float32 (") and "\n" not in line
        assert "not settled" in line
    assert "bfloat16 probed at 1.31x float32's speed here" in precision_probe.auto(1.31)[1]
    assert precision_probe.auto(1.31, learns_as_well=True) == (
        "bfloat16", "precision=auto: bfloat16 (bfloat16 probed at 1.31x float32's speed here)")
    assert precision_probe.auto(1.1, learns_as_well=True)[0] == "float32"  # not clearly faster
    assert precision_probe.auto(None, learns_as_well=True)[0] == "float32"
    assert precision_probe.auto(1.5, learns_as_well=False)[1].endswith(
        "it learned worse than float32: docs/usage.md)")
    assert resolve(Config(precision="auto")).precision == "auto"  # the run picks, not resolve
    with pytest.raises(ConfigError, match="precision=half is not one of: float32, bfloat16, auto"):
        resolve(Config(precision="half"))


def test_an_unwritable_probe_cache_costs_only_the_next_probe(tmp_path, monkeypatch):
    blocked = tmp_path / "file"
    blocked.write_text("not a directory")
    monkeypatch.setenv("CATSAC_JAX_PROBE_CACHE", str(blocked / "probe.json"))
    shapes = precision_probe.Shapes.of_run(32, (16, 16), 2, 1)
    assert precision_probe.bf16_speed(shapes, "cpu", lambda s: 0.8) == 0.8
    assert precision_probe.bf16_speed(shapes, "cpu", lambda s: 0.9) == 0.9


def test_the_probe_times_both_precisions_of_the_shapes():
    ratio = precision_probe._timed(precision_probe.Shapes.of_run(32, (16, 16), 3, 2))
    assert np.isfinite(ratio) and 0.05 < ratio < 20


def test_cpu_info_reads_the_first_processor(tmp_path):
    path = tmp_path / "cpuinfo"
    path.write_text("processor\t: 0\nmodel name\t: AMD EPYC\nflags\t\t: fpu avx2\n\n"
                    "processor\t: 1\nflags\t\t: fpu avx2 amx_bf16\n")
    info = resources.cpu_info(str(path))
    assert info["model name"] == "AMD EPYC" and info["flags"].split() == ["fpu", "avx2"]
    assert resources.cpu_info(str(tmp_path / "none")) == {}


@pytest.mark.slow
@pytest.mark.parametrize("measured, says", [(0.62, True), (1.31, False)])
def test_a_bf16_run_says_a_measured_slowdown_once_and_trains(tmp_path, monkeypatch, capsys,
                                                            measured, says):
    monkeypatch.setattr(precision_probe, "bf16_speed", lambda shapes, kind, timer=None: measured)
    cfg = tiny_config(precision="bfloat16", total_steps=200, run_dir=str(tmp_path / "run"), **TINY)
    result = train.run(cfg, progress=True)
    out = capsys.readouterr().out
    assert out.count("note: precision=bfloat16 ran") == (1 if says else 0)
    assert result.step == 200


@pytest.mark.slow
def test_an_auto_run_records_its_choice_and_trains_bitwise_as_that_precision(tmp_path, monkeypatch,
                                                                             capsys):
    """A resume reads the choice from config.yaml (never "auto"), so it cannot flip mid-run."""
    from catsac_jax import rundir

    monkeypatch.setattr(precision_probe, "bf16_speed", lambda shapes, kind, timer=None: 1.4)
    runs = {}
    for asked in ("auto", "float32"):
        cfg = tiny_config(precision=asked, total_steps=200, run_dir=str(tmp_path / asked), **TINY)
        runs[asked] = train.run(cfg, progress=True)
    out = capsys.readouterr().out
    assert out.count("precision=auto: float32 (bfloat16 probed at 1.40x float32's speed here; "
                     "whether it learns as well as float32 is not settled: docs/usage.md)") == 1
    assert rundir.run_config(str(tmp_path / "auto")).precision == "float32"
    assert runs["auto"].config.precision == "float32"
    assert metrics(str(tmp_path / "auto")) == metrics(str(tmp_path / "float32"))
