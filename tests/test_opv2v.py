"""OPV2V-layout reader/writer: round trip, real-data fallbacks, the field's box centres, PCD variants, errors."""

from __future__ import annotations

import logging
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from PIL import Image
from pypcd4 import Encoding, PointCloud

from stamp_deploy.geometry.pose import transform_boxes, x_to_world
from stamp_deploy.world.opv2v import (
    DEFAULT_CAR_SIZE,
    DEFAULT_LIDAR_HEIGHT,
    MAP_FILE,
    OPV2VDataset,
    OPV2VFormatError,
    list_frames,
    read_pcd,
    read_scene,
    scenario_scene_id,
    write_pcd,
    write_scene,
    write_split,
)
from stamp_deploy.world.opv2v.conventions import _count_points_in_boxes
from stamp_deploy.world.sample import AgentFrame, RoadMap, Scene

FRONT = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])  # OpenCV camera -> LiDAR, looking forward
CAMERA_YAWS = (0.0, -100.0, 100.0, 180.0)  # front, right-rear, left-rear, back (y left, so right is negative)
AGENT_IDS = (641, 650, 659)
TS = "000068"


def rz(deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def extrinsics() -> np.ndarray:
    out = np.tile(np.eye(4), (4, 1, 1))
    for c, yaw in enumerate(CAMERA_YAWS):
        out[c, :3, :3] = rz(yaw) @ FRONT
        out[c, :3, 3] = rz(yaw) @ np.array([0.6, 0.0, -0.2])
    return out.astype(np.float32)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def make_scene(seed=0, scene_id=7, timestamp=68, agent_ids=AGENT_IDS, points_far=False) -> Scene:
    rng = np.random.default_rng(seed)
    poses = {}
    boxes, ids = [], []
    for k, aid in enumerate(AGENT_IDS):
        yaw = [10.0, -170.0, 95.5][k]
        poses[aid] = np.array([20.0 * k + rng.normal(), -5.0 * k, 1.9, 0.3 * k, yaw, -0.2 * k])
        boxes.append([poses[aid][0], poses[aid][1], 0.8, 4.4, 1.8, 1.6, math.radians(yaw)])
        ids.append(aid)
    for vid, yaw in ((12, 3.1), (1003, -2.5), (77, 0.4)):
        boxes.append([rng.uniform(-30, 30), rng.uniform(-30, 30), 0.75, 4.0, 1.7, 1.5, yaw])
        ids.append(vid)
    order = [5, 3, 0, 4, 1, 2]  # not sorted by id on purpose
    boxes = np.array(boxes)[order]
    ids = np.array(ids)[order]
    agents = []
    for aid in agent_ids:
        pts = rng.normal(size=(300, 4)).astype(np.float32) * 10
        pts[:, 3] = rng.uniform(0, 1, 300)
        if points_far:
            pts[:, 2] = rng.uniform(50, 60, 300)  # above every box
        agents.append(
            AgentFrame(
                agent_id=aid,
                lidar_pose=poses[aid],
                lidar=pts,
                camera_images=rng.integers(0, 256, size=(4, 48, 64, 3), dtype=np.uint8),
                camera_intrinsics=np.tile(np.array([[50.0, 0, 32], [0, 50.0, 24], [0, 0, 1]]), (4, 1, 1)),
                camera_extrinsics=extrinsics(),
                lidar_hits=rng.integers(0, 200, size=len(ids)),
            )
        )
    map_rng = np.random.default_rng([scene_id, 99])  # one map per scenario
    road_map = RoadMap(
        roads=map_rng.normal(size=(2, 5)), lanes=map_rng.normal(size=(3, 4)), buildings=map_rng.normal(size=(1, 7))
    )
    return Scene(scene_id, timestamp, road_map, boxes, ids, agents)


def assert_scene_equal(got: Scene, want: Scene, images=True):
    assert got.scene_id == want.scene_id
    assert got.timestamp == want.timestamp
    np.testing.assert_array_equal(got.vehicle_ids, want.vehicle_ids)
    np.testing.assert_allclose(got.vehicles[:, :6], want.vehicles[:, :6], atol=1e-6)
    assert np.all(np.abs(wrap(got.vehicles[:, 6] - want.vehicles[:, 6])) < 1e-6)
    assert np.all(got.vehicles[:, 6] >= -np.pi) and np.all(got.vehicles[:, 6] < np.pi)
    for f in ("roads", "lanes", "buildings"):
        np.testing.assert_array_equal(getattr(got.road_map, f), getattr(want.road_map, f))
    assert [a.agent_id for a in got.agents] == [a.agent_id for a in want.agents]
    for g, w in zip(got.agents, want.agents):
        np.testing.assert_array_equal(g.lidar_pose, w.lidar_pose)
        assert g.lidar.dtype == np.float32
        np.testing.assert_array_equal(g.lidar, w.lidar)
        np.testing.assert_array_equal(g.lidar_hits, w.lidar_hits)
        np.testing.assert_allclose(g.camera_intrinsics, w.camera_intrinsics, atol=1e-6)
        np.testing.assert_allclose(g.camera_extrinsics, w.camera_extrinsics, atol=1e-6)
        if images:
            assert g.camera_images.dtype == np.uint8
            np.testing.assert_array_equal(g.camera_images, w.camera_images)


def load(path: Path) -> dict:
    return yaml.safe_load(path.read_text())


def dump(path: Path, doc) -> None:
    path.write_text(yaml.safe_dump(doc, sort_keys=False))


@pytest.fixture
def written(tmp_path):
    scene = make_scene()
    write_scene(scene, tmp_path, "train")
    return tmp_path, scene, tmp_path / "train" / "000007"


# ------------------------------------------------------------------ round trip


def test_round_trip(written):
    root, scene, scen = written
    assert list_frames(root, "train") == [("000007", TS)]
    got = read_scene(root, "train", "000007", TS)
    assert_scene_equal(got, scene)
    assert_scene_equal(read_scene(root, "train", "000007", 68), scene)  # int timestamp


def test_files_and_no_temp_leftovers(written):
    root, scene, scen = written
    names = sorted(p.relative_to(scen).as_posix() for p in scen.rglob("*"))
    expected = {MAP_FILE} | {str(a) for a in AGENT_IDS}
    for a in AGENT_IDS:
        expected |= {f"{a}/{TS}.yaml", f"{a}/{TS}.pcd"} | {f"{a}/{TS}_camera{c}.png" for c in range(4)}
    assert set(names) == expected
    assert not [n for n in names if Path(n).name.startswith(".")]


def test_yaml_follows_opv2v(written):
    root, scene, scen = written
    for agent in scene.agents:
        doc = load(scen / str(agent.agent_id) / f"{TS}.yaml")
        assert doc["lidar_pose"] == agent.lidar_pose.tolist()
        assert doc["true_ego_pos"] == agent.lidar_pose.tolist()
        assert doc["ego_speed"] == 0.0
        # other CAVs are vehicles, the CAV itself is not
        assert set(doc["vehicles"]) == set(scene.vehicle_ids.tolist()) - {agent.agent_id}
        assert doc["stamp_lidar_hits"] == dict(zip(scene.vehicle_ids.tolist(), agent.lidar_hits.tolist()))
        world = x_to_world(agent.lidar_pose)
        for c in range(4):
            cam = doc[f"camera{c}"]
            ext_cv = agent.camera_extrinsics[c].astype(np.float64)
            ext_ue = np.array(cam["extrinsic"])
            # UE4 camera axes: x forward (OpenCV z), y right (OpenCV x), z up (-OpenCV y)
            np.testing.assert_allclose(ext_ue[:3, 0], ext_cv[:3, 2])
            np.testing.assert_allclose(ext_ue[:3, 1], ext_cv[:3, 0])
            np.testing.assert_allclose(ext_ue[:3, 2], -ext_cv[:3, 1])
            np.testing.assert_allclose(ext_ue[:3, 3], ext_cv[:3, 3])
            assert np.array(cam["intrinsic"]).shape == (3, 3)
            # cords: camera body frame (x optical axis, y left, z up) in world
            body_to_world = world[:3, :3] @ ext_cv[:3, :3] @ FRONT.T
            cords = x_to_world(cam["cords"])
            np.testing.assert_allclose(cords[:3, :3], body_to_world, atol=1e-9)
            np.testing.assert_allclose(cords[:3, 3], (world @ ext_cv)[:3, 3], atol=1e-9)
    doc = load(scen / "641" / f"{TS}.yaml")
    k = scene.vehicle_ids.tolist().index(12)
    x, y, z, l, w, h, yaw = scene.vehicles[k]
    v = doc["vehicles"][12]
    np.testing.assert_allclose(v["location"], [x, y, z - h / 2])
    np.testing.assert_allclose(v["center"], [0, 0, h / 2])
    np.testing.assert_allclose(v["extent"], [l / 2, w / 2, h / 2])
    np.testing.assert_allclose(v["angle"], [0, math.degrees(yaw), 0])


def test_general_vehicle_box_and_dotless_floats(written):
    root, scene, scen = written
    path = scen / "641" / f"{TS}.yaml"
    doc = load(path)
    for key in [k for k in doc if k.startswith("stamp_")]:
        del doc[key]
    doc["vehicles"] = {
        5: {"location": [10.0, 0.0, 0.0], "center": [1.0, 0.0, 0.5], "angle": [0, 90, 0], "extent": [2.0, 1.0, 0.5]}
    }
    doc["lidar_pose"][0] = "SENTINEL"
    dump(path, doc)
    path.write_text(path.read_text().replace("SENTINEL", "1e-05"))  # YAML 1.1 would read this as a string
    got = read_scene(root, "train", "000007", TS)
    assert got.agents[0].lidar_pose[0] == 1e-05
    k = got.vehicle_ids.tolist().index(5)
    # the field's convention: location + center, the offset in world axes
    np.testing.assert_allclose(got.vehicles[k], [11.0, 0.0, 0.5, 4.0, 2.0, 1.0, math.pi / 2], atol=1e-12)
    rotated = read_scene(root, "train", "000007", TS, center_convention="rotated")
    np.testing.assert_allclose(rotated.vehicles[k], [10.0, 1.0, 0.5, 4.0, 2.0, 1.0, math.pi / 2], atol=1e-12)


# ------------------------------------------------------------------ a folder written by hand, as the format documents it

HAND_VEHICLES = {  # id -> OPV2V entry: location (the actor), center (box centre offset), angle [roll, yaw, pitch], extent
    641: {
        "location": [10.0, -3.0, 0.02],
        "center": [0.25, 0.0, 0.72],
        "angle": [0.0, 30.0, 0.0],
        "extent": [2.3, 1.0, 0.75],
        "speed": 21.3,
    },
    650: {
        "location": [-20.0, 5.0, 0.0],
        "center": [-0.1, 0.05, 0.8],
        "angle": [0.0, -120.0, 0.0],
        "extent": [2.5, 1.05, 0.8],
        "speed": 0.0,
    },
    12: {
        "location": [4.0, 18.0, 0.1],
        "center": [0.4, -0.2, 0.7],
        "angle": [0.0, 97.0, 0.0],
        "extent": [2.0, 0.9, 0.7],
        "speed": 8.0,
    },
    77: {
        "location": [30.0, 2.0, 1.0],
        "center": [0.3, 0.0, 0.75],
        "angle": [1.5, 170.0, -2.0],
        "extent": [2.2, 1.0, 0.75],
        "speed": 12.5,
    },
}
HAND_POSES = {641: [10.0, -3.0, 1.9, 0.0, 30.0, 0.0], 650: [-20.0, 5.0, 1.95, 0.1, -120.0, -0.3]}
HAND_ENCODINGS = {641: Encoding.BINARY, 650: Encoding.BINARY_COMPRESSED}


def _hand_camera(c: int, pose: list) -> dict:
    yaw = CAMERA_YAWS[c]
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = rz(yaw)  # UE4 camera axes (x forward) turned by the camera's yaw
    extrinsic[:3, 3] = rz(yaw) @ [0.6, 0.0, -0.2]
    return {
        "cords": [pose[0], pose[1], pose[2] - 0.2, 0.0, pose[4] + yaw, 0.0],
        "extrinsic": extrinsic.tolist(),
        "intrinsic": [[40.0, 0.0, 16.0], [0.0, 40.0, 12.0], [0.0, 0.0, 1.0]],
    }


def _write_hand_folder(root: Path) -> dict[int, np.ndarray]:
    """``root/test/2021_08_18_19_48_05/{641,650}/000068.*`` with OPV2V's keys only; returns each CAV's points."""
    rng = np.random.default_rng(11)
    clouds = {}
    for aid, pose in HAND_POSES.items():
        agent_dir = root / "test" / "2021_08_18_19_48_05" / str(aid)
        agent_dir.mkdir(parents=True)
        doc = {f"camera{c}": _hand_camera(c, pose) for c in range(4)}
        doc.update(
            ego_speed=18.6,
            lidar_pose=pose,
            predicted_ego_pos=pose,
            true_ego_pos=pose,
            vehicles={vid: v for vid, v in HAND_VEHICLES.items() if vid != aid},
        )
        (agent_dir / f"{TS}.yaml").write_text(yaml.safe_dump(doc))
        clouds[aid] = rng.uniform(-40, 40, size=(500, 4)).astype(np.float32)
        clouds[aid][:, 2] = rng.uniform(10, 20, 500)  # above every box: no LiDAR hits
        PointCloud.from_xyzi_points(clouds[aid]).save(agent_dir / f"{TS}.pcd", encoding=HAND_ENCODINGS[aid])
        for c in range(4):
            Image.new("RGB", (32, 24), (10 * c, 0, 0)).save(agent_dir / f"{TS}_camera{c}.png")
    return clouds


def _expected_boxes(rotated: bool) -> np.ndarray:
    """Each vehicle's box, computed here: centre = location + center (rotated: + R(angle) @ center)."""
    rows = []
    for vid in sorted(HAND_VEHICLES):
        v = HAND_VEHICLES[vid]
        roll, yaw, pitch = v["angle"]
        offset = np.array(v["center"])
        if rotated:
            offset = x_to_world([0, 0, 0, roll, yaw, pitch])[:3, :3] @ offset
            if roll == pitch == 0:
                np.testing.assert_allclose(offset, rz(yaw) @ v["center"], atol=1e-12)
        centre = np.array(v["location"]) + offset
        rows.append([*centre, *(2 * np.array(v["extent"])), wrap(math.radians(yaw))])
    return np.array(rows)


def test_hand_written_folder_boxes_by_the_fields_convention(tmp_path):
    clouds = _write_hand_folder(tmp_path)
    field, rotated = _expected_boxes(rotated=False), _expected_boxes(rotated=True)
    assert np.abs(field[:, :3] - rotated[:, :3]).max() > 0.4  # the conventions really differ on this folder
    for convention, want in (("opencood", field), ("rotated", rotated)):
        kw = {} if convention == "opencood" else {"center_convention": convention}
        got = read_scene(tmp_path, "test", "2021_08_18_19_48_05", TS, **kw)
        assert got.vehicle_ids.tolist() == sorted(HAND_VEHICLES)
        np.testing.assert_allclose(got.vehicles[:, :6], want[:, :6], atol=1e-12)
        assert np.all(np.abs(wrap(got.vehicles[:, 6] - want[:, 6])) < 1e-12)
        assert [a.agent_id for a in got.agents] == [641, 650]
        for agent in got.agents:
            np.testing.assert_array_equal(agent.lidar, clouds[agent.agent_id])  # binary and binary_compressed
            np.testing.assert_array_equal(agent.lidar_pose, HAND_POSES[agent.agent_id])
            assert agent.lidar_hits.tolist() == [0, 0, 0, 0]
            assert agent.camera_images.shape == (4, 24, 32, 3)
        ds = OPV2VDataset(tmp_path, "test", load_images=False, **kw)
        np.testing.assert_allclose(ds[0].vehicles, got.vehicles, atol=0)


def test_center_convention_is_checked(tmp_path, written):
    root, scene, scen = written
    for call in (
        lambda c: read_scene(root, "train", "000007", TS, center_convention=c),
        lambda c: OPV2VDataset(root, "train", center_convention=c),
        lambda c: write_scene(scene, tmp_path / "w", "train", center_convention=c),
        lambda c: write_split([scene], tmp_path / "w", "train", center_convention=c),
    ):
        with pytest.raises(ValueError, match="'opencood'.*'rotated'.*got 'field'"):
            call("field")
    assert not (tmp_path / "w").exists()


def test_writer_conventions_write_the_same_files(tmp_path):
    scene = make_scene()
    for convention in ("opencood", "rotated"):
        write_scene(scene, tmp_path / convention, "train", center_convention=convention)
        assert_scene_equal(
            read_scene(tmp_path / convention, "train", "000007", TS, center_convention=convention), scene
        )
    for path in sorted((tmp_path / "opencood").rglob("*.*")):
        twin = tmp_path / "rotated" / path.relative_to(tmp_path / "opencood")
        assert path.read_bytes() == twin.read_bytes(), path  # no roll or pitch, centre offset straight up


def test_read_opv2v_command_takes_the_convention(tmp_path):
    from typer.testing import CliRunner

    from stamp_cli.main import app

    _write_hand_folder(tmp_path)
    for convention in ("opencood", "rotated"):
        r = CliRunner().invoke(app, ["world", "read-opv2v", str(tmp_path), "--center-convention", convention])
        assert r.exit_code == 0, r.output
        assert "1 frames, 2 agent views" in r.output
    r = CliRunner().invoke(app, ["world", "read-opv2v", str(tmp_path), "--center-convention", "field"])
    assert r.exit_code == 2 and "opencood" in r.output


# ------------------------------------------------------------------ real OPV2V data (no stamp keys)


def strip_stamp_keys(scen: Path) -> None:
    (scen / MAP_FILE).unlink()
    for path in scen.glob(f"*/{TS}.yaml"):
        doc = load(path)
        dump(path, {k: v for k, v in doc.items() if not k.startswith("stamp_")})


def test_reader_without_stamp_keys(tmp_path):
    scene = make_scene(points_far=True)
    ego = scene.agents[0]
    k12 = scene.vehicle_ids.tolist().index(12)
    # put 30 of the ego's points inside vehicle 12's box (in the ego frame)
    box = transform_boxes(scene.vehicles[k12 : k12 + 1], np.linalg.inv(ego.to_world))[0]
    rng = np.random.default_rng(1)
    local = rng.uniform(-0.45, 0.45, size=(30, 3)) * box[3:6]
    c, s = math.cos(box[6]), math.sin(box[6])
    inside = np.stack(
        [
            box[0] + c * local[:, 0] - s * local[:, 1],
            box[1] + s * local[:, 0] + c * local[:, 1],
            box[2] + local[:, 2],
            np.full(30, 0.5),
        ],
        axis=1,
    )
    ego.lidar = np.concatenate([ego.lidar, inside.astype(np.float32)])
    write_scene(scene, tmp_path, "test", "2021_08_16_22_26_54")
    scen = tmp_path / "test" / "2021_08_16_22_26_54"
    strip_stamp_keys(scen)

    got = read_scene(tmp_path, "test", "2021_08_16_22_26_54", TS)
    assert got.scene_id == scenario_scene_id("2021_08_16_22_26_54")
    assert 0 <= got.scene_id < 2**31
    assert got.vehicle_ids.tolist() == sorted(scene.vehicle_ids.tolist())  # every CAV is in another's list
    order = [scene.vehicle_ids.tolist().index(v) for v in got.vehicle_ids]
    np.testing.assert_allclose(got.vehicles[:, :6], scene.vehicles[order, :6], atol=1e-6)
    assert np.all(np.abs(wrap(got.vehicles[:, 6] - scene.vehicles[order, 6])) < 1e-6)
    assert got.road_map.roads.shape == (0, 5) and got.road_map.lanes.shape == (0, 4)
    assert got.road_map.buildings.shape == (0, 7)
    hits = dict(zip(got.vehicle_ids.tolist(), got.agents[0].lidar_hits.tolist()))
    assert hits[12] == 30
    assert sum(hits.values()) == 30
    for g, w in zip(got.agents, scene.agents):
        np.testing.assert_array_equal(g.lidar, w.lidar)
        np.testing.assert_array_equal(g.camera_images, w.camera_images)


def test_single_cav_default_ego_box(tmp_path):
    scene = make_scene(agent_ids=(650,))
    write_scene(scene, tmp_path, "test", "s")
    strip_stamp_keys(tmp_path / "test" / "s")
    got = read_scene(tmp_path, "test", "s", TS)
    assert got.scene_id == scenario_scene_id("s")
    k = got.vehicle_ids.tolist().index(650)
    pose = scene.agents[0].lidar_pose
    l, w, h = DEFAULT_CAR_SIZE
    np.testing.assert_allclose(got.vehicles[k, :6], [pose[0], pose[1], pose[2] - DEFAULT_LIDAR_HEIGHT + h / 2, l, w, h])
    assert abs(wrap(got.vehicles[k, 6] - math.radians(pose[4]))) < 1e-9
    assert got.agents[0].lidar_hits.shape == (len(got.vehicle_ids),)


def test_count_points_in_boxes():
    boxes = np.array([[0.0, 0.0, 0.0, 4.0, 2.0, 2.0, math.pi / 2], [10.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0]])
    pts = np.array([[0.0, 1.9, 0.0], [1.5, 0.0, 0.0], [0.0, 0.0, 1.1], [10.2, 0.2, -0.4], [0.9, -1.9, 0.9]])
    np.testing.assert_array_equal(_count_points_in_boxes(pts, boxes), [2, 1])


# ------------------------------------------------------------------ PCD variants


def test_pcd_ascii_writer_round_trip(tmp_path):
    pts = np.random.default_rng(3).normal(size=(100, 4)).astype(np.float32) * 37
    pts[:5] *= 1e-5  # pypcd4 prints 10 decimal places: tiny values round to 1e-10
    write_pcd(tmp_path / "a.pcd", pts, data="ascii")
    assert b"DATA ascii" in (tmp_path / "a.pcd").read_bytes()
    got = read_pcd(tmp_path / "a.pcd")
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, pts, rtol=0, atol=1e-10)
    np.testing.assert_array_equal(got[5:], pts[5:])  # exact where a float32 step is above 1e-10


