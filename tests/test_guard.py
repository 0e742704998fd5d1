"""The guard against faulty senders: its tests on protocol-like maps, its profile, and its rules."""

from __future__ import annotations

import numpy as np
import pytest

from stamp_deploy.export.frame import traffic_profile
from stamp_deploy.export.guard_profile import plausibility_model
from stamp_deploy.runtime.guard import (
    Floors,
    Guard,
    GuardProfile,
    Scores,
    channel_statistics,
    message_theta,
    open_profile,
    refusal,
    warp_map,
)
from stamp_deploy.spec import FeatureSpec

PROTO = FeatureSpec.square(8, 32, 32.0)
EGO = [0.0] * 6


def smooth_field(rng: np.random.Generator, shape, passes: int = 3) -> np.ndarray:
    """A spatially correlated random map (C, H, W), as BEV features are: white noise blurred by 3x3 means."""
    x = rng.standard_normal(shape).astype(np.float32)
    for _ in range(passes):
        p = np.pad(x, ((0, 0), (1, 1), (1, 1)), mode="edge")
        x = sum(p[:, i : i + shape[1], j : j + shape[2]] for i in range(3) for j in range(3)) / 9.0
    return x / x.std()


def protocol_like(rng: np.random.Generator, shape=PROTO.shape) -> np.ndarray:
    """A protocol-like map: every channel its own level and spread, busier or quieter scenes, non-negative."""
    c = shape[0]
    x = smooth_field(rng, shape) * rng.uniform(0.8, 1.2)
    level = np.linspace(0.2, 1.6, c, dtype=np.float32)[:, None, None]
    return np.maximum(level + (0.5 + np.arange(c, dtype=np.float32)[:, None, None] / c) * x, 0.0)


@pytest.fixture(scope="module")
def plausible():
    """A guard whose plausibility model is fitted on 120 clean maps (its ceiling from 60 held out); no consistency
    floors."""
    rng = np.random.default_rng(0)
    stats = np.stack([channel_statistics(protocol_like(rng))[0] for _ in range(120)])
    model = plausibility_model(stats, np.arange(120) % 2 == 0)
    return Guard(open_profile(PROTO.channels).model_copy(update={"plausibility": model, "min_smoothness": 0.3}))


def test_a_protocol_feature_passes_and_what_is_not_one_is_refused_as_atypical(plausible):
    rng = np.random.default_rng(1)
    clean = [protocol_like(rng) for _ in range(50)]
    assert sum(plausible.judge(x).accepted for x in clean) >= 49  # held-out quantile 0.995 x 1.5
    x = clean[0]
    tilt = x.copy()
    tilt[3] *= 1e3
    tilt[[k for k in range(8) if k != 3]] *= 1e3 ** (-1 / 7)  # the mean over channels of the log spread kept
    for bad in (
        5 * x,  # amplified
        2 * x,  # doubled
        0 * x,  # a dead sensor
        -x,  # its sign flipped
        x + 1e4,  # a constant added: the detail is the clean map's
        x[::-1].copy(),  # its channels permuted
        tilt,
    ):
        assert plausible.judge(bad).reason == "atypical"
    noise = x.mean((1, 2), keepdims=True) + x.std((1, 2), keepdims=True) * rng.standard_normal(x.shape).astype(
        np.float32
    )
    assert plausible.judge(noise).reason == "smoothness"  # the real feature's statistics, no spatial structure
    assert plausible.judge(np.full_like(x, np.nan)).reason == "atypical"


def test_the_rule_applies_every_test_that_can_judge_and_the_witnesses_only_where_the_ego_cannot_see():
    profile = open_profile(4)
    floors = Floors(agreement=0.2, witness=0.3, registration=0.0, texture=-2.0)
    ok = Scores(1.0, 0.5, agreement=0.5, overlap=0.5, witness=0.9, registration=0.1, texture=0.0)
    assert refusal(ok, profile, floors) is None
    # the ego sees the map and disagrees: a witness that vouches for it does not lift the refusal
    assert refusal(Scores(1.0, 0.5, agreement=0.1, overlap=0.5, witness=0.99), profile, floors) == "agreement"
    # the ego sees the map and agrees: a witness that disagrees does not get it refused
    assert refusal(Scores(1.0, 0.5, agreement=0.5, overlap=0.5, witness=-0.5), profile, floors) is None
    # the ego cannot see it (no agreement score): the witnesses judge
    assert refusal(Scores(1.0, 0.5, overlap=0.5, witness=0.1), profile, floors) == "witnesses"
    assert refusal(Scores(1.0, 0.5, overlap=0.5, witness=0.5), profile, floors) is None
    assert refusal(Scores(1.0, 0.5, overlap=0.5, texture=-9.0), profile, floors) == "texture"
    assert refusal(Scores(1.0, 0.5, overlap=0.5, registration=-0.1), profile, floors) == "registration"
    assert refusal(Scores(1.0, 0.5, agreement=float("nan"), overlap=0.5), profile, floors) == "agreement"
    assert refusal(Scores(float("inf"), 0.5), profile, floors) == "atypical"


