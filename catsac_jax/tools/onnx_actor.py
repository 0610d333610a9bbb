"""The deterministic actor (tanh of the Gaussian mean) as an ONNX graph, built with the `onnx`
package's helpers (the `onnx` extra: `pip install "catsac_jax[onnx]"`).

The actor is a plain MLP, so the graph is one MatMul + Add (+ Relu) per layer, a Slice that keeps
the mean half of the last layer and a Tanh: input `obs` [batch, obs_dim] float32, output
`action` [batch, act_dim] float32, batch size free. A bfloat16-trained actor keeps the trainer's
rounding: each layer's input passes through a Cast to bfloat16 and back, and its kernel is
stored already rounded, so the products and their float32 sums are the trainer's (the sums'
order is the runtime's). The export's record (env, sizes, seed, step, commit, ...) goes into the
model's metadata as strings.
"""

from __future__ import annotations

import json

import numpy as np

OPSET = 17  # every op used here is unchanged since; onnxruntime 1.14 and newer run it
IR_VERSION = 8  # the oldest IR with opset 17, so older runtimes read the file too


def require_onnx():
    """The onnx module, or an ImportError that says how to install it."""
    try:
        import onnx
    except ImportError:
        raise ImportError('format=onnx needs the onnx package: pip install "catsac_jax[onnx]" '
                          '(or pip install onnx)') from None
    return onnx


def _bf16_rounded(array: np.ndarray) -> np.ndarray:
    import ml_dtypes  # jax's own dependency

    return np.asarray(array, np.float32).astype(ml_dtypes.bfloat16).astype(np.float32)


def model(params, info: dict):
    """The onnx ModelProto of the actor `params` (flax's tree) with `info` (what
    `policy.export` records) as its metadata."""
    onnx = require_onnx()
    from onnx import TensorProto, helper, numpy_helper

    layers = params["params"]["MLP_0"]
    count = len(layers)
    bf16 = info["precision"] == "bfloat16"
    nodes, initializers, x = [], [], "obs"
    for i in range(count):
        dense = layers[f"Dense_{i}"]
        kernel = np.asarray(dense["kernel"], np.float32)
        if bf16:
            kernel = _bf16_rounded(kernel)
            nodes += [helper.make_node("Cast", [x], [f"l{i}_in_bf16"], to=TensorProto.BFLOAT16),
                      helper.make_node("Cast", [f"l{i}_in_bf16"], [f"l{i}_in"], to=TensorProto.FLOAT)]
            x = f"l{i}_in"
        initializers += [numpy_helper.from_array(kernel, f"l{i}_kernel"),
                         numpy_helper.from_array(np.asarray(dense["bias"], np.float32), f"l{i}_bias")]
        nodes += [helper.make_node("MatMul", [x, f"l{i}_kernel"], [f"l{i}_product"]),
                  helper.make_node("Add", [f"l{i}_product", f"l{i}_bias"], [f"l{i}_out"])]
        x = f"l{i}_out"
        if i < count - 1:
            nodes.append(helper.make_node("Relu", [x], [f"l{i}_relu"]))
            x = f"l{i}_relu"
    act_dim, obs_dim = info["act_dim"], info["obs_dim"]
    # The last layer's first act_dim columns are the mean (the rest the log-std, unused).
    for name, value in (("mean_start", 0), ("mean_end", act_dim), ("mean_axis", 1)):
        initializers.append(numpy_helper.from_array(np.array([value], np.int64), name))
    nodes += [helper.make_node("Slice", [x, "mean_start", "mean_end", "mean_axis"], ["mean"]),
              helper.make_node("Tanh", ["mean"], ["action"])]
    graph = helper.make_graph(
        nodes, "catsac_jax_actor",
        [helper.make_tensor_value_info("obs", TensorProto.FLOAT, ["batch", obs_dim])],
        [helper.make_tensor_value_info("action", TensorProto.FLOAT, ["batch", act_dim])], initializers)
    proto = helper.make_model(graph, opset_imports=[helper.make_opsetid("", OPSET)],
                              producer_name="catsac_jax", ir_version=IR_VERSION)
    helper.set_model_props(proto, {key: value if isinstance(value, str) else json.dumps(value)
                                   for key, value in info.items()})
    onnx.checker.check_model(proto, full_check=True)
    return proto


def serialized(params, info: dict) -> bytes:
    return model(params, info).SerializeToString()
