"""Fusion layers: shapes, the max/attention semantics, zero masking, gradients, registry."""

from __future__ import annotations

import pytest
import torch

from stamp_deploy.models.fusion import (
    FUSIONS,
    AttentionFusion,
    MaxFusion,
    PyramidFusion,
    build_fusion,
    occupancy_loss,
)

C, H, W = 8, 16, 16


def _make(name: str, **kw):
    torch.manual_seed(0)
    return build_fusion(name, C, **kw)


ALL = [
    ("max", {}),
    ("attention", {}),
    ("attention", {"projection": True}),
    ("pyramid", {"level_channels": (8, 16, 16)}),
]


@pytest.mark.parametrize("name,kw", ALL)
def test_output_shape_and_finite(name, kw):
    f = _make(name, **kw)
    x = torch.randn(6, C, H, W)
    y = f(x, torch.tensor([3, 1, 2]))
    assert y.shape == (3, C, H, W)
    assert torch.isfinite(y).all()


def test_registry_and_unknown_name():
    assert set(FUSIONS) == {"max", "attention", "pyramid"}
    assert isinstance(build_fusion("max", C), MaxFusion)
    assert isinstance(build_fusion("attention", C), AttentionFusion)
    assert isinstance(build_fusion("pyramid", C), PyramidFusion)
    with pytest.raises(ValueError, match="unknown fusion"):
        build_fusion("transformer", C)


@pytest.mark.parametrize("bad", [[2, 2], [5, 0], []])
def test_record_len_is_checked(bad):
    with pytest.raises(ValueError):
        MaxFusion()(torch.randn(5, C, H, W), torch.tensor(bad, dtype=torch.long))


def test_max_fusion_hand_example():
    # scene 0: agents 0 (ego) and 1; scene 1: agent 2 alone. C=2, H=1, W=3.
    x = torch.tensor(
        [
            [[[1.0, -2.0, 0.0]], [[-1.0, -3.0, 0.0]]],  # ego of scene 0; location 2 uncovered
            [[[0.5, 0.0, 4.0]], [[2.0, 0.0, -5.0]]],  # neighbour; location 1 uncovered (all-zero)
            [[[-7.0, 0.0, 1.0]], [[0.0, 0.0, 2.0]]],  # scene 1 ego
        ]
    )
    y = MaxFusion()(x, torch.tensor([2, 1]))
    expected = torch.tensor(
        [
            # loc 0: max over both; loc 1: only the ego covers it (negative values kept);
            # loc 2: only the neighbour covers it
            [[[1.0, -2.0, 4.0]], [[2.0, -3.0, -5.0]]],
            [[[-7.0, 0.0, 1.0]], [[0.0, 0.0, 2.0]]],
        ]
    )
    assert torch.equal(y, expected)


def test_single_agent_returns_ego():
    torch.manual_seed(1)
    x = torch.randn(1, C, H, W)
    x[0, :, :3] = 0.0  # an uncovered strip stays zero
    rl = torch.tensor([1])
    assert torch.equal(MaxFusion()(x, rl), x)
    torch.testing.assert_close(AttentionFusion(C)(x, rl), x)
    for f in (_make("attention", projection=True), _make("pyramid", level_channels=(8, 16, 16))):
        y = f(x, rl)
        assert y.shape == (1, C, H, W) and torch.isfinite(y).all()


@pytest.mark.parametrize(
    "name,kw", [("max", {}), ("attention", {}), ("attention", {"projection": True}), ("pyramid", {})]
)
def test_zero_neighbour_does_not_change_the_ego(name, kw):
    f = _make(name, **kw).eval()  # eval: BatchNorm statistics must not depend on the batch
    torch.manual_seed(2)
    ego = torch.randn(1, C, H, W)  # negative values too: a zero must not win a max
    alone = f(ego, torch.tensor([1]))
    with_zero = f(torch.cat([ego, torch.zeros(1, C, H, W), torch.zeros(1, C, H, W)]), torch.tensor([3]))
    torch.testing.assert_close(with_zero, alone)


@pytest.mark.parametrize("name,kw", [("max", {}), ("attention", {})])
def test_partially_covered_neighbour(name, kw):
    """Where the warped neighbour is zero the result is the ego's; elsewhere it contributes."""
    f = _make(name, **kw)
    torch.manual_seed(3)
    ego = torch.randn(1, C, H, W)
    nb = torch.randn(1, C, H, W) * 3
    nb[..., :, : W // 2] = 0.0
    y = f(torch.cat([ego, nb]), torch.tensor([2]))
    alone = f(ego, torch.tensor([1]))
    torch.testing.assert_close(y[..., : W // 2], alone[..., : W // 2])
    assert not torch.allclose(y[..., W // 2 :], alone[..., W // 2 :])


def test_attention_is_a_convex_combination():
    f = AttentionFusion(C)
    torch.manual_seed(4)
    x = torch.randn(3, C, H, W)
    y = f(x, torch.tensor([3]))
    assert torch.all(y <= x.amax(0, keepdim=True) + 1e-5) and torch.all(y >= x.amin(0, keepdim=True) - 1e-5)
    w = f.last_weights
    assert w.shape == (1, 3, H, W)
    torch.testing.assert_close(w.sum(1), torch.ones(1, H, W))


@pytest.mark.parametrize("name,kw", ALL)
def test_gradients_flow(name, kw):
    f = _make(name, **kw)
    torch.manual_seed(5)
    x = torch.randn(5, C, H, W, requires_grad=True)
    f(x, torch.tensor([2, 3])).square().mean().backward()
    assert x.grad is not None and torch.isfinite(x.grad).all()
    assert x.grad[1].abs().sum() > 0 and x.grad[3].abs().sum() > 0  # neighbours get gradient
    for p in f.parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all()


def test_pyramid_occupancy_and_loss():
    f = _make("pyramid", level_channels=(8, 16, 16))
    x = torch.randn(5, C, H, W)
    x[1, :, :, :5] = 0.0
    y = f(x, torch.tensor([2, 3]))
    assert [tuple(o.shape) for o in f.last_occupancy] == [(5, 1, 16, 16), (5, 1, 8, 8), (5, 1, 4, 4)]
    for wts in f.last_weights:  # softmax over agents, masked where uncovered
        assert wts.shape[:2] == (2, 3)
    assert torch.all(f.last_weights[0][0, 1, :, :5] == 0)
    target = torch.zeros(5, H, W, dtype=torch.bool)
    target[:, 4:8, 4:8] = True
    for kind in ("focal", "bce"):
        loss = occupancy_loss(f.last_occupancy, target, valid=f.last_valid, kind=kind)
        assert loss.ndim == 0 and torch.isfinite(loss) and loss > 0
    (y.mean() + occupancy_loss(f.last_occupancy, target)).backward()
    assert f.occupancy[0].weight.grad.abs().sum() > 0
    with pytest.raises(ValueError):
        occupancy_loss(f.last_occupancy, target, kind="dice")


def test_pyramid_needs_divisible_grid():
    with pytest.raises(ValueError, match="divisible"):
        _make("pyramid")(torch.randn(2, C, 18, 18), torch.tensor([2]))


@pytest.mark.parametrize("name,kw", ALL)
def test_deterministic_under_seed(name, kw):
    x = torch.randn(4, C, H, W)
    a = _make(name, **kw)(x, torch.tensor([2, 2]))
    b = _make(name, **kw)(x, torch.tensor([2, 2]))
    assert torch.equal(a, b)
