"""optimize_graph: exact rewrites of exported adapter and reverter graphs, run in real onnxruntime sessions."""

from collections import Counter

import numpy as np
import onnx
import pytest
import torch

from stamp_deploy.cfa.translator import AdapterReverterPair, ChannelLayerNorm
from stamp_deploy.export.onnx_graph import export_module
from stamp_deploy.export.optimize import optimize_graph
from stamp_deploy.pack.io import FP32_ATOL
from stamp_deploy.runtime.sessions import new_session
from stamp_deploy.spec import FeatureSpec

pytest.importorskip("onnxscript")

LOCAL = FeatureSpec.square(16, 16, 51.2)
PROTOCOL = FeatureSpec.square(8, 32, 51.2)


def _trained_like(pair: AdapterReverterPair) -> AdapterReverterPair:
    """Every parameter random (layer scale, norm affine and biases included), so that every block matters for parity."""
    torch.manual_seed(0)
    with torch.no_grad():
        for p in pair.parameters():
            p.copy_(torch.randn_like(p) * 0.3)
        for m in pair.modules():
            if isinstance(m, ChannelLayerNorm):
                m.weight.add_(1.0)
    return pair.eval()


@pytest.fixture(scope="module")
def pair():
    """hidden 8: the adapter's input conv (16 -> 8 channels) then runs before its 2x upsampling."""
    return _trained_like(AdapterReverterPair(LOCAL, PROTOCOL, hidden=8, blocks=2))


def _graphs(module, spec):
    g = export_module(module, torch.randn(2, *spec.shape), "in", "out")
    return g, optimize_graph(g)


def _check_equal_to_torch(module, spec, graph):
    sess = new_session(graph.SerializeToString())
    rng = np.random.default_rng(0)
    for batch, std in ((1, 1.0), (3, 5.0)):
        x = (rng.standard_normal((batch, *spec.shape)) * std).astype(np.float32)
        with torch.no_grad():
            expected = module(torch.from_numpy(x)).numpy()
        (got,) = sess.run(None, {"in": x})
        assert got.shape == expected.shape
        assert float(np.abs(got - expected).max()) <= FP32_ATOL


def _ops(graph) -> Counter:
    return Counter(n.op_type for n in graph.graph.node)


def test_adapter_conv_moves_before_the_upsampling_and_stays_exact(pair):
    before, after = _graphs(pair.adapter, LOCAL)
    ops, new = _ops(before), _ops(after)
    assert ops["Shape"] == ops["Concat"] == 1 and new["Shape"] == new["Concat"] == 0  # static resize sizes
    assert [n.op_type for n in after.graph.node][:3] == ["Conv", "Resize", "MaxPool"]
    assert [n.op_type for n in before.graph.node if n.op_type in ("Conv", "Resize")][:2] == ["Resize", "Conv"]
    assert new["Conv"] == ops["Conv"] and new["MaxPool"] == 1 and new["Add"] == ops["Add"]
    resize = next(n for n in after.graph.node if n.op_type == "Resize")
    assert [a.ints for a in resize.attribute if a.name == "axes"] == [[2, 3]]
    _check_equal_to_torch(pair.adapter, LOCAL, after)


def test_reverter_keeps_its_order_and_gets_static_sizes(pair):
    """Downsampling then a 1x1 conv: moving the conv would run it on the larger grid, so only the sizes change."""
    before, after = _graphs(pair.reverter, PROTOCOL)
    assert [n.op_type for n in after.graph.node][:2] == ["Resize", "Conv"]
    assert _ops(after) == _ops(before) - Counter({"Shape": 1, "Concat": 1})
    _check_equal_to_torch(pair.reverter, PROTOCOL, after)


def test_a_conv_that_widens_the_channels_stays_after_the_resize():
    """The default hidden width (64) is more than the 16 input channels: the conv is cheaper after the resize."""
    wide = _trained_like(AdapterReverterPair(LOCAL, PROTOCOL, hidden=64, blocks=1))
    before, after = _graphs(wide.adapter, LOCAL)
    assert [n.op_type for n in after.graph.node][:2] == ["Resize", "Conv"] and _ops(after)["MaxPool"] == 0
    _check_equal_to_torch(wide.adapter, LOCAL, after)


def test_graph_without_resize_is_unchanged_and_input_untouched():
    local, protocol = FeatureSpec.square(16, 16, 51.2), FeatureSpec.square(8, 16, 51.2)
    same_grid = _trained_like(AdapterReverterPair(local, protocol, hidden=8, blocks=1))
    before, after = _graphs(same_grid.adapter, same_grid.local)
    copy = before.SerializeToString()
    assert optimize_graph(before).graph.SerializeToString() == before.graph.SerializeToString()
    assert before.SerializeToString() == copy
    assert [n.op_type for n in after.graph.node] == [n.op_type for n in before.graph.node]


def test_idempotent_and_refuses_what_is_not_a_model(pair):
    _, once = _graphs(pair.adapter, LOCAL)
    twice = optimize_graph(once)
    assert [n.op_type for n in twice.graph.node] == [n.op_type for n in once.graph.node]
    with pytest.raises(TypeError, match="onnx.ModelProto"):
        optimize_graph(once.SerializeToString())
    onnx.checker.check_model(twice, full_check=True)
