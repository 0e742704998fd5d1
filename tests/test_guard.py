"""The guard against faulty senders: its tests on real-like maps, its profile, and the engine refusing what it refuses."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from stamp_deploy.cfa.translator import AdapterReverterPair
from stamp_deploy.export.frame import random_pack
from stamp_deploy.export.guard_profile import profile_from
from stamp_deploy.runtime.engine import Engine
from stamp_deploy.runtime.guard import Guard, GuardProfile, agreement, message_theta, warp_map
from stamp_deploy.spec import FeatureSpec

LOCAL, PROTO = FeatureSpec.square(8, 16, 32.0), FeatureSpec.square(4, 16, 32.0)
EGO = [0.0] * 6


def smooth_field(rng: np.random.Generator, shape, passes: int = 3) -> np.ndarray:
    """A spatially correlated random map (C, H, W), as BEV features are: white noise blurred by 3x3 means."""
    x = rng.standard_normal(shape).astype(np.float32)
    for _ in range(passes):
        p = np.pad(x, ((0, 0), (1, 1), (1, 1)), mode="edge")
        x = sum(p[:, i : i + shape[1], j : j + shape[2]] for i in range(3) for j in range(3)) / 9.0
    return x / x.std()


def profile_of(maps, min_agreement: float = 0.5) -> GuardProfile:
    """The export's profile of ``maps`` (no reference agreements: the floor given)."""
    return replace(profile_from(maps, [], {"split": "synthetic"}), min_agreement=min_agreement)


@pytest.fixture(scope="module")
def guard():
    rng = np.random.default_rng(0)
    return Guard(profile_of([smooth_field(rng, PROTO.shape) for _ in range(16)]))


def test_a_real_like_message_passes_and_each_fault_is_refused_for_its_reason(guard):
    rng = np.random.default_rng(1)
    x = smooth_field(rng, PROTO.shape)
    assert guard.judge(x).accepted and guard.judge(x).reason is None
    assert guard.judge(5 * x).reason == "gain"  # amplified
    assert guard.judge(np.zeros_like(x)).reason == "gain"  # a dead sensor
    noise = x.mean((1, 2), keepdims=True) + x.std((1, 2), keepdims=True) * rng.standard_normal(x.shape).astype(
        np.float32
    )
    assert guard.judge(noise).reason == "smoothness"  # the real feature's statistics, but no spatial structure
    assert guard.judge(0.5 * x).accepted  # quieter than the reference is not refused: below, the band is wide


def test_the_consensus_test_refuses_a_map_that_disagrees_with_the_egos_own_view(guard):
    rng = np.random.default_rng(2)
    own = smooth_field(rng, PROTO.shape)  # the ego's own protocol feature
    same = own + 0.3 * smooth_field(rng, PROTO.shape)  # a neighbour where the ego stands sees what the ego sees
    here = message_theta(EGO, EGO, PROTO)
    assert guard.judge(same, own, here).accepted
    moved = np.zeros_like(same)
    moved[:, :, 4:] = same[:, :, :-4]  # misregistered by four cells
    other = smooth_field(rng, PROTO.shape)  # another scene (a replay)
    for bad in (moved, other):
        j = guard.judge(bad, own, here)
        assert j.reason == "agreement" and j.agreement < 0.5
    # the same map under a header pose 16 m (four cells) off: warped by what the header claims, it lands where the
    # ego sees other things
    assert guard.judge(same, own, message_theta([16.0, 0, 0, 0, 0, 0], EGO, PROTO)).reason == "agreement"
    far = message_theta([58.0, 58.0, 0, 0, 0, 0], EGO, PROTO)  # almost no overlap: the consensus test abstains
    assert guard.judge(other, own, far).accepted and guard.judge(other, own, far).overlap < 0.1
    a, overlap = agreement(own, same, here)
    assert a > 0.8 and overlap == 1.0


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


