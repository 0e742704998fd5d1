"""Exact rewrites of an exported adapter or reverter graph, for onnxruntime's CPU kernels.

``optimize_graph`` rewrites the ONNX graph that ``export_module``
(stamp_deploy/export/onnx_graph.py) makes of a ``FeatureTranslator``
(stamp_deploy/cfa/translator.py, docs/design.md, section Adapter and reverter).
It is pure graph surgery with the onnx package: no torch, no onnxruntime. Every
rewrite computes the same function; outputs differ from the unrewritten graph
only by float rounding (the order of sums), far inside the fp32 parity
tolerance. Where a pattern does not match exactly, the graph is left as it is.

1. **Static resize sizes.** The exporter computes ``Resize``'s ``sizes`` at run
   time as ``Concat(Shape(x)[0:2], [H, W])``. That input becomes the constant
   ``[H, W]`` with ``axes=[2, 3]`` (opset 18 and later): the same sizes for every
   batch, so the same output, and shape inference now knows the resized map's
   channels and grid. The ``Shape`` and ``Concat`` nodes go.
2. **1x1 conv before the resize.** A ``linear`` or ``nearest`` resize without
   antialias makes every output value a combination of input values of its
   own channel, with weights that sum to one and are the same for every
   channel; a 1x1 conv mixes channels with the same weights at every location.
   The two commute, bias included (the resize weights sum to one):
   ``Conv(Resize(x)) == Resize(Conv(x))``. Where the resize enlarges the grid
   and the conv has no more output than input channels (one of the two
   strictly), the conv is moved first: it runs on the smaller grid and the
   resize moves fewer channels. In the adapter at the paper's shapes (256x64x64
   to 64x128x128) that removes three quarters of the input conv's
   multiply-adds, a tenth of the graph's, and three quarters of the resize.
3. **Blocked identity after a moved resize.** The resized map now feeds the
   first block's depthwise conv and its residual sum. onnxruntime's NCHWc
   layout pass starts its blocked layout only at convolutions and pools (a sum
   stays blocked only when all its inputs are), so the residual sums of every
   block would fall back to plain NCHW, with a reorder out and back around each. A 1x1 ``MaxPool`` after the resize
   (the maximum of one value: an exact identity) is a pool the layout pass
   converts, so the residual stream stays blocked as in the unrewritten graph.

Apply it to the fp32 graph, before ``fp16_weights`` or ``with_warp``
(stamp_deploy/export/onnx_graph.py): rule 2 needs the conv's weights as
initializers, which the fp16 twin reads through ``Cast`` nodes (there only rule
1 applies). Both functions work on the rewritten graph unchanged. The 1x1
``MaxPool`` is meant for onnxruntime's CPU provider; another runtime runs it as
one cheap copy.

Left out because onnxruntime does it already or it measured no faster:
folding the layer scale ``Mul`` into the second 1x1 conv (onnxruntime's
``ConvMulFusion`` does it when the session is made), folding the LayerNorm's
affine into the first 1x1 conv (no change), and the ``Transpose`` pair around
the LayerNorm (the layout pass already runs it as its own reorders to and from
channels-last, no transpose of its own).
"""

from __future__ import annotations

import onnx
from onnx import helper, numpy_helper

__all__ = ["optimize_graph"]

_COMMUTING_MODES = (b"linear", b"nearest")


def optimize_graph(model: onnx.ModelProto) -> onnx.ModelProto:
    """A rewritten copy of ``model`` (see the module docstring); ``model`` is not changed."""
    if not isinstance(model, onnx.ModelProto):
        raise TypeError(f"optimize_graph expects an onnx.ModelProto, got {type(model).__name__}")
    out = onnx.ModelProto()
    out.CopyFrom(model)
    g = out.graph
    if _opset(out) >= 18:
        _static_resize_sizes(g)
    moved = _conv_before_resize(out)
    _blocked_identity(g, moved)
    _sort(g)
    _prune(g)
    onnx.checker.check_model(out, full_check=True)
    return out


