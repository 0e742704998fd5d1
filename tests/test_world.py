import numpy as np
import pytest

from stamp_deploy.geometry.boxes import points_in_boxes
from stamp_deploy.geometry.pose import transform_points, x_to_world
from stamp_deploy.spec import FeatureSpec
from stamp_deploy.world.camera import CameraConfig, camera_rig, render
from stamp_deploy.world.labels import bev_dynamic, bev_static, visible_boxes
from stamp_deploy.world.lidar import LidarConfig, scan
from stamp_deploy.world.raycast import near_lane, on_road
from stamp_deploy.world.simulate import lidar_pose_of, simulate_scene

EGO = np.array([0.0, 0.0, 0.75, 4.5, 1.9, 1.5, 0.0])
TARGET = np.array([20.0, 0.0, 0.8, 4.6, 1.9, 1.6, 0.3])
WALL = np.array([10.0, 0.0, 2.0, 0.5, 8.0, 4.0, 0.0])
ROADS = np.array([[0.0, 0.0, 200.0, 14.0, 0.0]])
LANES = np.array([[-100.0, 0.0, 100.0, 0.0]])


def _scan(vehicles, buildings, seed=0, cfg=LidarConfig()):
    pose = lidar_pose_of(vehicles[0], cfg)
    return scan(cfg, x_to_world(pose), vehicles, 0, buildings, ROADS, LANES, np.random.default_rng(seed))


def test_lidar_occlusion_is_real():
    vehicles = np.stack([EGO, TARGET])
    _, hits_open = _scan(vehicles, np.zeros((0, 7)))
    _, hits_blocked = _scan(vehicles, WALL[None])
    assert hits_open[1] > 20
    assert hits_blocked[1] == 0
    assert hits_open[0] == 0  # the ego's own body is masked


def test_lidar_points_physics():
    cfg = LidarConfig()
    vehicles = np.stack([EGO, TARGET])
    pts, hits = _scan(vehicles, np.zeros((0, 7)), cfg=cfg)
    r = np.linalg.norm(pts[:, :3], axis=1)
    assert pts.dtype == np.float32 and pts.shape[1] == 4
    assert r.max() <= cfg.max_range + 0.1
    assert ((pts[:, 3] >= 0) & (pts[:, 3] <= 1)).all()
    # ground returns lie at -sensor height
    height = lidar_pose_of(EGO, cfg)[2]
    ground = pts[:, 2] < -height + 0.1
    assert ground.mean() > 0.5
    # nothing inside the ego's own footprint (body masked, sensor frame = ego frame)
    ego_local = np.array([[0.0, 0.0, EGO[2] - height, *EGO[3:6], 0.0]])
    assert (points_in_boxes(pts[:, :3], ego_local) < 0).all()
    # sparsity with distance: far rings hold fewer points per square metre
    flat = np.hypot(pts[:, 0], pts[:, 1])
    near = ((flat > 8) & (flat < 12)).sum() / (np.pi * (12**2 - 8**2))
    far = ((flat > 30) & (flat < 34)).sum() / (np.pi * (34**2 - 30**2))
    assert far < 0.25 * near
    # lane paint is brighter than asphalt
    on_paint = ground & (np.abs(pts[:, 1]) < 0.1) & (np.abs(pts[:, 0]) < 30)
    asphalt = ground & (np.abs(pts[:, 1]) > 1.0) & (np.abs(pts[:, 1]) < 6.0)
    assert pts[on_paint, 3].mean() > 2 * pts[asphalt, 3].mean()
    # the points said to hit the target are where the target is
    tgt_local = transform_points(TARGET[None, :3], np.linalg.inv(x_to_world(lidar_pose_of(EGO, cfg))))
    box_local = np.concatenate([tgt_local[0], TARGET[3:]])[None]
    assert abs(int((points_in_boxes(pts[:, :3], box_local + [0, 0, 0, 0.2, 0.2, 0.2, 0]) == 0).sum()) - hits[1]) <= 3