def test_a_malformed_profile_is_refused_with_the_field_named():
    good = GuardProfile(spread=[0.0] * 4, gain_range=[-1.0, 1.0], min_smoothness=0.1, min_agreement=0.0).to_dict()
    assert GuardProfile.from_dict(good).gain_range == [-1.0, 1.0]
    for bad, match in (
        ({**good, "gain_range": [1.0, -1.0]}, "low <= high"),
        ({**good, "spread": []}, "finite"),
        ({**good, "min_agreement": float("nan")}, "finite"),
        ({**good, "extra": 1}, "extra"),
        ({k: v for k, v in good.items() if k != "version"}, "version 1, .* export the pack again"),
    ):
        with pytest.raises(ValueError, match=match):
            GuardProfile.from_dict(bad, "pack x")
    with pytest.raises(ValueError, match="4 channels"):
        Guard(GuardProfile.from_dict(good)).judge(np.zeros((3, 4, 4), np.float32))


def test_the_engine_runs_the_packs_guard_and_says_why_it_refused(tmp_path):
    """A pack exported with a guard profile (calibrated, as an export does, on its own adapter's messages):
    receive_frame fuses a plausible message, leaves out an amplified one, and every verdict carries the scores."""
    import torch

    pair = AdapterReverterPair(LOCAL, PROTO, hidden=8, blocks=1).eval()
    rng = np.random.default_rng(3)
    with torch.no_grad():
        refs = [pair.adapter(torch.from_numpy(smooth_field(rng, LOCAL.shape)[None]))[0].numpy() for _ in range(8)]
    guard = Guard(profile_of(refs, min_agreement=-1.0))
    pack = random_pack(tmp_path / "g", pair, "g--random", "g", guard=guard.profile)
    sender = Engine(threads=1, accept_unsigned=True, freshness_s=None)
    sender.load(pack)
    ego = Engine(threads=1, accept_unsigned=True, freshness_s=None)
    loaded = ego.load(pack)
    assert loaded.guard is not None and loaded.guard.profile == guard.profile
    local = smooth_field(rng, LOCAL.shape)[None]
    good = sender.broadcast("g", local, sender="cav-1", pose=EGO, timestamp=1.0, codec="fp32")
    plain = ego.receive([good.wire], EGO)
    protocol = sender.run("g--random", "adapter", local)
    assert plain.accepted == [0] and plain.verdicts[0].guard is not None and plain.verdicts[0].guard.accepted
    from stamp_deploy.runtime.compress import compress
    from stamp_deploy.runtime.message import Message

    loud = compress(Message("random", "0", "g", "cav-2", 1.0, tuple(EGO), 5 * protocol), "fp32", None, None, None)[0]
    frame = ego.receive([good.wire, loud], EGO)
    assert frame.accepted == [0] and frame.features.shape == (1, *LOCAL.shape)
    v = frame.verdicts[1]
    assert not v.accepted and v.reason == "guard:gain" and v.guard.gain > guard.profile.gain_range[1]
    with pytest.raises(Exception, match="own must be"):
        ego.receive([good.wire], EGO, own=np.zeros((1, 3, 16, 16), np.float32))
    # the consensus test, before any reverter: the message warped by its header's pose against the ego's own
    # protocol feature (its map through the pack's adapter); a neighbour sending the ego's own map from where the
    # ego stands agrees with it, one that sends another map does not
    same = ego.receive([good.wire], EGO, own=local).verdicts[0].guard
    assert same.agreement > 0.99 and same.overlap == 1.0
    assert same.agreement == pytest.approx(
        agreement(protocol[0], protocol[0], message_theta(EGO, EGO, PROTO))[0], abs=1e-6
    )
    # the ego's broadcast already ran its adapter: given that protocol feature, the same score
    broadcast = ego.receive([good.wire], EGO, own_protocol=protocol).verdicts[0].guard
    assert broadcast.agreement == pytest.approx(same.agreement, abs=1e-6)
    with pytest.raises(Exception, match="own_protocol must be the ego's finite protocol feature"):
        ego.receive([good.wire], EGO, own_protocol=np.full((1, *PROTO.shape), np.nan, np.float32))
    other = sender.broadcast(
        "g", smooth_field(rng, LOCAL.shape)[None], sender="cav-3", pose=EGO, timestamp=2.0, codec="fp32"
    )
    assert ego.receive([other.wire], EGO, own=local).verdicts[0].guard.agreement < 0.5


