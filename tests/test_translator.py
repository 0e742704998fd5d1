import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from stamp_deploy.cfa import AdapterReverterPair, AttentionBlock, ChannelLayerNorm, ConvNeXtBlock, FeatureTranslator
from stamp_deploy.spec import FeatureSpec, FeatureSpecError

KINDS = ("convnext", "conv1x1", "attention")
LOCAL = FeatureSpec.square(256, 64, 51.2)
PROTOCOL = FeatureSpec.square(64, 128, 51.2)


@pytest.fixture(autouse=True)
def _one_thread():
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    torch.manual_seed(0)
    yield
    torch.set_num_threads(n)


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.parametrize(
    "local,protocol",
    [(LOCAL, PROTOCOL), (FeatureSpec.square(128, 32, 51.2), FeatureSpec.square(64, 64, 51.2))],
    ids=["256x64-64x128", "128x32-64x64"],
)
def test_pair_shapes(kind, local, protocol):
    pair = AdapterReverterPair(local, protocol, hidden=16, blocks=1, kind=kind)
    x = torch.randn(2, *local.shape)
    with torch.no_grad():
        p = pair.adapter(x)
        assert p.shape == (2, *protocol.shape)
        assert pair.reverter(p).shape == (2, *local.shape)


def test_paper_shapes_parameter_budget():
    pair = AdapterReverterPair(LOCAL, PROTOCOL, hidden=64, blocks=3, kind="convnext")
    counts = pair.num_parameters()
    print(f"\nSTAMP pair 256x64x64 <-> 64x128x128, hidden 64, 3 ConvNeXt blocks: {counts}")
    assert counts["total"] == counts["adapter"] + counts["reverter"] == sum(p.numel() for p in pair.parameters())
    assert 235_000 <= counts["total"] <= 265_000
    assert counts["total"] * 4 <= 1 << 20  # fp32 bytes, <= 1 MiB
    # nothing that does not run: every parameter gets a gradient from one pass
    for t in (pair.adapter, pair.reverter):
        t.zero_grad()
        t(torch.randn(1, *t.src.shape)).square().mean().backward()
        assert all(p.grad is not None for p in t.parameters())


def test_conv1x1_is_single_conv_and_records_no_hidden():
    t = FeatureTranslator(LOCAL, PROTOCOL, hidden=64, blocks=3, kind="conv1x1")
    assert len(t.body) == 1 and isinstance(t.body[0], torch.nn.Conv2d)
    assert (t.hidden, t.blocks) == (None, 0)
    assert t.num_parameters() == 256 * 64 + 64


def test_channel_layernorm_matches_nn_layernorm():
    norm = ChannelLayerNorm(8)
    with torch.no_grad():
        norm.weight.normal_()
        norm.bias.normal_()
    ref = torch.nn.LayerNorm(8, eps=norm.eps)
    ref.load_state_dict(norm.state_dict())
    x = torch.randn(2, 8, 5, 6) * 3 + 1
    expected = ref(x.permute(0, 2, 3, 1)).permute(0, 3, 1, 2)
    torch.testing.assert_close(norm(x), expected, atol=1e-5, rtol=1e-5)


def test_fresh_convnext_blocks_are_near_identity():
    src, dst = FeatureSpec.square(32, 16, 51.2), FeatureSpec.square(16, 32, 51.2)
    t = FeatureTranslator(src, dst, hidden=32, blocks=3, kind="convnext")
    x = torch.randn(2, *src.shape)
    with torch.no_grad():
        h = t.body[0](F.interpolate(x, size=(32, 32), mode="bilinear", align_corners=False))
        for block in t.body[1:-1]:
            assert isinstance(block, ConvNeXtBlock)
            assert torch.allclose(block.gamma, torch.full_like(block.gamma, 1e-6))
            out = block(h)
            assert ((out - h).norm() / h.norm()).item() < 1e-4
            h = out
        linear = t.body[-1](t.body[0](F.interpolate(x, size=(32, 32), mode="bilinear", align_corners=False)))
        y = t(x)
    assert ((y - linear).norm() / linear.norm()).item() < 1e-4


@pytest.mark.parametrize("kind", KINDS)
def test_gradients_reach_all_parameters(kind):
    src, dst = FeatureSpec.square(24, 12, 51.2), FeatureSpec.square(16, 20, 51.2)  # 20 is no multiple of 8
    t = FeatureTranslator(src, dst, hidden=16, blocks=2, kind=kind)
    t(torch.randn(2, *src.shape)).square().mean().backward()
    for name, p in t.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all(), name
        assert p.grad.abs().sum() > 0, name