def test_ascii_pcd_in_scene(written):
    root, scene, scen = written
    scene.agents[1].lidar = np.round(scene.agents[1].lidar, 4)  # decimals that 10 places print exactly
    write_pcd(scen / "650" / f"{TS}.pcd", scene.agents[1].lidar, data="ascii")
    assert_scene_equal(read_scene(root, "train", "000007", TS), scene)


def test_pcd_ascii_fields_in_any_order(tmp_path):
    path = tmp_path / "b.pcd"
    path.write_text(
        "# .PCD v0.7\nVERSION .7\nFIELDS intensity z rgb x y\nSIZE 4 4 4 4 4\nTYPE F F U F F\nCOUNT 1 1 2 1 1\n"
        "WIDTH 4\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 4\nDATA ascii\n"
        "0.5 3 7 7 1 2\n0.25 6 0 0 4 5\nnan 9 1 1 7 8\n1 nan 0 0 1 1\n"  # nan intensity -> 0, nan z dropped
    )
    np.testing.assert_array_equal(read_pcd(path), [[1, 2, 3, 0.5], [4, 5, 6, 0.25], [7, 8, 9, 0]])
    path.write_text("FIELDS y x z\nSIZE 4 4 4\nTYPE F F F\nPOINTS 1\nDATA ascii\n2 1 3\n")
    np.testing.assert_array_equal(read_pcd(path), [[1, 2, 3, 0]])  # no intensity -> zeros