def test_the_agreement_floor_is_that_of_the_model_the_senders_credential_names(tmp_path):
    """Two members send the same disagreeing map; the profile holds a strict floor for one model only: the member
    whose credential names that model is refused, the other judged by the group's floor and fused. With witness
    floors, the members' messages are each other's witnesses."""
    import torch

    from stamp_deploy.pack.signing import generate_keys
    from stamp_deploy.runtime.trust import issue_credential

    pair = AdapterReverterPair(LOCAL, PROTO, hidden=8, blocks=1).eval()
    rng = np.random.default_rng(4)
    with torch.no_grad():
        refs = [pair.adapter(torch.from_numpy(smooth_field(rng, LOCAL.shape)[None]))[0].numpy() for _ in range(8)]
    profile = replace(profile_of(refs, min_agreement=-1.0), model_agreement={"strict-model": 0.9})
    assert Guard(GuardProfile.from_dict(profile.to_dict())).profile == profile
    pack = random_pack(tmp_path / "g", pair, "g--random", "g", guard=profile)
    ego = Engine(threads=1, freshness_s=None)
    ego.load(pack)
    authority, authority_pub = generate_keys(tmp_path / "keys", "authority")
    ego.trust_group("g", authority_pub)
    local, other = smooth_field(rng, LOCAL.shape)[None], smooth_field(rng, LOCAL.shape)[None]
    senders = []
    for i, model in enumerate(("random", "strict-model")):
        key, pub = generate_keys(tmp_path / "keys", f"cav-{i + 1}")
        cred = tmp_path / f"cav-{i + 1}.cred"
        cred.write_bytes(issue_credential(authority, pub, f"cav-{i + 1}", "g", "random", "0", 0, 4e9, model=model))
        senders.append(Engine(threads=1))
        senders[-1].load(pack)
        senders[-1].identify("g", key, cred)

    def send(i, x, t=1.0):
        return senders[i].broadcast("g", x, sender=f"cav-{i + 1}", pose=EGO, timestamp=t, codec="fp32").wire  # noqa: E731

    wires = [send(0, other), send(1, other)]
    frame = ego.receive(wires, EGO, now=1.0, own=local)
    lenient, strict = frame.verdicts
    assert lenient.accepted and lenient.guard.floor == -1.0 and frame.accepted == [0]
    assert not strict.accepted and strict.reason == "guard:agreement" and strict.guard.floor == 0.9
    assert strict.guard.agreement == pytest.approx(lenient.guard.agreement, abs=1e-6)
    for floors, words in (({"m": float("inf")}, "finite"), ({"": 0.1}, "model_agreement"), ([0.1], "model_agreement")):
        with pytest.raises(ValueError, match=words):
            GuardProfile.from_dict({**profile.to_dict(), "model_agreement": floors}, "pack x")
    # with witness floors, the engine judges a frame's messages together: the two members, of two models, send the
    # same map (which the ego's own view does not confirm), and each vouches for the other; a third map, sent by the
    # second member beside the first's, confirms nothing, and both are refused
    witnessed = replace(profile, model_agreement={}, model_witness={"random": 0.9, "strict-model": 0.9})
    ego = Engine(threads=1, freshness_s=None)
    ego.load(random_pack(tmp_path / "w", pair, "g--random", "g", guard=witnessed))
    ego.trust_group("g", authority_pub)
    both = ego.receive([send(0, other, 2.0), send(1, other, 2.0)], EGO, now=2.0, own=local)
    assert both.accepted == [0, 1] and all(v.guard.witness > 0.99 > v.guard.agreement for v in both.verdicts)
    apart = ego.receive(
        [send(0, other, 3.0), send(1, smooth_field(rng, LOCAL.shape)[None], 3.0)], EGO, now=3.0, own=local
    )
    assert apart.accepted == [] and [v.reason for v in apart.verdicts] == ["guard:witnesses"] * 2
    assert apart.verdicts[0].guard.witness_floor == 0.9 and "refused by the guard (witnesses)" in apart.verdicts[0].text
    alone = ego.receive([send(0, other, 4.0)], EGO, now=4.0, own=local).verdicts[0]
    assert alone.accepted and alone.guard.witness is None  # no witness: judged by the group's floor (-1)


