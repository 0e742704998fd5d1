"""torch module -> one self-contained, slim ONNX graph; and its fp16-weight twin.

``torch.onnx.export(dynamo=True)`` with a pinned opset, weights embedded
(``external_data=False``) and a dynamic batch axis exported from a batch-2
example (a batch-1 example would specialise the axis to 1). The exporter's
provenance annotations (stack traces, graph signature, node names, default
attributes) are removed: they are not needed to run the model and would
cost ~1 % of a pack's size.

:func:`with_warp` composes a reverter graph (of any precision) with the warp
into the receiver's frame, as ONNX operators: the pack's ``reverter_warp``.
"""

from __future__ import annotations

import contextlib
import inspect
import io
import logging
import warnings
from typing import Sequence

import onnx
import torch
from onnx import helper, numpy_helper

__all__ = ["OPSET", "export_module", "fp16_weights", "count_parameters", "with_warp"]

OPSET = 20
_CONV_DEFAULTS = {"auto_pad": b"NOTSET", "group": 1}


def _slim(model: onnx.ModelProto) -> onnx.ModelProto:
    del model.metadata_props[:]
    model.doc_string = ""
    g = model.graph
    del g.metadata_props[:]
    del g.value_info[:]
    for vi in list(g.input) + list(g.output):
        del vi.metadata_props[:]
        vi.doc_string = ""
    for t in g.initializer:
        del t.metadata_props[:]
        t.doc_string = ""
    for n in g.node:
        del n.metadata_props[:]
        n.doc_string = ""
        n.name = ""
        if n.op_type != "Conv":
            continue
        keep = []
        for a in n.attribute:
            v = helper.get_attribute_value(a)
            if (
                (a.name in _CONV_DEFAULTS and v == _CONV_DEFAULTS[a.name])
                or (a.name in ("strides", "dilations") and all(x == 1 for x in v))
                or (a.name == "pads" and not any(v))
            ):
                continue
            keep.append(a)
        del n.attribute[:]
        n.attribute.extend(keep)
    return model


def export_module(
    module: torch.nn.Module,
    example: torch.Tensor,
    input_name: str,
    output_name: str | Sequence[str],
    dynamic_batch: bool = True,
    axis: str = "batch",
    max_axis: int = 1024,
) -> onnx.ModelProto:
    """Export ``module(x)`` to an in-memory ONNX model at opset :data:`OPSET`.

    ``output_name``: one name, or one per output when ``module`` returns a
    tuple. ``axis`` names the dynamic leading axis (``"agents"`` for a fusion
    layer's stack of agents)."""
    module = module.eval()
    if dynamic_batch and example.shape[0] < 2:
        example = example.expand(2, *example.shape[1:]).contiguous()
    arg = next(iter(inspect.signature(module.forward).parameters))
    dynamic = {arg: {0: torch.export.Dim(axis, min=1, max=max_axis)}} if dynamic_batch else None
    outputs = [output_name] if isinstance(output_name, str) else list(output_name)
    quiet = io.StringIO()
    logging.getLogger("torch.onnx").setLevel(logging.ERROR)
    with warnings.catch_warnings(), contextlib.redirect_stdout(quiet), torch.no_grad():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module,
            (example,),
            input_names=[input_name],
            output_names=outputs,
            dynamic_shapes=dynamic,
            opset_version=OPSET,
            external_data=False,
            dynamo=True,
            verbose=False,
        )
    model = _slim(program.model_proto)
    onnx.checker.check_model(model, full_check=True)
    return model


def count_parameters(model: onnx.ModelProto) -> int:
    """Number of stored weight values (floating-point initializers)."""
    return sum(
        int(numpy_helper.to_array(t).size)
        for t in model.graph.initializer
        if t.data_type in (onnx.TensorProto.FLOAT, onnx.TensorProto.FLOAT16)
    )


def fp16_weights(model: onnx.ModelProto) -> onnx.ModelProto:
    """The same graph with every float32 initializer stored as float16 and cast back to
    float32 where it is used: half the bytes, inputs/outputs and compute stay fp32."""
    out = onnx.ModelProto()
    out.CopyFrom(model)
    g = out.graph
    casts, kept = [], []
    for t in g.initializer:
        if t.data_type != onnx.TensorProto.FLOAT or numpy_helper.to_array(t).size < 2:
            kept.append(t)
            continue
        half = numpy_helper.from_array(numpy_helper.to_array(t).astype("float16"), name=f"{t.name}.fp16")
        kept.append(half)
        casts.append(helper.make_node("Cast", [half.name], [t.name], to=onnx.TensorProto.FLOAT))
    del g.initializer[:]
    g.initializer.extend(kept)
    nodes = list(g.node)
    del g.node[:]
    g.node.extend(casts + nodes)
    onnx.checker.check_model(out, full_check=True)
    return out


def with_warp(reverter: onnx.ModelProto, theta: str = "theta") -> onnx.ModelProto:
    """The reverter followed by the warp of its output into the receiver's frame, one graph.

    A second input ``theta`` (batch, 2, 3), float32, is added: per map, the
    affine map of normalised receiver-grid coordinates to normalised
    sender-grid coordinates. ``AffineGrid`` turns it into a sampling grid over
    the output's own (H, W) and ``GridSample`` samples the reverted map there:
    bilinear, zero padding, ``align_corners=0``, as ``F.affine_grid`` +
    ``F.grid_sample`` in :mod:`stamp_deploy.geometry.warp`. Input and output
    names are kept; the reverter's nodes and weights are unchanged."""
    out = onnx.ModelProto()
    out.CopyFrom(reverter)
    g = out.graph
    (result,) = g.output
    reverted = f"{result.name}.reverted"
    for node in g.node:
        node.output[:] = [reverted if o == result.name else o for o in node.output]
    batch = g.input[0].type.tensor_type.shape.dim[0]
    g.input.append(
        helper.make_tensor_value_info(theta, onnx.TensorProto.FLOAT, [batch.dim_param or batch.dim_value, 2, 3])
    )
    size, grid = f"{result.name}.size", f"{result.name}.grid"
    g.node.extend(
        [
            helper.make_node("Shape", [reverted], [size]),
            helper.make_node("AffineGrid", [theta, size], [grid], align_corners=0),
            helper.make_node(
                "GridSample", [reverted, grid], [result.name], align_corners=0, mode="linear", padding_mode="zeros"
            ),
        ]
    )
    onnx.checker.check_model(out, full_check=True)
    return out