def test_camera_sees_a_vehicle_ahead_where_the_rig_projects_it():
    cfg = CameraConfig()
    k, ext = camera_rig(cfg)
    target = np.array([12.0, 0.0, 0.8, 4.6, 1.9, 1.6, 0.0])
    pose = lidar_pose_of(EGO, LidarConfig())

    def shoot(vehicles):
        ids = np.arange(100, 100 + len(vehicles))
        return render(cfg, x_to_world(pose), vehicles, ids, 0, np.zeros((0, 7)), ROADS, LANES, np.random.default_rng(0))

    with_car = shoot(np.stack([EGO, target]))
    empty = shoot(EGO[None])
    assert with_car.shape == (4, cfg.height, cfg.width, 3) and with_car.dtype == np.uint8
    # project the target's rear face centre into the front camera with K and the extrinsic
    p_lidar = transform_points(np.array([[12.0 - 2.3, 0.0, 0.8]]), np.linalg.inv(x_to_world(pose)))
    p_cam = transform_points(p_lidar, np.linalg.inv(ext[0]))[0]
    assert p_cam[2] > 0
    u, v = (k[0] @ p_cam)[:2] / p_cam[2]
    assert 0 <= u < cfg.width and 0 <= v < cfg.height
    diff = np.abs(with_car.astype(int) - empty.astype(int)).max(axis=-1)
    assert diff[0, int(v), int(u)] > 30  # the car is drawn where the calibration says
    assert diff[0].max() > 30 and (diff[0] > 30).mean() < 0.2
    # the other cameras look away from it and render the same pixels
    assert diff[1:].max() == 0


def test_camera_rig_is_opv2v_ordered_and_orthonormal():
    _, ext = camera_rig(CameraConfig())
    forward = ext[:, :3, 2]  # camera z axis in the LiDAR frame
    assert forward[0, 0] > 0.9  # front
    assert forward[1, 1] < -0.5 and forward[1, 0] < 0  # right-rear
    assert forward[2, 1] > 0.5 and forward[2, 0] < 0  # left-rear
    assert forward[3, 0] < -0.9  # back
    for e in ext:
        np.testing.assert_allclose(e[:3, :3] @ e[:3, :3].T, np.eye(3), atol=1e-9)


def test_scene_is_deterministic_and_well_formed(small_world):
    a = simulate_scene(42, small_world)
    b = simulate_scene(42, small_world)
    c = simulate_scene(43, small_world)
    np.testing.assert_array_equal(a.vehicles, b.vehicles)
    for fa, fb in zip(a.agents, b.agents):
        np.testing.assert_array_equal(fa.lidar, fb.lidar)
        np.testing.assert_array_equal(fa.camera_images, fb.camera_images)
    assert not np.array_equal(a.vehicles, c.vehicles)
    for s in (a, c):
        assert 2 <= s.num_agents <= 5
        assert 10 <= len(s.vehicles) <= 40
        assert len(set(s.vehicle_ids.tolist())) == len(s.vehicles)
        assert len(s.road_map.buildings) > 0
        poses = np.stack([f.lidar_pose for f in s.agents])
        d = np.hypot(*(poses[:, None, :2] - poses[None, :, :2]).transpose(2, 0, 1))
        assert d.max() <= small_world.scene.comm_range
        # vehicles sit on the road or in a kerbside parking strip, never inside buildings
        centres = s.vehicles[:, :2]
        inside_building = points_in_boxes(np.c_[centres, np.full(len(centres), 0.5)], s.road_map.buildings)
        assert (inside_building < 0).all()
        moving = on_road(centres, s.road_map.roads)
        assert moving.mean() > 0.4


def test_labels_follow_the_map(small_world):
    s = simulate_scene(5, small_world)
    spec = FeatureSpec.square(1, 64, 32.0)
    st = bev_static(s, 0, spec)
    dy = bev_dynamic(s, 0, spec)
    assert st.shape == dy.shape == (64, 64)
    assert (st == 1).sum() > 100  # the ego stands on a road
    assert st[32, 32] in (1, 2) or st[31, 31] in (1, 2)
    assert 0 < (st == 2).sum() < (st == 1).sum()
    boxes, _ids, _ = s.boxes_in(0)
    inside = (np.abs(boxes[:, 0]) < 31) & (np.abs(boxes[:, 1]) < 31)
    area_cells = (boxes[inside, 3] * boxes[inside, 4]).sum()  # 1 m^2 cells
    assert 0.6 * area_cells <= dy.sum() <= 1.4 * area_cells + 4
    gt, ids = visible_boxes(s, 0, spec)
    assert len(gt) <= inside.sum() + 2
    assert s.agents[0].agent_id not in ids.tolist()