def _naive_window_attention(block: AttentionBlock, x: torch.Tensor) -> torch.Tensor:
    """Reference: loop over windows, attend among the real (unpadded) cells only."""
    n, c, h, w = x.shape
    ws, heads, hd = block.window, block.heads, block.head_dim
    y = block.norm1(x)
    qkv = block.qkv(y)
    out = torch.zeros_like(x)
    for r0 in range(0, h, ws):
        for c0 in range(0, w, ws):
            win = qkv[:, :, r0 : r0 + ws, c0 : c0 + ws]
            wh, ww = win.shape[2:]
            tok = win.reshape(n, 3, heads, hd, wh * ww).permute(1, 0, 2, 4, 3)  # (3, N, heads, T, hd)
            a = torch.softmax(tok[0] @ tok[1].transpose(-1, -2) * block.scale, dim=-1)
            o = (a @ tok[2]).permute(0, 1, 3, 2).reshape(n, c, wh, ww)
            out[:, :, r0 : r0 + ws, c0 : c0 + ws] = o
    x = x + block.proj(out)
    return x + block.mlp(block.norm2(x))


@pytest.mark.parametrize("hw", [(16, 16), (13, 10)])
def test_attention_block_matches_naive_windows(hw):
    block = AttentionBlock(16, heads=4, window=8)
    x = torch.randn(2, 16, *hw)
    with torch.no_grad():
        torch.testing.assert_close(block(x), _naive_window_attention(block, x), atol=1e-5, rtol=1e-5)


def test_wrong_input_shape_is_a_clear_value_error():
    t = FeatureTranslator(LOCAL, PROTOCOL, hidden=8, blocks=1)
    with pytest.raises(ValueError, match=r"expected input \(N, 256, 64, 64\).*got \(1, 64, 64, 64\)"):
        t(torch.zeros(1, 64, 64, 64))
    with pytest.raises(ValueError, match="got \\(256, 64, 64\\)"):
        t(torch.zeros(256, 64, 64))


def test_non_overlapping_extents_rejected_at_construction():
    far = FeatureSpec(64, 128, 128, 100.0, 100.0, 200.0, 200.0)
    with pytest.raises(FeatureSpecError, match="do not overlap"):
        FeatureTranslator(LOCAL, far)
    with pytest.raises(FeatureSpecError):
        AdapterReverterPair(LOCAL, FeatureSpec.square(64, 128, 80.0))
    with pytest.raises(ValueError, match="kind"):
        FeatureTranslator(LOCAL, PROTOCOL, kind="mlp")


@pytest.mark.parametrize("kind", KINDS)
def test_config_round_trip(kind):
    pair = AdapterReverterPair(
        FeatureSpec.square(32, 16, 51.2), FeatureSpec.square(16, 32, 51.2), hidden=16, blocks=2, kind=kind
    )
    text = json.dumps(pair.config())
    again = AdapterReverterPair.from_config(json.loads(text))
    assert again.config() == pair.config()
    assert again.load_state_dict(pair.state_dict(), strict=True)  # strict load: same keys and shapes
    t = FeatureTranslator.from_config(json.loads(json.dumps(pair.reverter.config())))
    t.load_state_dict(pair.reverter.state_dict(), strict=True)
    x = torch.randn(1, *pair.local.shape)
    with torch.no_grad():
        torch.testing.assert_close(again.adapter(x), pair.adapter(x))
    with pytest.raises(ValueError, match="unknown field"):
        AdapterReverterPair.from_config({**pair.config(), "extra": 1})


@pytest.mark.parametrize("kind", KINDS)
def test_onnx_export_matches_torch(kind, tmp_path):
    from stamp_deploy.runtime.sessions import new_session

    pytest.importorskip("onnxscript")
    src, dst = FeatureSpec.square(32, 16, 51.2), FeatureSpec.square(16, 32, 51.2)
    t = FeatureTranslator(src, dst, hidden=16, blocks=1, kind=kind).eval()
    for m in t.modules():  # move layer scale off 1e-6 so the blocks matter for parity
        if isinstance(m, ConvNeXtBlock):
            torch.nn.init.constant_(m.gamma, 0.5)
    x = torch.randn(2, *src.shape)
    path = tmp_path / f"{kind}.onnx"
    torch.onnx.export(t, (x,), str(path), dynamo=True, external_data=False, opset_version=20)
    assert not (tmp_path / f"{kind}.onnx.data").exists()
    sess = new_session(path)
    (got,) = sess.run(None, {sess.get_inputs()[0].name: x.numpy()})
    with torch.no_grad():
        expected = t(x).numpy()
    np.testing.assert_allclose(got, expected, atol=1e-4, rtol=0)