def test_pcd_binary_fields_in_any_order(tmp_path):
    dt = np.dtype([("i", "<u1"), ("z", "<f8"), ("pad", "<f4", (2,)), ("x", "<f4"), ("y", "<f4")])
    rec = np.zeros(2, dt)
    rec["i"], rec["z"], rec["x"], rec["y"] = [3, 4], [0.5, 1.5], [1, 2], [-1, -2]
    header = (
        "VERSION 0.7\nFIELDS intensity z _ x y\nSIZE 1 8 4 4 4\nTYPE U F F F F\nCOUNT 1 1 2 1 1\n"
        "WIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA binary\n"
    )
    (tmp_path / "c.pcd").write_bytes(header.encode() + rec.tobytes())
    np.testing.assert_array_equal(read_pcd(tmp_path / "c.pcd"), [[1, -1, 0.5, 3], [2, -2, 1.5, 4]])


def _pcd_with_extra_fields(points: np.ndarray) -> PointCloud:
    """A cloud as PCL tools write one: fields in another order, a uint16 ring field, float64 z."""
    ring = (np.arange(len(points)) % 32).astype(np.uint16)
    columns = [points[:, 3], points[:, 0], ring, points[:, 1], points[:, 2].astype(np.float64)]
    return PointCloud.from_points(
        columns, ("intensity", "x", "ring", "y", "z"), (np.float32, np.float32, np.uint16, np.float32, np.float64)
    )