def test_a_map_that_disagrees_with_the_egos_view_or_lies_out_of_register_is_refused():
    rng = np.random.default_rng(2)
    spec = PROTO
    own = protocol_like(rng)
    poses = [[2.0, -1.0, 0, 0, 5.0, 0], [-3.0, 2.5, 0, 0, -12.0, 0]]

    def seen_from(pose, scene):
        warped, _ = warp_map(scene, message_theta(EGO, pose, spec))  # the ego's scene from the sender's pose
        return (warped + 0.1 * smooth_field(rng, scene.shape)).astype(np.float16)

    frames = []
    for _ in range(60):
        scene = protocol_like(rng)
        frames.append((scene, [(seen_from(p, scene)[None], p, m) for p, m in zip(poses, "ab")]))
    g = Guard(traffic_profile([s for s, _ in frames], [f for _, f in frames], spec, margin=0.05))
    good = seen_from(poses[0], own)
    here = message_theta(poses[0], EGO, spec)
    assert g.judge(good, own, here, "a").accepted
    other = seen_from(poses[0], protocol_like(rng))  # another scene (a replay)
    assert g.judge(other, own, here, "a").reason in ("registration", "agreement")
    moved = np.roll(good, 6, axis=2)  # misregistered by six cells
    assert g.judge(moved, own, here, "a").reason in ("registration", "agreement")
    far = message_theta([58.0, 58.0, 0, 0, 0, 0], EGO, spec)  # almost no overlap: the consistency tests abstain
    j = g.judge(other, own, far, "a")
    assert j.accepted and j.overlap < 0.1 and j.agreement is None and j.registration is None


def test_a_profile_is_a_typed_record_and_a_malformed_one_is_refused_with_the_field_named():
    good = open_profile(4, ["m"]).to_dict()
    assert GuardProfile.from_dict(good) == open_profile(4, ["m"])
    for bad, match in (
        ({**good, "version": 5}, "version 5, .* export the pack again"),
        ({**good, "basis": [[1.0, 0.0, 0.0]]}, "basis: .*4 numbers|rows of 4"),
        ({**good, "min_smoothness": float("nan")}, "finite"),
        ({**good, "extra": 1}, "extra"),
        ({**good, "model_floors": {"m": {"agreement": 0.1}}}, "model_floors.m"),
        ({**good, "plausibility": {**good["plausibility"], "scale": [0.0] * 8}}, "positive"),
    ):
        with pytest.raises(ValueError, match=match):
            GuardProfile.from_dict(bad, "pack x")
    with pytest.raises(ValueError, match="4 channels"):
        Guard(GuardProfile.from_dict(good)).judge(np.zeros((3, 4, 4), np.float32))


def test_a_frame_compares_each_message_with_at_most_max_witnesses():
    from stamp_deploy.runtime.guard import MAX_WITNESSES, _Frame

    rng = np.random.default_rng(3)
    g = Guard(open_profile(PROTO.channels))
    x = protocol_like(rng)
    views = [
        g.view(x, message_theta([float(i), 0.0, 0, 0, 0, 0], EGO, PROTO), f"m{i}") for i in range(MAX_WITNESSES + 4)
    ]
    frame = _Frame(views, [True] * len(views), g.project(x), 0.1)
    assert all(len(frame.witnesses(i)) == MAX_WITNESSES for i in range(len(views)))
    assert frame.witnesses(0) == [1, 2, 3]  # those that overlap it most


def test_the_guards_warp_is_the_fields_warp():
    """The consensus test's numpy warp samples as torch's affine_grid + grid_sample (bilinear, zeros,
    align_corners=False) do with the same theta, which is how the ego's fusion warps."""
    import torch

    from stamp_deploy.geometry.warp import warp_features

    rng = np.random.default_rng(5)
    x = smooth_field(rng, (3, 12, 20))
    spec = FeatureSpec(3, 12, 20, -24.0, -40.0, 24.0, 40.0)
    for pose in ([0.0] * 6, [3.3, -1.7, 0, 0, 17.0, 0], [-9.0, 5.0, 0, 0, -95.0, 0]):
        theta = message_theta(pose, [1.0, 0.5, 0, 0, 4.0, 0], spec)
        mine, covered = warp_map(x, theta)
        torch_warp = warp_features(torch.from_numpy(x[None]), theta[None], (12, 20))[0].numpy()
        assert np.abs(mine - torch_warp).max() < 1e-5
        assert covered.any() and not np.abs(mine[:, ~covered]).max() > 0.5 * np.abs(x).max()


