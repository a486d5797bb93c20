"""lif.ort_graph: the operators of a model before and after onnxruntime's optimisation, as the node opens it."""

import onnx
import pytest
from onnx import TensorProto, helper, numpy_helper

from lif.ort_graph import graph_report, op_counts


def _conv_relu(path):
    import numpy as np

    w = numpy_helper.from_array(np.full((4, 3, 3, 3), 0.1, np.float32), "w")
    nodes = [helper.make_node("Conv", ["x", "w"], ["c"], pads=[1, 1, 1, 1]), helper.make_node("Relu", ["c"], ["y"])]
    g = helper.make_graph(nodes, "g", [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1, 3, 16, 16])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1, 4, 16, 16])], [w])
    onnx.save(helper.make_model(g, opset_imports=[helper.make_opsetid("", 17)]), str(path))
    return path


def test_op_counts_and_the_report_keep_every_conv_whatever_the_cpu_makes_of_it(tmp_path):
    p = _conv_relu(tmp_path / "m.onnx")
    assert op_counts(p) == {"Conv": 1, "Relu": 1}
    r = graph_report(p)
    assert r["conv"] == 1 and r["nodes_before"] == 2
    # NCHWc, FusedConv or plain, the one float conv is still there, and nothing was quantised
    assert r["float_conv"] + r["qlinear_conv"] == 1 and r["quantize"] == r["dequantize"] == 0
    assert "Relu" not in r["ops_after"]  # fused into the conv by every level-ALL optimisation


def test_a_missing_model_is_named(tmp_path):
    with pytest.raises(FileNotFoundError, match=r"nope\.onnx"):
        op_counts(tmp_path / "nope.onnx")
