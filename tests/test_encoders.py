"""BEV encoders: shapes, gradients, empty inputs, spatial faithfulness, camera geometry."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest
import torch

from stamp_deploy.models.encoders import (
    ENCODERS,
    LiftSplatEncoder,
    PointPillarsEncoder,
    VoxelEncoder,
    build_encoder,
    pixels_to_agent,
)
from stamp_deploy.spec import FeatureSpec
from stamp_deploy.world.loader import collate_scenes
from stamp_deploy.world.simulate import simulate_scene

SPECS = {
    "pointpillars": FeatureSpec.square(64, 64, 32.0),
    "voxel": FeatureSpec.square(128, 32, 32.0),
    "liftsplat": FeatureSpec.square(64, 64, 32.0),
}
SMALL = {  # narrower variants where only geometry or plumbing is tested
    "pointpillars": {"pillar_channels": 8, "backbone_channels": (8, 16)},
    "voxel": {"conv3d_channels": (4, 8), "backbone_channels": (8, 16)},
    "liftsplat": {"context_channels": 8, "image_channels": (8, 8, 16), "bev_channels": (8, 16), "depth_bins": 16},
}


@pytest.fixture(scope="module")
def batch(small_world):
    return collate_scenes([simulate_scene(1, small_world), simulate_scene(2, small_world)])


def _build(name, seed=0, small=False, spec=None):
    torch.manual_seed(seed)
    return build_encoder(name, spec or SPECS[name], **(SMALL[name] if small else {}))


def _with_points(batch, points, record_len=None):
    return SimpleNamespace(
        points=points,
        images=batch.images,
        intrinsics=batch.intrinsics,
        extrinsics=batch.extrinsics,
        record_len=batch.record_len if record_len is None else record_len,
    )


def _cluster(agent, x, y, z=(-1.5, 0.5), n=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    pts = torch.empty(n, 5)
    pts[:, 0] = agent
    pts[:, 1] = x + 0.1 * (torch.rand(n, generator=g) - 0.5)
    pts[:, 2] = y + 0.1 * (torch.rand(n, generator=g) - 0.5)
    pts[:, 3] = z[0] + (z[1] - z[0]) * torch.rand(n, generator=g)
    pts[:, 4] = torch.rand(n, generator=g)
    return pts


# -- shapes, gradients, determinism --------------------------------------------------


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_output_shape_finite_and_gradients(name, batch):
    model = _build(name).train()
    out = model(batch)
    spec = SPECS[name]
    assert out.shape == (batch.num_agents, *spec.shape)
    assert out.dtype == torch.float32 and torch.isfinite(out).all()
    weights = torch.randn(out.shape, generator=torch.Generator().manual_seed(1))
    (out * weights).mean().backward()
    dead = [n for n, p in model.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not dead, f"no gradient reaches {dead}"
    n_params = sum(p.numel() for p in model.parameters())
    assert 50_000 < n_params < 1_500_000


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_deterministic_given_seed(name, batch):
    a, b = _build(name, seed=3, small=True), _build(name, seed=3, small=True)
    assert torch.equal(a(batch), b(batch))
    c = _build(name, seed=4, small=True)
    assert not torch.equal(a(batch), c(batch))


@pytest.mark.parametrize("name", ["pointpillars", "voxel"])
@pytest.mark.parametrize("mode", ["train", "eval"])
def test_agents_without_points_give_finite_maps(name, mode, batch):
    model = _build(name, small=True)
    model.train(mode == "train")
    pts = batch.points[batch.points[:, 0] != 1]  # agent 1 saw nothing
    out = model(_with_points(batch, pts))
    assert out.shape[0] == batch.num_agents and torch.isfinite(out).all()
    out = model(_with_points(batch, torch.zeros(0, 5)))  # nobody saw anything
    assert out.shape[0] == batch.num_agents and torch.isfinite(out).all()


@pytest.mark.parametrize("stride", [4, 8])
def test_camera_encoder_is_image_size_agnostic(stride, batch):
    torch.manual_seed(0)
    model = LiftSplatEncoder(SPECS["liftsplat"], **SMALL["liftsplat"], image_stride=stride).eval()
    a = batch.num_agents
    big = torch.randint(0, 256, (a, 4, 72, 128, 3), dtype=torch.uint8)
    k = batch.intrinsics.clone()
    k[:, :, :2] *= 2.0  # the same cameras at twice the resolution
    out = model(
        SimpleNamespace(
            points=batch.points, images=big, intrinsics=k, extrinsics=batch.extrinsics, record_len=batch.record_len
        )
    )
    assert out.shape == (a, *SPECS["liftsplat"].shape) and torch.isfinite(out).all()


# -- spatial faithfulness of the LiDAR encoders --------------------------------------


def _cell(spec_origin, cell, v):
    return math.floor((v - spec_origin) / cell)


def test_pillars_land_where_the_points_are(batch):
    model = _build("pointpillars", small=True)
    spec = model.spec
    x, y = 10.3, -5.7
    pts = torch.cat([_cluster(0, x, y), _cluster(1, -20.2, 15.6)])
    counts = model.pillar_counts(_with_points(batch, pts, torch.tensor([2])))
    assert counts.shape == (2, 128, 128)
    px, py = model.pillar_size
    r, c = _cell(spec.x_min, px, x), _cell(spec.y_min, py, y)
    assert counts[0, r, c] == 40 and counts[0].sum() == 40
    assert counts[1, _cell(spec.x_min, px, -20.2), _cell(spec.y_min, py, 15.6)] == 40
    image = model.pseudo_image(_with_points(batch, pts, torch.tensor([2])))
    lit = image[0].abs().sum(0) > 0
    assert lit[r, c] and lit.sum() == 1


def test_points_outside_extent_or_z_range_are_dropped(batch):
    model = _build("pointpillars", small=True)
    pts = torch.cat(
        [
            _cluster(0, 40.0, 0.0),
            _cluster(0, 0.0, -33.0),
            _cluster(0, 5.0, 5.0, z=(2.2, 3.0)),
            _cluster(0, 5.0, 5.0, z=(-4.0, -3.2)),
            _cluster(0, 6.0, 6.0),
        ]
    )
    counts = model.pillar_counts(_with_points(batch, pts, torch.tensor([1])))
    assert counts.sum() == 40  # only the last cluster
    vox = _build("voxel", small=True)
    assert vox.voxel_counts(_with_points(batch, pts, torch.tensor([1]))).sum() == 40


def test_voxels_land_where_the_points_are(batch):
    model = _build("voxel", small=True)
    spec = model.spec
    x, y, z = -12.6, 21.1, -1.0
    pts = _cluster(0, x, y, z=(z - 0.05, z + 0.05))
    b = _with_points(batch, pts, torch.tensor([1]))
    counts = model.voxel_counts(b)
    assert counts.shape == (1, 8, 64, 64)
    vx, vy, vz = model.voxel_size
    k, r, c = _cell(-3.0, vz, z), _cell(spec.x_min, vx, x), _cell(spec.y_min, vy, y)
    assert counts[0, k, r, c] == 40 and counts.sum() == 40
    grid = model.voxel_grid(b)
    assert grid.shape == (1, 5, 8, 64, 64)
    assert (grid[0].abs().sum(0) > 0).nonzero().tolist() == [[k, r, c]]
    assert grid[0, :3, k, r, c].abs().max() <= 0.5  # mean offsets inside the voxel


@pytest.mark.parametrize("name", ["pointpillars", "voxel"])
def test_output_responds_at_the_points_location(name, batch):
    model = _build(name, small=True).eval()
    spec = model.spec
    x, y = 10.3, -5.7
    pts = _cluster(0, x, y, n=200)
    empty = model(_with_points(batch, torch.zeros(0, 5), torch.tensor([1])))
    lit = model(_with_points(batch, pts, torch.tensor([1])))
    energy = (lit - empty)[0].square().sum(0)
    mx, my = spec.metres_per_cell
    r, c = _cell(spec.x_min, mx, x), _cell(spec.y_min, my, y)
    peak = divmod(int(energy.argmax()), spec.width)
    assert abs(peak[0] - r) <= 2 and abs(peak[1] - c) <= 2, (peak, (r, c))
    rows, cols = torch.meshgrid(torch.arange(spec.height), torch.arange(spec.width), indexing="ij")
    far = ((rows - r).abs() > 8) | ((cols - c).abs() > 8)
    assert energy[far].max() < 1e-6 * energy.max()


# -- camera geometry -----------------------------------------------------------------


def test_front_camera_centre_pixel_lies_ahead(batch):
    k, e = batch.intrinsics[0, 0], batch.extrinsics[0, 0]
    cx, cy = float(k[0, 2]), float(k[1, 2])
    depths = torch.tensor([5.0, 10.0, 20.0, 35.0])
    uv = torch.tensor([[cx, cy]]).expand(len(depths), 2)
    p = pixels_to_agent(uv, depths, k, e)
    pitch = math.asin(-float(e[2, 2]))  # the optical axis points slightly down
    offset = e[:3, 3]
    expected_x = depths * math.cos(pitch) + offset[0]
    assert torch.allclose(p[:, 0], expected_x, atol=1e-4)
    assert torch.allclose(p[:, 0], depths + offset[0], rtol=0.01)  # ~d metres ahead of the camera
    assert p[:, 1].abs().max() < 1e-4
    assert torch.allclose(p[:, 2], offset[2] - depths * math.sin(pitch), atol=1e-4)
    # the back camera looks the other way
    q = pixels_to_agent(uv, depths, batch.intrinsics[0, 3], batch.extrinsics[0, 3])
    assert (q[:, 0] < -depths * 0.99).all()


def test_frustum_uses_each_samples_calibration(batch):
    model = _build("liftsplat", small=True)
    k, e = batch.intrinsics[:2].clone(), batch.extrinsics[:2].clone()
    e[1, :, :3, 3] += torch.tensor([3.0, -2.0, 0.0])  # agent 1's rig sits elsewhere
    pts = model.frustum_points(k, e, 4, 8)
    assert pts.shape == (2, 4, 16, 4, 8, 3)
    assert torch.allclose(pts[1] - pts[0], torch.tensor([3.0, -2.0, 0.0]).expand_as(pts[0]), atol=1e-4)
    uv = model.feature_pixels(4, 8)
    assert uv[0, 0].tolist() == [4.0, 4.0] and uv[3, 7].tolist() == [60.0, 28.0]
    direct = pixels_to_agent(
        uv.reshape(1, -1, 2).expand(16, -1, 2), model.depths[:, None].expand(16, 32), k[0, 0], e[0, 0]
    )
    assert torch.allclose(pts[0, 0].reshape(16, 32, 3), direct, atol=1e-4)
    assert model.depths.min() > 1.0 and model.depths.max() < 40.0


def test_splat_puts_features_in_the_right_cell(batch):
    model = _build("liftsplat", small=True)
    spec = model.spec
    k, e = batch.intrinsics[0, 0], batch.extrinsics[0, 0]
    d = 20.0
    p = pixels_to_agent(torch.tensor([[float(k[0, 2]), float(k[1, 2])]]), torch.tensor([d]), k, e)
    flat, keep = model.bev_cells(p.view(1, 1, 3))
    assert keep.all() and len(flat) == 1
    mx, my = spec.metres_per_cell
    assert int(flat) == _cell(spec.x_min, mx, float(p[0, 0])) * spec.width + _cell(spec.y_min, my, float(p[0, 1]))
    # one lifted feature of mass 1 ends up in that cell and nowhere else
    depth = torch.ones(1, 1, 1, 1, 1)
    ctx = torch.ones(1, 1, model.context_channels, 1, 1)
    bev = model.splat(depth, ctx, p.view(1, 1, 1, 1, 1, 3))
    r, c = divmod(int(flat), spec.width)
    assert bev[0, :, r, c].eq(1).all() and bev.sum() == model.context_channels
    far = pixels_to_agent(torch.tensor([[float(k[0, 2]), float(k[1, 2])]]), torch.tensor([60.0]), k, e)
    assert not model.bev_cells(far.view(1, 1, 3))[1].any()  # beyond the extent: dropped


# -- construction ----------------------------------------------------------------------


@pytest.mark.parametrize("name", sorted(ENCODERS))
def test_incompatible_spec_is_refused(name):
    with pytest.raises(ValueError, match="multiples of 2"):
        build_encoder(name, FeatureSpec.square(16, 33, 32.0))
    with pytest.raises(ValueError, match="FeatureSpec"):
        build_encoder(name, (16, 32, 32))
    with pytest.raises(ValueError, match="z_range"):
        build_encoder(name, SPECS[name], z_range=(2.0, -3.0))


def test_bad_hyper_parameters_are_refused():
    spec = SPECS["pointpillars"]
    with pytest.raises(ValueError, match="pillar_factor"):
        PointPillarsEncoder(spec, pillar_factor=3)
    with pytest.raises(ValueError, match="z_bins"):
        VoxelEncoder(spec, z_bins=1)
    with pytest.raises(ValueError, match="depth_range"):
        LiftSplatEncoder(spec, depth_range=(10.0, 5.0))
    with pytest.raises(ValueError, match="image_stride"):
        LiftSplatEncoder(spec, image_stride=16)


def test_registry():
    assert set(ENCODERS) == {"pointpillars", "voxel", "liftsplat"}
    enc = build_encoder("voxel", SPECS["voxel"])
    assert isinstance(enc, VoxelEncoder) and enc.feature_spec == SPECS["voxel"] and enc.modality == "lidar"
    assert build_encoder("liftsplat", SPECS["liftsplat"], **SMALL["liftsplat"]).modality == "camera"
    assert "depths" not in build_encoder("liftsplat", SPECS["liftsplat"]).state_dict()  # derived, not a weight
    with pytest.raises(ValueError, match="unknown encoder 'bevformer'.*liftsplat, pointpillars, voxel"):
        build_encoder("bevformer", SPECS["voxel"])