def _opset(model: onnx.ModelProto) -> int:
    return max((o.version for o in model.opset_import if o.domain in ("", "ai.onnx")), default=0)


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: helper.get_attribute_value(a) for a in node.attribute}


def _initializers(g: onnx.GraphProto) -> dict:
    return {t.name: t for t in g.initializer}


def _producers(g: onnx.GraphProto) -> dict:
    return {o: n for n in g.node for o in n.output}


def _consumers(g: onnx.GraphProto) -> dict:
    """Tensor name -> consuming nodes; a graph output counts as a consumer ``None``."""
    users: dict = {}
    for n in g.node:
        for name in n.input:
            users.setdefault(name, []).append(n)
    for o in g.output:
        users.setdefault(o.name, []).append(None)
    return users


def _static_resize_sizes(g: onnx.GraphProto) -> None:
    """``Resize(x, sizes=Concat(Shape(x)[0:2], [H, W]))`` -> ``Resize(x, sizes=[H, W], axes=[2, 3])``."""
    producers, inits = _producers(g), _initializers(g)
    for node in g.node:
        if node.op_type != "Resize" or len(node.input) < 4 or not node.input[3] or "axes" in _attrs(node):
            continue
        concat = producers.get(node.input[3])
        if concat is None or concat.op_type != "Concat" or len(concat.input) != 2 or _attrs(concat).get("axis") != 0:
            continue
        shape, tail = producers.get(concat.input[0]), inits.get(concat.input[1])
        if shape is None or shape.op_type != "Shape" or shape.input[0] != node.input[0] or tail is None:
            continue
        if _attrs(shape).get("start", 0) != 0 or _attrs(shape).get("end") != 2:
            continue
        hw = numpy_helper.to_array(tail)
        if hw.shape != (2,):
            continue
        name = f"{node.output[0]}.sizes_hw"
        g.initializer.append(numpy_helper.from_array(hw.astype("int64"), name))
        node.input[3] = name
        node.attribute.append(helper.make_attribute("axes", [2, 3]))


def _channel_free(node: onnx.NodeProto, inits: dict) -> bool:
    """Whether a Resize scales only the grid and mixes no channels, with static sizes or scales."""
    a = _attrs(node)
    if a.get("mode", b"nearest") not in _COMMUTING_MODES or a.get("antialias", 0) != 0:
        return False
    if a.get("coordinate_transformation_mode", b"half_pixel") == b"tf_crop_and_resize":
        return False
    if len(node.input) >= 4 and node.input[3]:
        return list(a.get("axes", [])) == [2, 3] and node.input[3] in inits
    if len(node.input) >= 3 and node.input[2] in inits and "axes" not in a:
        scales = numpy_helper.to_array(inits[node.input[2]])
        return scales.shape == (4,) and scales[0] == 1 and scales[1] == 1
    return False


def _grid_growth(node: onnx.NodeProto, inits: dict, in_hw: tuple | None) -> float | None:
    """Output cells over input cells of a channel-free Resize (None where unknown)."""
    if len(node.input) >= 4 and node.input[3]:
        if in_hw is None:
            return None
        h, w = (int(v) for v in numpy_helper.to_array(inits[node.input[3]]))
        return (h * w) / (in_hw[0] * in_hw[1])
    scales = numpy_helper.to_array(inits[node.input[2]])
    return float(scales[2] * scales[3])


def _pointwise_conv(node: onnx.NodeProto | None, inits: dict) -> tuple[int, int] | None:
    """(out, in) channels of a plain 1x1 conv with constant weights, else None."""
    if node is None or node.op_type != "Conv" or len(node.input) < 2 or node.input[1] not in inits:
        return None
    a = _attrs(node)
    if a.get("group", 1) != 1 or any(a.get("pads", [0])) or any(s != 1 for s in a.get("strides", [1])):
        return None
    if any(d != 1 for d in a.get("dilations", [1])) or a.get("auto_pad", b"NOTSET") not in (b"NOTSET", b"VALID"):
        return None
    dims = list(inits[node.input[1]].dims)
    if len(dims) != 4 or dims[2:] != [1, 1]:
        return None
    return dims[0], dims[1]