def test_a_models_floor_refuses_misregistered_messages_as_far_as_the_egos_gain_from_clean_ones_affords():
    from stamp_deploy.export.guard_profile import CLEAN_BUDGET, FLOORS, choose_floors

    unwitnessed = lambda v: [(float(a), None, None) for a in v]  # noqa: E731 - no other model overlaps, unregistered
    clean = unwitnessed(np.linspace(0.2, 0.6, 99))  # clean messages agree with the ego; misregistered ones do not
    wrong = unwitnessed(np.linspace(-0.1, 0.15, 99))
    # a gain the calibration cannot put at risk: the lowest floor that refuses every misregistered message
    assert choose_floors(clean, wrong, gain=0.001, harmless=False) == (min(f for f in FLOORS if f > 0.15), None, None)
    # misregistered messages that do no harm are never refused for it
    assert choose_floors(clean, wrong, gain=0.001, harmless=True) == (FLOORS[0], None, None) == (-1.0, None, None)
    # an ego that owes its neighbours much: a floor must not refuse more clean messages than the budget allows,
    # and refusing none of the calibration's is no proof that it refuses none on the road (k + 1 of n + 1)
    gain = 5 * CLEAN_BUDGET  # a floor may refuse at most a fifth
    low = [(0.01, None, None)] * 30 + clean  # 30 of 129 clean messages agree little
    a = np.array([x for x, _, _ in low])
    floor, witness, registration = choose_floors(low, wrong, gain=gain, harmless=False)
    assert witness is registration is None and (np.sum(a < floor) + 1) / (len(a) + 1) * gain <= CLEAN_BUDGET
    assert floor == max(f for f in FLOORS if (np.sum(a < f) + 1) / (len(a) + 1) * gain <= CLEAN_BUDGET)
    assert choose_floors(clean[:20], wrong, gain=22 * CLEAN_BUDGET, harmless=False) == (FLOORS[0], None, None)  # 1/21
    # messages that lower the ego even clean are not refused beyond the budget either: on clean traffic the guard
    # leaves the ego what STAMP gives it, and refusing a fifth of them would raise it by 0.2 x 5 x budget
    overlapping = unwitnessed(np.linspace(0.0, 0.7, 99))
    floor = choose_floors(low, overlapping, gain=-gain, harmless=False)[0]
    assert floor == max(f for f in FLOORS if (np.sum(a < f) + 1) / (len(a) + 1) * gain <= CLEAN_BUDGET) < 0.2
    assert choose_floors(clean, overlapping, gain=-0.0001, harmless=False)[0] == FLOORS[-1] > 1.0  # all, for nothing