def _compressible_points(n: int = 2000) -> np.ndarray:
    """A LiDAR-like sweep (rings of points at fixed heights), which LZF does compress."""
    k = np.arange(n)
    angle, ring = np.radians(k % 360), k // 360
    r = 10.0 + ring
    return np.stack([r * np.cos(angle), r * np.sin(angle), -1.5 + 0.1 * ring, (k % 7) / 7], axis=1).astype(np.float32)


def test_pcd_binary_compressed_reads(tmp_path):
    pts = _compressible_points()
    path = tmp_path / "d.pcd"
    _pcd_with_extra_fields(pts).save(path, encoding=Encoding.BINARY_COMPRESSED)  # pypcd4's LZF writer, as PCL's
    raw = path.read_bytes()
    assert b"DATA binary_compressed\n" in raw
    assert len(raw) < 0.8 * len(pts) * (4 + 4 + 2 + 4 + 8)  # really compressed
    np.testing.assert_array_equal(read_pcd(path), pts)


def test_pcd_binary_compressed_non_finite(tmp_path):
    pts = _compressible_points(400)
    pts[3, 1], pts[7, 3] = np.nan, np.inf  # a non-finite y drops the point, a non-finite intensity reads as 0
    path = tmp_path / "e.pcd"
    PointCloud.from_xyzi_points(pts).save(path, encoding=Encoding.BINARY_COMPRESSED)
    want = np.delete(pts, 3, axis=0)
    want[6, 3] = 0.0
    np.testing.assert_array_equal(read_pcd(path), want)