def _spatial_dims(model: onnx.ModelProto) -> dict:
    """Tensor name -> static (H, W) of every 4-D tensor whose grid shape inference knows."""
    inferred = onnx.shape_inference.infer_shapes(model)
    out = {}
    for vi in list(inferred.graph.input) + list(inferred.graph.value_info):
        dims = vi.type.tensor_type.shape.dim
        if len(dims) == 4 and all(d.HasField("dim_value") for d in dims[2:]):
            out[vi.name] = (dims[2].dim_value, dims[3].dim_value)
    return out


def _conv_before_resize(model: onnx.ModelProto) -> list:
    """Move a 1x1 conv that consumes a channel-free Resize in front of it where that is cheaper.

    Returns the names of the moved Resizes' outputs; node order is restored by :func:`_sort`."""
    g = model.graph
    inits, users, grids, moved = _initializers(g), _consumers(g), _spatial_dims(model), []
    for node in list(g.node):
        if node.op_type != "Resize" or not _channel_free(node, inits):
            continue
        after = users.get(node.output[0], [])
        channels = _pointwise_conv(after[0], inits) if len(after) == 1 else None
        growth = _grid_growth(node, inits, grids.get(node.input[0]))
        if channels is None or growth is None:
            continue
        c_out, c_in = channels
        if not (growth >= 1 and c_out <= c_in and (growth > 1 or c_out < c_in)):
            continue
        conv = after[0]
        x, resized, result = node.input[0], node.output[0], conv.output[0]
        conv.input[0], conv.output[0] = x, f"{resized}.before_resize"
        node.input[0], node.output[0] = conv.output[0], result
        moved.append(result)
    return moved


def _blocked_identity(g: onnx.GraphProto, resized_names: list) -> None:
    """A 1x1 MaxPool after each moved Resize whose output feeds a Conv and something else (see the module docstring)."""
    inits, users, producers = _initializers(g), _consumers(g), _producers(g)
    for resized in resized_names:
        node, after = producers[resized], users.get(resized, [])
        conv = next((u for u in after if u is not None and u.op_type == "Conv"), None)
        if len(after) < 2 or None in after or conv is None or conv.input[1] not in inits:
            continue
        if inits[conv.input[1]].dims[1] * _attrs(conv).get("group", 1) % 8:  # the layout pass needs whole blocks of 8
            continue
        node.output[0] = f"{resized}.resized"
        g.node.append(helper.make_node("MaxPool", [node.output[0]], [resized], kernel_shape=[1, 1]))


def _sort(g: onnx.GraphProto) -> None:
    """Put the nodes in an order where every input is made before it is used (ONNX requires one)."""
    ready = {i.name for i in g.input} | {t.name for t in g.initializer} | {""}
    pending, ordered = list(range(len(g.node))), []
    while pending:
        rest = []
        for i in pending:
            if all(name in ready for name in g.node[i].input):
                ordered.append(i)
                ready.update(g.node[i].output)
            else:
                rest.append(i)
        if len(rest) == len(pending):
            n = g.node[rest[0]]
            raise ValueError(
                f"optimize_graph: the rewritten graph has a cycle or a missing input at the {n.op_type} "
                f"node with inputs {list(n.input)}"
            )
        pending = rest
    nodes = [onnx.NodeProto() for _ in ordered]
    for copy, i in zip(nodes, ordered):
        copy.CopyFrom(g.node[i])
    del g.node[:]
    g.node.extend(nodes)


def _prune(g: onnx.GraphProto) -> None:
    """Drop nodes and initializers that no graph output depends on."""
    needed = {o.name for o in g.output}
    kept = []
    for node in reversed(list(g.node)):
        if any(o in needed for o in node.output):
            kept.append(node)
            needed.update(i for i in node.input if i)
    del g.node[:]
    g.node.extend(reversed(kept))
    inits = [t for t in g.initializer if t.name in needed]
    del g.initializer[:]
    g.initializer.extend(inits)