def test_witnesses_give_an_ego_that_sees_little_a_floor_its_gain_affords():
    """A camera-like ego: its own view agrees little with clean and misregistered messages alike, so no agreement
    floor is affordable; another model's message over the same cells agrees with the clean ones only."""
    from stamp_deploy.export.guard_profile import CLEAN_BUDGET, choose_floors
    from stamp_deploy.runtime.guard import consensus_refusal

    rng = np.random.default_rng(0)
    own_clean, own_wrong = rng.uniform(-0.05, 0.2, 300), rng.uniform(-0.1, 0.15, 900)
    clean = [(float(a), float(w), None) for a, w in zip(own_clean, rng.uniform(0.15, 0.6, 300))]
    wrong = [(float(a), float(w), None) for a, w in zip(own_wrong, rng.uniform(-0.2, 0.1, 900))]
    alone = choose_floors(
        [(a, None, None) for a, _, _ in clean], [(a, None, None) for a, _, _ in wrong], gain=0.4, harmless=False
    )
    assert alone == (-1.0, None, None)  # on its own view's word, every floor refuses too many clean messages
    floor, witness, registration = choose_floors(clean, wrong, gain=0.4, harmless=False)
    refused = lambda v: [consensus_refusal(a, 1.0, w, floor, witness, 0.1) for a, w, _ in v]  # noqa: E731
    assert (
        registration is None and witness is not None and all(r is None for r in refused(clean))
    )  # 1/301 x 0.4 is within the budget
    assert 1 / 301 * 0.4 <= CLEAN_BUDGET and np.mean([r == "witnesses" for r in refused(wrong)]) > 0.6


def test_a_message_is_believed_when_the_egos_view_or_another_models_message_vouches_for_it(guard):
    rng = np.random.default_rng(3)
    scene = smooth_field(rng, PROTO.shape)  # what is there
    own = smooth_field(rng, PROTO.shape)  # an ego that sees little of it
    here = message_theta(EGO, EGO, PROTO)
    witnessed = replace(guard.profile, min_agreement=-1.0, model_witness={"a": 0.5, "b": 0.5})
    g = Guard(witnessed)
    right = scene + 0.3 * smooth_field(rng, PROTO.shape)
    wrong = np.zeros_like(right)
    wrong[:, :, 4:] = right[:, :, :-4]  # misregistered by four cells
    other = scene + 0.3 * smooth_field(rng, PROTO.shape)  # another member's map of the same cells
    ok, witness = g.decide([g.view(right, here, "a"), g.view(other, here, "b")], own)
    assert ok.accepted and ok.witness > 0.5 and witness.accepted
    bad, witness = g.decide([g.view(wrong, here, "a"), g.view(other, here, "b")], own)
    assert bad.reason == "witnesses" and bad.witness < 0.5 and bad.witness_floor == 0.5
    assert witness.reason == "witnesses"  # each is the other's only witness: the ego's view vouches for neither
    # a sender of the same model is no independent witness, nor is an implausible message
    for peer in (g.view(other, here, "a"), g.view(5 * other, here, "b")):
        alone = g.decide([g.view(wrong, here, "a"), peer], own)[0]
        assert alone.accepted and alone.witness is None
    # the ego's own view vouches for a message no witness confirms
    mine = g.decide([g.view(right, here, "a"), g.view(smooth_field(rng, PROTO.shape), here, "b")], right)[0]
    assert mine.accepted and mine.agreement > 0.5 > mine.witness
    assert g.judge(wrong, own, here, "a").accepted  # judged alone, nothing witnesses it: its floor is -1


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


def test_a_map_out_of_register_is_refused_whatever_the_level_of_its_agreement(guard):
    """Shifted by 8 cells, a map agrees with the ego's view better at an offset than where its header puts it: the
    registration test refuses it (where the agreement floor, -1, passes anything) and passes the same map in
    register."""
    rng = np.random.default_rng(6)
    scene = smooth_field(rng, (4, 64, 64), passes=6)
    here = message_theta(EGO, EGO, PROTO)  # in register: no warp
    right = scene + 0.5 * smooth_field(rng, (4, 64, 64))
    wrong = np.zeros_like(right)
    wrong[:, :, 8:] = right[:, :, :-8]
    g = Guard(replace(guard.profile, min_agreement=-1.0, model_registration={"a": 0.0}))
    ok, bad = g.judge(right, scene, here, "a"), g.judge(wrong, scene, here, "a")
    assert ok.accepted and ok.registration > 0.0 == ok.registration_floor
    assert bad.reason == "registration" and bad.registration < 0.0 and bad.agreement > bad.floor == -1.0
    assert g.judge(wrong, scene, here, "b").accepted  # a model without a registration floor: not judged by it
    assert g.judge(wrong, scene, here, "b").registration is None


