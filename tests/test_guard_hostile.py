"""Hostile messages written against the guard's tests, sent as a member would (signed, its credential naming its
model), through the engine's one receive call: each is refused, and the clean frame beside it is not."""

from __future__ import annotations

import numpy as np
import pytest

from stamp_deploy.cfa.translator import AdapterReverterPair
from stamp_deploy.export.frame import T0, Members, plausible_traffic, random_pack, signed_message, traffic_profile
from stamp_deploy.runtime.engine import Engine
from stamp_deploy.runtime.guard import message_theta, warp_map
from stamp_deploy.spec import FeatureSpec

PROTO = LOCAL = FeatureSpec.square(8, 32, 32.0)
GROUP = "g"
EGO = [0.0] * 6
SENDERS = {"cav-1": "model-a", "cav-2": "model-b", "cav-3": "model-a"}
POSES = {"cav-1": [6.0, 2.0, 0, 0, 10.0, 0], "cav-2": [-4.0, 5.0, 0, 0, -20.0, 0], "cav-3": [3.0, -6.0, 0, 0, 35.0, 0]}


def scene_map(rng: np.random.Generator) -> np.ndarray:
    """A protocol-like map of one scene (C, H, W): every channel its own level and spread, objects as smooth
    bumps on a quiet background, non-negative as a post-ReLU feature is."""
    c, h, w = PROTO.shape
    x = rng.standard_normal((c, h, w)).astype(np.float32)
    for _ in range(3):
        p = np.pad(x, ((0, 0), (1, 1), (1, 1)), mode="edge")
        x = sum(p[:, i : i + h, j : j + w] for i in range(3) for j in range(3)) / 9.0
    x = x / x.std() * rng.uniform(0.8, 1.2)
    level = np.linspace(0.2, 1.6, c, dtype=np.float32)[:, None, None]
    return np.maximum(level + (0.5 + np.arange(c, dtype=np.float32)[:, None, None] / c) * x, 0.0)


def frame_of(own: np.ndarray, rng: np.random.Generator) -> dict:
    """Each sender's clean message (1, C, H, W) float16 of the ego's scene ``own``, seen from its pose."""
    traffic = plausible_traffic(own, [POSES[s] for s in SENDERS], PROTO, rng)
    return {s: traffic[i] for i, s in enumerate(SENDERS)}


@pytest.fixture(scope="module")
def world(tmp_path_factory):
    """A pack whose guard is calibrated on 24 clean frames (and only on them), the members who sign, and one clean frame of a scene the calibration never saw."""
    import torch

    base = tmp_path_factory.mktemp("hostile-guard")
    rng = np.random.default_rng(7)
    frames = []
    for _ in range(24):
        own = scene_map(rng)
        clean = frame_of(own, rng)
        frames.append((own, [(clean[s], POSES[s], SENDERS[s]) for s in SENDERS]))
    profile = traffic_profile([own for own, _ in frames], [f for _, f in frames], PROTO, margin=0.05)
    torch.manual_seed(0)
    pair = AdapterReverterPair(LOCAL, PROTO, hidden=8, blocks=1).eval()
    pack = random_pack(base / "pack", pair, f"{GROUP}--random", GROUP, golden=1, guard=profile)
    members = Members.issue(base / "members", [GROUP], dict(SENDERS))
    own = scene_map(rng)
    past = {s: x for s, (x, _, _) in zip(SENDERS, frames[0][1])}  # an earlier scene's frame, as it was sent
    return {"pack": pack, "members": members, "own": own, "clean": frame_of(own, rng), "past": past}


def receive(world, frame: dict):
    """A fresh ego's reception of ``frame`` ({sender: feature}) sent at T0 from the senders' poses (a fresh ego:
    each test's frame is new to it, never a replay of another's)."""
    m = world["members"]
    ego = Engine(threads=1, clock=lambda: T0)
    ego.load(world["pack"])
    m.trusted_by(ego)
    wires = [signed_message(m.identity(s, GROUP), GROUP, T0, POSES[s], x) for s, x in frame.items()]
    return ego.receive(wires, EGO, now=T0, own_protocol=world["own"][None])


def test_the_clean_frame_is_fused_whole(world):
    r = receive(world, world["clean"])
    assert r.accepted == [0, 1, 2], [v.text for v in r.verdicts]
    assert all(v.guard.agreement is not None and v.guard.registration is not None for v in r.verdicts)


def test_a_constant_added_to_every_channel_is_refused_though_its_detail_is_the_clean_maps(world):
    frame = dict(world["clean"])
    frame["cav-1"] = (frame["cav-1"].astype(np.float32) + 1e4).astype(np.float16)
    r = receive(world, frame)
    assert r.verdicts[0].reason == "guard:atypical" and r.accepted == [1, 2]


def test_one_channel_tilted_with_the_others_damped_to_keep_the_mean_gain_is_refused(world):
    x = world["clean"]["cav-2"].astype(np.float32).copy()
    c = x.shape[1]
    x[0, 3] *= 1e3
    others = [k for k in range(c) if k != 3]
    x[0, others] *= 1e3 ** (-1.0 / (c - 1))  # the mean over channels of the log spread as it was
    frame = dict(world["clean"], **{"cav-2": x.astype(np.float16)})
    r = receive(world, frame)
    assert r.verdicts[1].reason == "guard:atypical" and r.accepted == [0, 2]


def test_a_map_made_constant_where_the_egos_grid_is_is_refused_not_waved_through(world):
    x = world["clean"]["cav-3"].astype(np.float32).copy()
    theta = message_theta(POSES["cav-3"], EGO, PROTO)
    # the sender's cells that land on the ego's grid: warp a map of ones from the ego's frame into the sender's
    _, inside = warp_map(np.ones((1, *PROTO.shape[1:]), np.float32), message_theta(EGO, POSES["cav-3"], PROTO))
    assert inside.mean() > 0.3 and theta.shape == (2, 3)
    x[0][:, inside] = x[0][:, inside].mean(1, keepdims=True)
    frame = dict(world["clean"], **{"cav-3": x.astype(np.float16)})
    r = receive(world, frame)
    v = r.verdicts[2]
    assert not v.accepted and v.reason.startswith("guard:"), v.text
    assert r.accepted == [0, 1]


def test_one_colluder_of_another_model_does_not_lift_the_egos_refusal_of_a_fabricated_map(world):
    fake = world["past"]  # another scene's maps, plausible protocol features each, as each sender saw it
    alone = receive(world, {"cav-1": fake["cav-1"], "cav-3": world["clean"]["cav-3"]})
    assert alone.verdicts[0].reason.startswith("guard:") and alone.accepted == [1]
    # cav-2 (model-b) sends the same fabricated scene: each would witness the other, the ego's own view still refuses
    both = receive(world, {"cav-1": fake["cav-1"], "cav-2": fake["cav-2"], "cav-3": world["clean"]["cav-3"]})
    assert both.verdicts[0].guard.agreement is not None  # the ego sees the map: its own view judges it
    assert all(v.reason in ("guard:agreement", "guard:registration") for v in both.verdicts[:2]), both.verdicts
    assert both.accepted == [2]