def test_pcd_ascii_written_by_pypcd4_reads(tmp_path):
    pts = np.round(_compressible_points(300), 4)
    path = tmp_path / "f.pcd"
    _pcd_with_extra_fields(pts).save(path, encoding=Encoding.ASCII)
    assert b"DATA ascii\n" in path.read_bytes()
    np.testing.assert_array_equal(read_pcd(path), pts)


def test_pcd_ascii_any_whitespace_one_row(tmp_path):
    path = tmp_path / "g.pcd"
    path.write_bytes(
        b"VERSION 0.7\r\nFIELDS x y z\r\nSIZE 4 4 4\r\nTYPE F F F\r\nCOUNT 1 1 1\r\nWIDTH 1\r\n"
        b"HEIGHT 1\r\nPOINTS 1\r\nDATA ascii\r\n 1.5\t-2  3 \r\n"
    )
    np.testing.assert_array_equal(read_pcd(path), [[1.5, -2, 3, 0]])


@pytest.mark.parametrize("data", ["binary", "binary_compressed"])
def test_write_pcd_exact(tmp_path, data):
    pts = _compressible_points()
    path = tmp_path / f"{data}.pcd"
    write_pcd(path, pts, data=data)
    raw = path.read_bytes()
    assert b"FIELDS x y z intensity\n" in raw and f"DATA {data}\n".encode() in raw
    np.testing.assert_array_equal(read_pcd(path), pts)
    write_pcd(path, pts[:, :3], data=data)  # (N, 3): intensity 0
    np.testing.assert_array_equal(read_pcd(path), np.c_[pts[:, :3], np.zeros(len(pts), np.float32)])
    write_pcd(path, np.zeros((0, 4)), data=data)
    assert read_pcd(path).shape == (0, 4)


