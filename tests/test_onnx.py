"""The deterministic actor as an ONNX graph (catsac_jax.tools.onnx_actor) against the jax actor,
at the paper's Table 2 sizes, run by onnxruntime. (tests/test_policy.py exports trained runs.)"""

import jax
import numpy as np
import onnx
import onnxruntime
import pytest

from catsac_jax import policy
from catsac_jax.algo.networks import Actor
from catsac_jax.tools import onnx_actor

OBS_DIM, ACT_DIM, HIDDEN = 17, 6, (256, 256)  # Walker2d's sizes, Table 2's widths


def _actor(precision: str, seed: int = 0):
    params = Actor(HIDDEN, ACT_DIM, precision).init(jax.random.PRNGKey(seed),
                                                    np.zeros((1, OBS_DIM), np.float32))
    return jax.tree.map(np.asarray, params)


def _both(precision: str, seed: int = 0, batch: int = 4096):
    params = _actor(precision, seed)
    info = dict(obs_dim=OBS_DIM, act_dim=ACT_DIM, hidden=list(HIDDEN), precision=precision,
                env="gym/Walker2d-v5", seed=seed)
    session = onnxruntime.InferenceSession(onnx_actor.serialized(params, info),
                                           providers=["CPUExecutionProvider"])
    obs = 3 * np.random.default_rng(seed).normal(size=(batch, OBS_DIM)).astype(np.float32)
    ours = np.asarray(policy._act_function(params, HIDDEN, ACT_DIM, precision, True)(obs))
    return session, obs, session.run(None, {"obs": obs})[0], ours


def test_a_float32_actor_acts_as_the_jax_actor_within_1e_6():
    session, obs, theirs, ours = _both("float32")
    assert theirs.shape == (len(obs), ACT_DIM) and theirs.dtype == np.float32
    np.testing.assert_allclose(theirs, ours, rtol=0, atol=1e-6)
    assert np.abs(ours).max() > 0.9  # saturating actions are in the batch, not only near-zero ones
    # the batch size is free: one observation, and an odd batch
    np.testing.assert_allclose(session.run(None, {"obs": obs[:1]})[0], ours[:1], atol=1e-6)
    np.testing.assert_allclose(session.run(None, {"obs": obs[:5]})[0], ours[:5], atol=1e-6)


@pytest.mark.parametrize("seed", [0, 1])
def test_a_bfloat16_actor_keeps_the_trainers_rounding(seed):
    """Each layer's input and kernel rounded to bfloat16, as the trainer does: all but a few
    entries agree within 1e-6; where the runtime's summation order moves a sum across a
    bfloat16 rounding boundary the next layer's input differs by one bfloat16 step (measured:
    at most 1.6e-3 on 4096 x 6 actions). Without the rounding, actions differ from the jax
    actor's by the whole bfloat16-float32 gap (median ~1e-3)."""
    _, _, theirs, ours = _both("bfloat16", seed)
    gap = np.abs(theirs - ours)
    assert np.mean(gap > 1e-6) < 0.01 and gap.max() < 1e-2, (np.mean(gap > 1e-6), gap.max())
    as_float32 = np.asarray(policy._act_function(_actor("bfloat16", seed), HIDDEN, ACT_DIM,
                                                 "float32", True)(_both("float32", seed)[1]))
    assert np.median(np.abs(as_float32 - ours)) > 1e-4  # the rounding is what the test sees


def test_the_graph_records_the_export_and_checks_clean():
    info = dict(obs_dim=OBS_DIM, act_dim=ACT_DIM, hidden=list(HIDDEN), precision="float32",
                env="gym/Walker2d-v5", seed=3, point={"beta": 0.5}, commit="abc")
    proto = onnx.load_from_string(onnx_actor.serialized(_actor("float32"), info))
    onnx.checker.check_model(proto, full_check=True)
    meta = {p.key: p.value for p in proto.metadata_props}
    assert meta["env"] == "gym/Walker2d-v5" and meta["commit"] == "abc"
    assert (meta["obs_dim"], meta["act_dim"], meta["hidden"], meta["point"]) == (
        "17", "6", "[256, 256]", '{"beta": 0.5}')
    dims = lambda value: [d.dim_param or d.dim_value for d in value.type.tensor_type.shape.dim]
    assert [(v.name, dims(v)) for v in proto.graph.input] == [("obs", ["batch", OBS_DIM])]
    assert [(v.name, dims(v)) for v in proto.graph.output] == [("action", ["batch", ACT_DIM])]
    assert proto.opset_import[0].version == onnx_actor.OPSET and proto.ir_version == onnx_actor.IR_VERSION


def test_without_the_onnx_package_the_export_says_how_to_install_it(monkeypatch):
    monkeypatch.setitem(__import__("sys").modules, "onnx", None)  # import onnx then fails
    with pytest.raises(ImportError, match=r'pip install "catsac_jax\[onnx\]"'):
        onnx_actor.serialized(_actor("float32"), dict(obs_dim=OBS_DIM, act_dim=ACT_DIM,
                                                       precision="float32"))
