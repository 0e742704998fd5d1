import numpy as np
import pytest
import torch

from stamp_deploy.geometry.pose import (
    PoseNoise,
    bev_affine_theta,
    relative_transform,
    transform_boxes,
    transform_points,
    x_to_world,
)
from stamp_deploy.geometry.warp import warp_features, warp_to_ego
from stamp_deploy.spec import FeatureSpec


def test_x_to_world_yaw_is_planar_rotation():
    m = x_to_world([10.0, -5.0, 2.0, 0.0, 90.0, 0.0])
    p = transform_points(np.array([[1.0, 0.0, 0.0]]), m)
    np.testing.assert_allclose(p[0], [10.0, -4.0, 2.0], atol=1e-12)
    r = x_to_world([0, 0, 0, 10.0, 35.0, -7.0])[:3, :3]
    np.testing.assert_allclose(r @ r.T, np.eye(3), atol=1e-12)
    assert np.isclose(np.linalg.det(r), 1.0)


def test_relative_transform_composes():
    a, b = [3.0, 4.0, 1.9, 0, 30.0, 0], [-8.0, 2.0, 1.9, 0, -120.0, 0]
    t_ab = relative_transform(a, b)
    np.testing.assert_allclose(t_ab @ relative_transform(b, a), np.eye(4), atol=1e-12)
    # a point in a's frame, sent to the world directly or through b, lands on the same spot
    p = np.array([[5.0, -1.0, 0.3]])
    via_b = transform_points(transform_points(p, t_ab), x_to_world(b))
    np.testing.assert_allclose(via_b, transform_points(p, x_to_world(a)), atol=1e-12)


def test_transform_boxes_rotates_heading():
    boxes = np.array([[2.0, 0.0, 0.8, 4.5, 1.9, 1.6, 0.0]])
    out = transform_boxes(boxes, x_to_world([0, 0, 0, 0, 90.0, 0]))
    np.testing.assert_allclose(out[0], [0.0, 2.0, 0.8, 4.5, 1.9, 1.6, np.pi / 2], atol=1e-12)


def _blob(spec: FeatureSpec, x: float, y: float) -> torch.Tensor:
    f = torch.zeros(1, 1, spec.height, spec.width)
    mx, my = spec.metres_per_cell
    f[0, 0, int((x - spec.x_min) / mx), int((y - spec.y_min) / my)] = 1.0
    return f


def _peak(f: torch.Tensor, spec: FeatureSpec) -> tuple[float, float]:
    r, c = np.unravel_index(int(f[0, 0].argmax()), f.shape[-2:])
    xs, ys = spec.cell_centers()
    return xs[r], ys[c]


def test_warp_moves_features_to_where_the_poses_say():
    spec = FeatureSpec.square(1, 64, 32.0)  # 1 m cells
    ego = [0.0, 0.0, 1.9, 0, 0.0, 0]
    other = [10.0, 5.0, 1.9, 0, 90.0, 0]  # 10 m ahead, 5 m left, facing left
    # a cell 8.5 m ahead and 0.5 m left of `other` is world (9.5, 13.5) = the ego frame
    feat = _blob(spec, 8.5, 0.5)
    warped = warp_features(feat, bev_affine_theta(relative_transform(other, ego), spec, spec), (64, 64))
    x, y = _peak(warped, spec)
    assert abs(x - 9.5) <= 0.5 and abs(y - 13.5) <= 0.5
    # the ego's own map is unchanged
    ident = warp_to_ego(torch.cat([feat, feat]), [ego, other], 0, spec)
    torch.testing.assert_close(ident[0], feat[0])


def test_warp_between_different_grids():
    src = FeatureSpec.square(1, 32, 32.0)
    dst = FeatureSpec.square(1, 128, 32.0)
    feat = _blob(src, 16.5, -8.5)
    out = warp_features(feat, bev_affine_theta(np.eye(4), src, dst), (128, 128))
    x, y = _peak(out, dst)
    assert abs(x - 17.0) <= 1.0 and abs(y + 9.0) <= 1.0


def test_pose_noise_is_seeded_per_agent_and_frame():
    pose = np.array([1.0, 2.0, 1.9, 0.0, 45.0, 0.0])
    noise = PoseNoise(0.4, seed=11)
    a = noise.apply(pose, frame_key=5, agent_id=3)
    np.testing.assert_array_equal(a, PoseNoise(0.4, seed=11).apply(pose, 5, 3))
    assert not np.allclose(a, noise.apply(pose, 5, 4))
    assert not np.allclose(a, noise.apply(pose, 6, 3))
    assert a[2] == pose[2] and a[3] == pose[3] and a[5] == pose[5]  # only x, y, yaw move
    np.testing.assert_array_equal(PoseNoise(0.0).apply(pose, 5, 3), pose)
    draws = np.stack([noise.apply(pose, k, 0) for k in range(4000)]) - pose
    assert abs(draws[:, 0].std() - 0.4) < 0.03 and abs(draws[:, 4].std() - 0.4) < 0.03
    with pytest.raises(ValueError):
        PoseNoise(-1.0)


def test_batch_warp_uses_each_scenes_own_ego():
    from stamp_deploy.geometry.warp import warp_batch_to_egos

    spec = FeatureSpec.square(1, 64, 32.0)
    poses = np.array(
        [
            [0.0, 0.0, 1.9, 0, 0.0, 0],
            [10.0, 5.0, 1.9, 0, 90.0, 0],  # scene 0
            [100.0, 100.0, 1.9, 0, 180.0, 0],  # scene 1: a lone ego
        ]
    )
    feats = torch.cat([_blob(spec, 8.5, 0.5)] * 3)
    out = warp_batch_to_egos(feats, poses, torch.tensor([2, 1]), spec)
    torch.testing.assert_close(out[0], feats[0])
    torch.testing.assert_close(out[2], feats[2])
    x, y = _peak(out[1:2], spec)
    assert abs(x - 9.5) <= 0.5 and abs(y - 13.5) <= 0.5
    with pytest.raises(ValueError, match="record_len"):
        warp_batch_to_egos(feats, poses, torch.tensor([2, 2]), spec)


def test_resize_features_between_specs():
    from stamp_deploy.geometry.warp import resize_features

    src = FeatureSpec.square(128, 32, 32.0)
    dst = FeatureSpec.square(64, 64, 32.0)
    f = torch.randn(3, *src.shape)
    out = resize_features(f, src, dst)
    assert out.shape == (3, 64, 64, 64)
    const = torch.full((1, *src.shape), 2.5)
    torch.testing.assert_close(resize_features(const, src, dst), torch.full((1, *dst.shape), 2.5))
    assert resize_features(f, src, src) is f
    with pytest.raises(ValueError, match="FeatureSpec says"):
        resize_features(torch.randn(1, 3, 32, 32), src, dst)
    from stamp_deploy.spec import FeatureSpecError

    with pytest.raises(FeatureSpecError, match="misplace"):
        resize_features(f, src, FeatureSpec.square(64, 64, 51.2))