def test_write_pcd_refuses_unknown_encoding(tmp_path):
    with pytest.raises(ValueError, match="binary_compressed"):
        write_pcd(tmp_path / "h.pcd", np.zeros((3, 4)), data="binaryscompressed")
    assert not (tmp_path / "h.pcd").exists()


def _saved(tmp_path, name, encoding, n=2000) -> tuple[Path, bytes]:
    path = tmp_path / name
    PointCloud.from_xyzi_points(_compressible_points(n)).save(path, encoding=encoding)
    return path, path.read_bytes()


def _data_offset(raw: bytes) -> int:
    return raw.index(b"\nDATA ") + raw[raw.index(b"\nDATA ") + 1 :].index(b"\n") + 2


def _corrupt_lzf(raw: bytes) -> bytes:
    start = _data_offset(raw) + 8
    return raw[:start] + b"\xff" * 64 + raw[start + 64 :]  # back references past the start of the output


def _lie_about_size(raw: bytes) -> bytes:
    start = _data_offset(raw)
    return raw[: start + 4] + (1 << 31).to_bytes(4, "little") + raw[start + 8 :]  # 2 GiB would be allocated


PCD_ERRORS = {  # name -> (encoding, mutate the file's bytes, words of the message)
    "truncated binary_compressed": (Encoding.BINARY_COMPRESSED, lambda raw: raw[:-50], "truncated PCD"),
    "binary_compressed sizes cut": (
        Encoding.BINARY_COMPRESSED,
        lambda raw: raw[: _data_offset(raw) + 5],
        "truncated PCD",
    ),
    "corrupt LZF data": (Encoding.BINARY_COMPRESSED, _corrupt_lzf, "malformed binary_compressed PCD data"),
    "uncompressed size lies": (Encoding.BINARY_COMPRESSED, _lie_about_size, "uncompressed bytes"),
    "truncated binary": (Encoding.BINARY, lambda raw: raw[:-1], "truncated PCD"),
    "truncated ascii": (Encoding.ASCII, lambda raw: raw[: raw.rstrip().rindex(b" ")], "truncated PCD"),
    "extra ascii rows": (Encoding.ASCII, lambda raw: raw + b"1 2 3 4\n", "malformed ascii PCD data"),
    "non-numeric ascii": (Encoding.ASCII, lambda raw: raw.replace(b"\n1", b"\nabc", 1), "malformed ascii PCD data"),
    "no y field": (Encoding.BINARY, lambda raw: raw.replace(b"FIELDS x y z", b"FIELDS x q z", 1), "no 'y' field"),
    "wrong header line": (Encoding.BINARY, lambda raw: raw.replace(b"VERSION", b"VERSON", 1), "bad PCD header"),
    "unknown DATA": (Encoding.BINARY, lambda raw: raw.replace(b"DATA binary", b"DATA lz4", 1), "unknown DATA"),
    "bad TYPE": (Encoding.BINARY, lambda raw: raw.replace(b"TYPE F F F F", b"TYPE F F F X", 1), "bad PCD header"),
    "unsupported SIZE": (
        Encoding.BINARY,
        lambda raw: raw.replace(b"SIZE 4 4 4 4", b"SIZE 4 4 4 2", 1),
        "unsupported TYPE F with SIZE 2",
    ),
    "no DATA line": (Encoding.BINARY, lambda raw: raw[: raw.index(b"DATA")], "no DATA line"),
}