def test_the_registration_correlations_at_every_offset_are_those_of_the_shifted_maps():
    """The spectral correlations of :func:`registration` equal the direct sums over the cells both maps cover, the
    message shifted by each offset (a message covering part of the grid, the ego's view all of it)."""
    from stamp_deploy.runtime.guard import _padded, _shifted_correlations, detail, pooled, spectrum

    rng = np.random.default_rng(5)
    ego = pooled(smooth_field(rng, (4, 64, 64)))  # 32 x 32 pooled cells, as the paper's 64 x 64 grid pools
    h, w = ego.shape[1:]
    everywhere, part = np.ones((h, w), bool), np.ones((h, w), bool)
    part[:, : w // 3] = False
    msg = ego + 0.5 * pooled(smooth_field(rng, (4, 64, 64)))
    c, ok = _shifted_correlations(spectrum(ego, everywhere), spectrum(msg, part), 0.1)

    def full(x, covered):
        out = np.zeros_like(x)
        out[:, covered] = detail(x, covered)
        return out

    d_ego, d_msg = full(ego, everywhere), full(msg, part)
    for dy, dx in ((0, 0), (2, -3), (-6, 6), (4, 0), (-1, 5)):
        moved, cover = np.zeros_like(d_msg), np.zeros_like(part)
        ys, yd = (slice(0, h - dy), slice(dy, h)) if dy >= 0 else (slice(-dy, h), slice(0, h + dy))
        xs, xd = (slice(0, w - dx), slice(dx, w)) if dx >= 0 else (slice(-dx, w), slice(0, w + dx))
        moved[:, yd, xd], cover[yd, xd] = d_msg[:, ys, xs], part[ys, xs]
        joint = everywhere & cover
        direct = (d_ego * moved)[:, joint].sum() / np.sqrt((d_ego**2)[:, joint].sum() * (moved**2)[:, joint].sum())
        at = (dy % _padded((h, w))[0], dx % _padded((h, w))[1])
        assert ok[at] and c[at] == pytest.approx(direct, abs=1e-4)
    assert c[0, 0] == c.max() > 0.5  # the message agrees best where it lies


def test_the_detail_is_each_covered_cell_less_the_mean_of_the_covered_cells_of_its_box():
    """:func:`detail` against its definition, cell by cell, on a map covered in two separate patches (the part of
    the grid it computes on spans both) and on one covered in a corner."""
    from stamp_deploy.runtime.guard import DETAIL_CELLS, POOL, detail

    rng = np.random.default_rng(9)
    x = rng.standard_normal((2, 13, 17)).astype(np.float32)
    half = max(3, DETAIL_CELLS // POOL) // 2
    patches, corner = np.zeros((13, 17), bool), np.zeros((13, 17), bool)
    patches[1:5, 2:6] = patches[8:12, 9:16] = True
    corner[10:, 14:] = True
    for covered in (patches, corner, np.ones((13, 17), bool)):
        want = []
        for r, q in zip(*np.nonzero(covered)):
            box = (slice(max(0, r - half), r + half + 1), slice(max(0, q - half), q + half + 1))
            want.append(x[:, r, q] - x[:, box[0], box[1]][:, covered[box]].mean(1))
        assert np.allclose(detail(x, covered), np.array(want).T, atol=1e-5)


def test_a_float16_message_is_judged_as_its_exact_float32_values():
    """Messages travel as float16; the guard reads every one of the 65536 float16 values as numpy's cast does."""
    from stamp_deploy.runtime.guard import _float32

    every = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16)
    assert np.array_equal(_float32(every).view(np.uint32), every.astype(np.float32).view(np.uint32))
    rng = np.random.default_rng(11)
    x = smooth_field(rng, PROTO.shape).astype(np.float16)
    guard = Guard(open_profile(PROTO.channels))
    here = message_theta([3.0, 1.0, 0, 0, 10.0, 0], EGO, PROTO)
    half, single = guard.view(x, here, "a"), guard.view(x.astype(np.float32), here, "a")
    assert (half.atypicality, half.smoothness) == (single.atypicality, single.smoothness)
    assert np.array_equal(half.warped, single.warped) and np.array_equal(half.covered, single.covered)


def test_a_header_pose_that_is_not_finite_or_far_off_warps_to_nothing():
    """A sample outside the map reads zeros wherever it is, however far or not a number at all: such a message
    covers no cell of the ego's grid, and the consensus tests abstain."""
    rng = np.random.default_rng(12)
    x = smooth_field(rng, (3, 8, 8))
    for bad in (np.nan, np.inf, -np.inf, 1e30):
        theta = np.array([[1.0, 0.0, bad], [0.0, 1.0, 0.0]])
        warped, covered = warp_map(x, theta)
        assert not covered.any() and np.array_equal(warped, np.zeros_like(x))