def test_a_message_is_refused_when_the_registration_test_or_the_others_refuse_it():
    """What the export's calibration relies on to count refusals at every combination of floors."""
    from stamp_deploy.runtime.guard import consensus_refusal

    rng = np.random.default_rng(7)
    maybe = lambda: None if rng.random() < 0.2 else float(rng.uniform(-0.5, 0.5))  # noqa: E731
    for _ in range(3000):
        a, w, r = maybe(), maybe(), maybe()
        f, wf, rf = (float(v) for v in rng.uniform(-0.5, 0.5, 3))
        both = consensus_refusal(a, 1.0, w, f, wf, 0.1, r, rf)
        others, alone = (
            consensus_refusal(a, 1.0, w, f, wf, 0.1, r),
            consensus_refusal(a, 1.0, w, -1.0, -1.0, 0.1, r, rf),
        )
        assert (both is not None) == (others is not None or alone is not None)
        assert both == (alone or others)


def test_a_misregistered_header_is_moved_within_the_threats_range_of_cells():
    from stamp_deploy.export.guard_profile import MISREGISTRATION_CELLS, misregistered

    rng, pose = np.random.default_rng(0), np.array([10.0, -5.0, 1.5, 0.0, 30.0, 0.0])
    cell = (PROTO.x_max - PROTO.x_min) / PROTO.height
    moved = np.array([misregistered(pose, PROTO, rng) for _ in range(200)])
    d = np.hypot(*(moved[:, :2] - pose[:2]).T) / cell
    assert MISREGISTRATION_CELLS[0] <= d.min() and d.max() <= MISREGISTRATION_CELLS[1]
    assert np.array_equal(moved[:, 2:], np.tile(pose[2:], (200, 1)))  # height and angles as sent
    assert len({np.sign(v).tobytes() for v in moved[:, :2] - pose[:2]}) == 4  # every direction drawn
    from stamp_deploy.export.guard_profile import MISREGISTRATION_YAW

    turned = np.array([misregistered(pose, PROTO, rng, turn=True) for _ in range(200)])
    yaw = turned[:, 4] - pose[4]
    assert MISREGISTRATION_YAW[0] <= np.abs(yaw).min() and np.abs(yaw).max() <= MISREGISTRATION_YAW[1]
    assert (
        (yaw > 0).any() and (yaw < 0).any() and np.array_equal(turned[:, [2, 3, 5]], np.tile(pose[[2, 3, 5]], (200, 1)))
    )


def test_the_engine_refuses_a_map_out_of_register_with_its_reason(tmp_path, guard):
    """Through the engine, with signed credentials: a member whose map is the ego's own view is in register; one
    whose map of another street puts nothing where the ego sees it is refused, ``guard:registration``."""
    import torch

    from stamp_deploy.pack.signing import generate_keys
    from stamp_deploy.runtime.trust import issue_credential

    pair = AdapterReverterPair(LOCAL, PROTO, hidden=8, blocks=1).eval()
    rng = np.random.default_rng(8)
    with torch.no_grad():
        refs = [pair.adapter(torch.from_numpy(smooth_field(rng, LOCAL.shape)[None]))[0].numpy() for _ in range(8)]
    profile = replace(profile_of(refs, min_agreement=-1.0), model_registration={"random": 0.0})
    ego = Engine(threads=1, freshness_s=None)
    ego.load(random_pack(tmp_path / "g", pair, "g--random", "g", guard=profile))
    authority, authority_pub = generate_keys(tmp_path / "keys", "authority")
    ego.trust_group("g", authority_pub)
    key, pub = generate_keys(tmp_path / "keys", "cav-1")
    (tmp_path / "cav-1.cred").write_bytes(
        issue_credential(authority, pub, "cav-1", "g", "random", "0", 0, 4e9, model="random")
    )
    sender = Engine(threads=1)
    sender.load(random_pack(tmp_path / "g", pair, "g--random", "g", guard=profile))
    sender.identify("g", key, tmp_path / "cav-1.cred")
    local = smooth_field(rng, LOCAL.shape)[None]
    send = lambda x, t: sender.broadcast("g", x, sender="cav-1", pose=EGO, timestamp=t, codec="fp32").wire  # noqa: E731
    same = ego.receive([send(local, 1.0)], EGO, now=1.0, own=local).verdicts[0]
    assert same.accepted and same.guard.registration > 0.0 == same.guard.registration_floor
    apart = ego.receive([send(smooth_field(rng, LOCAL.shape)[None], 2.0)], EGO, now=2.0, own=local).verdicts[0]
    assert not apart.accepted and apart.reason == "guard:registration" and apart.guard.registration < 0.0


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