@pytest.mark.parametrize("case", list(PCD_ERRORS))
def test_pcd_errors_name_the_file(tmp_path, case):
    encoding, mutate, problem = PCD_ERRORS[case]
    path, raw = _saved(tmp_path, "broken.pcd", encoding)
    path.write_bytes(mutate(raw))
    with pytest.raises(OPV2VFormatError) as err:
        read_pcd(path)
    assert str(err.value).startswith(f"{path}: ")
    assert problem in str(err.value)
    shown = err.value.__cause__ or (None if err.value.__suppress_context__ else err.value.__context__)
    assert shown is None  # no traceback from inside pypcd4 printed behind it


# ------------------------------------------------------------------ errors


def _yaml(scen, aid=650):
    return scen / str(aid) / f"{TS}.yaml"


def _edit_yaml(fn):
    def apply(scen):
        path = _yaml(scen)
        doc = load(path)
        fn(doc)
        dump(path, doc)
        return path

    return apply


def _write(rel, data):
    def apply(scen):
        path = scen / rel
        path.write_bytes(data) if isinstance(data, bytes) else path.write_text(data)
        return path

    return apply


def _delete(rel):
    def apply(scen):
        (scen / rel).unlink()
        return scen / rel

    return apply


def _truncate_pcd(scen):
    path = scen / "650" / f"{TS}.pcd"
    path.write_bytes(path.read_bytes()[:-5])
    return path


def _replace_in_pcd(old, new):
    def apply(scen):
        path = scen / "650" / f"{TS}.pcd"
        path.write_bytes(path.read_bytes().replace(old, new, 1))
        return path

    return apply


def _image(mode, size):
    def apply(scen):
        path = scen / "650" / f"{TS}_camera2.png"
        Image.new(mode, size).save(path)
        return path

    return apply


ERROR_CASES = {
    "missing yaml": (_delete(f"650/{TS}.yaml"), "missing yaml"),
    "malformed yaml": (_write(f"650/{TS}.yaml", "lidar_pose: [1, 2\nvehicles: {"), "malformed yaml"),
    "yaml not a mapping": (_write(f"650/{TS}.yaml", "- 1\n- 2\n"), "mapping"),
    "missing lidar_pose": (_edit_yaml(lambda d: d.pop("lidar_pose")), "lidar_pose"),
    "short pose": (_edit_yaml(lambda d: d.update(lidar_pose=[1.0, 2.0, 3.0])), "6 numbers"),
    "non-numeric pose": (_edit_yaml(lambda d: d.update(lidar_pose=[1, 2, 3, "a", 5, 6])), "lidar_pose"),
    "bad vehicle": (_edit_yaml(lambda d: d["vehicles"][12].pop("extent")), "extent"),
    "bad extrinsic": (_edit_yaml(lambda d: d["camera1"].update(extrinsic=[[1, 0], [0, 1]])), "extrinsic"),
    "no cameras": (_edit_yaml(lambda d: [d.pop(f"camera{c}") for c in range(4)]), "camera0"),
    "truncated pcd": (_truncate_pcd, "truncated"),
    "bad pcd header": (_replace_in_pcd(b"SIZE 4 4 4 4", b"SIZE 4 4 4"), "bad PCD header"),
    "pcd without DATA": (_replace_in_pcd(b"DATA binary", b"DATUM binary"), "bad PCD header"),
    "pcd not a pcd": (_write(f"650/{TS}.pcd", b"\x89PNG\r\n\x1a\n\x00\x00\xff\xfe"), "bad PCD header"),
    "missing pcd": (_delete(f"650/{TS}.pcd"), "missing point cloud"),
    "missing image": (_delete(f"650/{TS}_camera2.png"), "missing camera image"),
    "grayscale image": (_image("L", (64, 48)), "wrong shape"),
    "image of other size": (_image("RGB", (32, 48)), "wrong shape"),
    "corrupt image": (_write(f"650/{TS}_camera2.png", b"\x89PNG\r\n\x1a\nnot really"), "cannot decode"),
    "malformed map": (_write(MAP_FILE, "roads: [[1, 2, 3]]\n"), "roads"),
}