def test_lane_and_road_membership():
    assert on_road(np.array([[0.0, 6.9], [0.0, 7.1]]), ROADS).tolist() == [True, False]
    assert near_lane(np.array([[5.0, 0.1], [5.0, 0.3]]), LANES).tolist() == [True, False]


def test_collaboration_matters(tiny_dataset):
    from stamp_deploy.world.dataset import SceneShards
    from stamp_deploy.world.stats import coverage

    r = coverage(SceneShards(tiny_dataset, "test"), FeatureSpec.square(1, 64, 32.0))
    assert r["gt_vehicles_in_extent"] > 50
    assert r["own_fraction"] < r["union_fraction"] - 0.03


def test_first_scenes_generates_what_is_missing_and_reads_what_is_there(tmp_path):
    from stamp_deploy.world.dataset import DatasetError, default_dataset, first_scenes, sample_seed
    from stamp_deploy.world.simulate import WorldConfig

    with pytest.raises(DatasetError, match="no such split"):
        first_scenes("val", root=tmp_path, generate=False)  # all of a split, read only
    with pytest.raises(DatasetError, match="no such split"):
        first_scenes("val", 1, root=tmp_path, generate=False)
    done: list[int] = []
    made = first_scenes("val", 2, root=tmp_path, progress=done.append, workers=1)
    assert len(made) == 2 and sum(done) == 2
    fresh = simulate_scene(sample_seed(0, "val", 1), WorldConfig())  # the embedded world at the callers' seed
    assert made[1].scene_id == fresh.scene_id and np.array_equal(made[1].agents[0].lidar, fresh.agents[0].lidar)

    split_dir = default_dataset(tmp_path, 0) / "val"
    written = {p.name: (p.stat().st_mtime_ns, p.stat().st_ino) for p in split_dir.iterdir()}
    done.clear()
    again = first_scenes("val", 1, root=tmp_path, progress=done.append)
    assert {p.name: (p.stat().st_mtime_ns, p.stat().st_ino) for p in split_dir.iterdir()} == written  # nothing written
    assert sum(done) == 1  # read, not generated again: the progress bar still completes
    assert [s.scene_id for s in again] == [made[0].scene_id]
    assert np.array_equal(again[0].vehicles, made[0].vehicles)
    assert [s.scene_id for s in first_scenes("val", root=tmp_path, generate=False)] == [s.scene_id for s in made]
    with pytest.raises(DatasetError, match="holds 2 scenes, 3 asked for"):
        first_scenes("val", 3, root=tmp_path, generate=False)
    with pytest.raises(ValueError, match="n must be >= 0"):
        first_scenes("val", -1, root=tmp_path)


def test_all_of_a_split_that_does_not_exist_is_its_standard_size(tmp_path, monkeypatch):
    """Asking for every scene of a split that does not exist yet generates its standard size (here made 3 scenes),
    so a command reading a whole split never stops at "no such split"; a split that exists is read as it is."""
    from stamp_deploy.world import dataset

    monkeypatch.setitem(dataset.SPLIT_SIZES, "val", 3)
    done: list[int] = []
    assert len(dataset.first_scenes("val", root=tmp_path, progress=done.append, workers=1)) == 3 and sum(done) == 3
    dataset.first_scenes("val", 4, root=tmp_path, workers=1)
    assert len(dataset.first_scenes("val", root=tmp_path)) == 4
    dataset.first_scenes("test", 2, root=tmp_path, workers=1)
    assert len(dataset.first_scenes("test", root=tmp_path)) == 2  # what was generated, not topped up to 200