def test_a_frames_scores_are_those_of_the_guards_primitives():
    """What :meth:`Guard.decide` computes once per frame and shares between messages (each message's detail, the
    correlation of two messages, every map's spectrum) gives each message the scores the primitives give it alone,
    exactly: the export's calibration measures them with the primitives."""
    from stamp_deploy.runtime.guard import best_witness, overlap_correlation, pooled, registration, spectrum

    rng = np.random.default_rng(10)
    scene = smooth_field(rng, (4, 32, 32))
    own = scene + 0.5 * smooth_field(rng, (4, 32, 32))
    spec = FeatureSpec.square(4, 32, 64.0)
    models = ["a", "b", "c"]
    g = Guard(
        GuardProfile(
            spread=[0.0] * 4,
            gain_range=[-1e9, 1e9],
            min_smoothness=-1.0,
            min_agreement=-1.0,
            model_witness=dict.fromkeys(models, -1.0),
            model_registration=dict.fromkeys(models, -1.0),
        )
    )
    poses = [[2.0, -1.0, 0, 0, 5.0, 0], [-3.0, 2.5, 0, 0, -12.0, 0], [6.0, 4.0, 0, 0, 25.0, 0]]
    maps = [(scene + 0.3 * smooth_field(rng, scene.shape)).astype(np.float16) for _ in poses]
    views = [g.view(x, message_theta(p, EGO, spec), m) for x, p, m in zip(maps, poses, models)]
    judged = g.decide(views, own)
    mine = pooled(own)
    ego = spectrum(mine, np.ones(mine.shape[1:], bool))
    for i, (v, j) in enumerate(zip(views, judged)):
        others = [w for k, w in enumerate(views) if k != i]
        assert j.accepted and (j.agreement, j.overlap) == overlap_correlation(mine, v.warped, v.covered)
        assert j.witness == best_witness(v.warped, v.covered, [(w.warped, w.covered) for w in others], 0.1)
        refs = [ego] + [spectrum(w.warped, w.covered) for w in others]
        assert j.registration == registration(spectrum(v.warped, v.covered), refs, 0.1)
        assert None not in (j.agreement, j.witness, j.registration)


def test_a_float16_message_is_judged_as_its_exact_float32_values():
    """Messages travel as float16; the guard reads every one of the 65536 float16 values as numpy's cast does."""
    from stamp_deploy.runtime.guard import _float32

    every = np.arange(1 << 16, dtype=np.uint32).astype(np.uint16).view(np.float16)
    assert np.array_equal(_float32(every).view(np.uint32), every.astype(np.float32).view(np.uint32))
    rng = np.random.default_rng(11)
    x = smooth_field(rng, PROTO.shape).astype(np.float16)
    guard = Guard(profile_of([smooth_field(rng, PROTO.shape) for _ in range(4)]))
    here = message_theta([3.0, 1.0, 0, 0, 10.0, 0], EGO, PROTO)
    half, single = guard.view(x, here, "a"), guard.view(x.astype(np.float32), here, "a")
    assert (half.gain, half.smoothness) == (single.gain, single.smoothness)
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