@pytest.mark.parametrize("case", list(ERROR_CASES))
def test_format_errors_name_the_file(written, case):
    root, scene, scen = written
    mutate, problem = ERROR_CASES[case]
    path = mutate(scen)
    with pytest.raises(OPV2VFormatError) as err:
        read_scene(root, "train", "000007", TS)
    assert isinstance(err.value, ValueError)
    assert str(path) in str(err.value)
    assert problem in str(err.value)


def test_missing_scenario_and_split(tmp_path):
    with pytest.raises(OPV2VFormatError, match="nope"):
        list_frames(tmp_path, "nope")
    (tmp_path / "train").mkdir()
    with pytest.raises(OPV2VFormatError, match="missing_scenario"):
        read_scene(tmp_path, "train", "missing_scenario", 1)


def test_load_images_false_skips_pngs(written):
    root, scene, scen = written
    for p in scen.glob("*/*.png"):
        p.unlink()
    got = read_scene(root, "train", "000007", TS, load_images=False)
    assert got.agents[0].camera_images.shape == (4, 0, 0, 3)
    assert_scene_equal(got, scene, images=False)


# ------------------------------------------------------------------ frames, dataset, split writer


def test_agent_missing_a_frame_is_skipped(tmp_path, caplog):
    first = make_scene(timestamp=68)
    second = make_scene(seed=1, timestamp=69, agent_ids=(641, 650))
    write_split([first, second], tmp_path, "val")
    assert list_frames(tmp_path, "val") == [("000007", "000068"), ("000007", "000069")]
    with caplog.at_level(logging.WARNING, logger="stamp_deploy.world.opv2v"):
        got = read_scene(tmp_path, "val", "000007", "000069")
    assert "659" in caplog.text and "skipped" in caplog.text
    assert_scene_equal(got, second)


def test_dataset_sequence(tmp_path):
    scenes = [
        make_scene(seed=s, scene_id=sid, timestamp=ts)
        for s, (sid, ts) in enumerate([(3, 70), (3, 68), (11, 5), (2, 1)])
    ]
    assert write_split(scenes, tmp_path, "train") == [
        ("000003", "000070"),
        ("000003", "000068"),
        ("000011", "000005"),
        ("000002", "000001"),
    ]
    ds = OPV2VDataset(tmp_path, "train")
    assert len(ds) == 4
    assert ds.frames == [("000002", "000001"), ("000003", "000068"), ("000003", "000070"), ("000011", "000005")]
    by_key = {(s.scene_id, s.timestamp): s for s in scenes}
    for scene in ds:
        assert_scene_equal(scene, by_key[(scene.scene_id, scene.timestamp)])
    assert ds[-1].scene_id == 11
    assert [s.timestamp for s in ds[1:3]] == [68, 70]
    with pytest.raises(IndexError):
        ds[4]
    with pytest.raises(TypeError):
        ds["0"]
    assert "frames=4" in repr(ds)


def test_write_split_rejects_conflicts(tmp_path):
    a, b = make_scene(seed=0, timestamp=1), make_scene(seed=1, timestamp=2)
    b.road_map = RoadMap(np.zeros((1, 5)), np.zeros((0, 4)), np.zeros((0, 7)))  # same scene_id, other map
    with pytest.raises(ValueError, match="road maps"):
        write_split([a, b], tmp_path, "train")
    assert not (tmp_path / "train").exists()  # checked before anything is written
    with pytest.raises(ValueError, match="timestamp"):
        write_split([a, a], tmp_path / "x", "train")


def test_rewrite_replaces_frame(written):
    root, scene, scen = written
    other = make_scene(seed=5)
    write_scene(other, root, "train")
    assert_scene_equal(read_scene(root, "train", "000007", TS), other)
    assert not [p for p in scen.rglob(".*")]


def test_module_is_torch_free():
    code = "import sys, stamp_deploy.world.opv2v; assert 'torch' not in sys.modules"
    env = dict(os.environ, PYTHONPATH=str(Path(__file__).resolve().parents[1]))
    subprocess.run([sys.executable, "-c", code], check=True, env=env)
