"""Motion compensation and pose correction on protocol maps whose truth is known (numpy, no packs)."""

import numpy as np
import pytest

from stamp_deploy.runtime.alignment import Bounds, correct_pose, corrector
from stamp_deploy.runtime.guard import message_theta, warp_map
from stamp_deploy.runtime.motion import (
    BASELINE_S,
    MAX_AGE_S,
    MAX_GAP_S,
    compensate,
    earlier,
    estimate_flow,
    extrapolate,
)
from stamp_deploy.spec import FeatureSpec

SPEC = FeatureSpec(16, 64, 64, -32.0, -32.0, 32.0, 32.0)  # 1 m cells, as the zoo's protocol
EGO = np.zeros(6)


def _blobs(rng, n=40, c=16, size=64):
    """A map of car-sized blobs of random signatures on a weak textured floor, as a protocol feature looks."""
    x = 0.05 * rng.random((c, size, size)).astype(np.float32)
    for _ in range(n):
        i, j = rng.integers(3, size - 6, 2)
        x[:, i : i + 4, j : j + 2] += rng.random((c, 1, 1)).astype(np.float32) + 0.5
    return x


def _car_scene(offset_rows: int):
    """(map, car rows): a floor with static blobs and one car whose front row is ``20 + offset_rows``."""
    rng = np.random.default_rng(3)
    x = _blobs(rng, n=12)
    x[:, 40:60, 40:60] = 0.05  # keep the car's lane clear of the static blobs
    x[:, 10:32, 28:34] = 0.05
    car = np.linspace(1.0, 2.0, 16, dtype=np.float32)[:, None, None]
    x[:, 16 + offset_rows : 21 + offset_rows, 30:32] += car
    return x


def test_a_moving_car_is_followed_and_brought_forward():
    """A car 1 row further every 100 ms (10 m/s): estimated over 200 ms, carried 300 ms further; the static
    blobs stay where they are."""
    prev, cur = _car_scene(0), _car_scene(2)
    flow = estimate_flow(prev, cur, EGO, EGO, SPEC, 0.2)
    assert flow.moving[18:23, 30:32].all()
    assert np.allclose(flow.velocity[:, 18:23, 30:32].mean((1, 2)), (10.0, 0.0), atol=1.0)
    static = np.ones_like(flow.moving)
    static[8:34, 24:38] = False  # far from the car
    assert not flow.moving[static].any()
    ahead = extrapolate(cur, flow, 0.3)
    want = _car_scene(5)
    car_rows = slice(19, 28)
    assert (
        np.abs(ahead[:, car_rows, 30:32] - want[:, car_rows, 30:32]).mean()
        < 0.25 * np.abs(cur[:, car_rows, 30:32] - want[:, car_rows, 30:32]).mean()
    )
    assert np.array_equal(ahead[:, static], cur[:, static])


def test_a_message_is_left_as_it_is_without_a_usable_earlier_one():
    cur = _car_scene(2)
    for previous, at in (
        (None, 1.3),
        ((_car_scene(0), tuple(EGO), 1.0 - MAX_GAP_S - 0.01), 1.3),  # too long ago
        ((_car_scene(0), tuple(EGO), 1.1), 0.9),  # the ego's frame before the capture
        ((_car_scene(0), tuple(EGO), 0.8), 1.0 + MAX_AGE_S + 0.01),  # too old to bring forward
    ):
        moved, flow = compensate(cur, EGO, 1.0, previous, at, SPEC)
        assert flow is None and np.array_equal(moved, cur)
    history = [(None, None, t) for t in (0.6, 0.75, 0.8, 0.9, 1.0, 1.2)]
    assert earlier(history, 1.0)[2] == pytest.approx(1.0 - BASELINE_S)
    assert earlier(history[:1], 1.0) is None


def _scene_map():
    return _blobs(np.random.default_rng(0))


@pytest.mark.parametrize("error", [(1.3, -0.7), (-0.6, 1.8), (0.0, 0.9)])
def test_a_pose_error_is_measured_and_corrected(error):
    """The sender sees what the ego sees, but its header is ``error`` metres off: the correction finds where its
    content lies, below a cell."""
    world = _scene_map()
    true = np.array([3.0, -2.0, 1.8, 0.0, 0.0, 0.0])
    # the sender's map: the ego's view as seen from the sender's true pose
    sent, _ = warp_map(world, message_theta(EGO, true, SPEC))
    claimed = true.copy()
    claimed[:2] += error
    c = correct_pose(sent, claimed, EGO, world, SPEC)
    assert c.applied and c.reason == "corrected"
    assert np.hypot(*(np.array(c.pose[:2]) - true[:2])) < 0.3
    assert np.allclose(c.shift_m, -np.array(error), atol=0.3)


def test_a_message_in_register_or_beyond_the_bound_keeps_its_pose():
    world = _scene_map()
    true = np.array([3.0, -2.0, 1.8, 0.0, 0.0, 0.0])
    sent, _ = warp_map(world, message_theta(EGO, true, SPEC))
    kept = correct_pose(sent, true, EGO, world, SPEC)
    assert kept.reason == "in-register" and kept.pose == tuple(true)
    far = true.copy()
    far[0] += 2.6
    beyond = correct_pose(sent, far, EGO, world, SPEC, Bounds(max_shift_m=2.0))
    assert beyond.reason == "beyond-bound" and beyond.pose == tuple(far) and not beyond.applied
    nothing = correct_pose(sent, [500.0, 0, 0, 0, 0, 0], EGO, world, SPEC)
    assert nothing.reason == "no-overlap"
    with pytest.raises(ValueError, match="shape"):
        corrector(world[:, :32], SPEC)


@pytest.fixture(scope="module")
def vehicle(tmp_path_factory):
    """A real pack on the 64 x 64 protocol grid (random weights, no guard) and two signing members."""
    import torch

    from stamp_deploy.cfa.translator import AdapterReverterPair
    from stamp_deploy.export.frame import Members, random_pack

    base = tmp_path_factory.mktemp("time-and-pose")
    torch.manual_seed(0)
    pair = AdapterReverterPair(SPEC, SPEC, hidden=8, blocks=1).eval()
    pack = random_pack(base / "pack", pair, "g--random", "g", golden=1)
    return {"pack": pack, "members": Members.issue(base / "members", ["g"], {"cav-1": "m", "cav-2": "m"})}


def _engine(vehicle, **kw):
    from stamp_deploy.export.frame import T0
    from stamp_deploy.runtime.engine import Engine

    e = Engine(threads=1, clock=lambda: T0, freshness_s=0.5, **kw)
    e.load(vehicle["pack"])
    vehicle["members"].trusted_by(e)
    return e


def _sent(vehicle, sender, t, pose, x):
    from stamp_deploy.export.frame import signed_message

    return signed_message(vehicle["members"].identity(sender, "g"), "g", t, pose, x[None].astype(np.float16))


def test_the_engine_brings_a_message_forward_from_its_senders_earlier_one(vehicle):
    from stamp_deploy.export.frame import T0

    e = _engine(vehicle)
    first = e.receive([_sent(vehicle, "cav-1", T0, EGO, _car_scene(0))], EGO, now=T0)
    assert first.verdicts[0].compensated_s is None  # nothing earlier from cav-1
    later = _sent(vehicle, "cav-1", T0 + 0.2, EGO, _car_scene(2))
    r = e.receive([later], EGO, now=T0 + 0.5, at=T0 + 0.5)
    v = r.verdicts[0]
    assert v.accepted and v.compensated_s == pytest.approx(0.3) and "brought forward 300 ms" in v.text
    pack = e.for_group("g")
    cur = _car_scene(2).astype(np.float16).astype(np.float32)
    moved, _ = compensate(cur, EGO, T0 + 0.2, e.history_of("g", "cav-1")[0], T0 + 0.5, SPEC)
    want = e.run(pack.name, "reverter_warp", moved[None], message_theta(EGO, EGO, SPEC)[None].astype(np.float32))
    assert np.allclose(r.features, want, atol=1e-5)
    plain = _engine(vehicle, compensate_motion=False)
    plain.receive([_sent(vehicle, "cav-1", T0, EGO, _car_scene(0))], EGO, now=T0)
    assert plain.receive([later], EGO, now=T0 + 0.5, at=T0 + 0.5).verdicts[0].compensated_s is None
    e.forget()
    assert e.history_of("g", "cav-1") == []


def test_the_engine_remembers_a_bounded_history(vehicle):
    from stamp_deploy.export.frame import T0

    e = _engine(vehicle, history=1)
    for k, sender in enumerate(("cav-1", "cav-2")):
        e.receive([_sent(vehicle, sender, T0 + 0.1 * k, EGO, _scene_map())], EGO, now=T0 + 0.1 * k)
    assert e.history_of("g", "cav-1") == [] and len(e.history_of("g", "cav-2")) == 1
    for k in range(5):
        e.receive([_sent(vehicle, "cav-2", T0 + 0.2 + 0.1 * k, EGO, _scene_map())], EGO, now=T0 + 0.2 + 0.1 * k)
    assert [round(t - T0, 1) for _, _, t in e.history_of("g", "cav-2")] == [0.4, 0.5, 0.6]


def test_the_engine_corrects_a_pose_against_the_egos_view_within_its_bound(vehicle):
    from stamp_deploy.export.frame import T0

    world = _scene_map()
    true = np.array([3.0, -2.0, 1.8, 0.0, 0.0, 0.0])
    sent, _ = warp_map(world, message_theta(EGO, true, SPEC))
    claimed, far = true.copy(), true.copy()
    claimed[:2] += (1.2, -0.5)
    far[:2] += (0.0, 2.9)
    e = _engine(vehicle)
    wires = [_sent(vehicle, "cav-1", T0, claimed, sent), _sent(vehicle, "cav-2", T0, far, sent)]
    r = e.receive(wires, EGO, now=T0, own_protocol=world[None])
    near, beyond = r.verdicts
    assert near.correction.applied and np.hypot(*(np.array(near.correction.pose[:2]) - true[:2])) < 0.3
    assert "pose corrected" in near.text
    assert beyond.accepted and beyond.correction.reason == "beyond-bound" and "beyond the bound" in beyond.text
    off = _engine(vehicle, correct_poses=False).receive(wires, EGO, now=T0, own_protocol=world[None])
    assert all(v.correction is None for v in off.verdicts)
