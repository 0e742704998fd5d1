"""``stamp bench frame``: what one vehicle pays per frame, stage by stage, against 100 ms and the compute floor.

The whole per-frame path of an ego at the paper's shapes (local 256x64x64,
protocol 64x128x128, random weights), through the engine's own code
(:class:`stamp_deploy.runtime.engine.Engine`) on real packs, real credentials
and a real agent pack in a temporary folder:

* the ego's broadcast in each of its groups: ``adapter`` (its local map into the
  protocol space, ``Engine.run``), ``encode`` (the fp16 message) and ``sign``
  (its signed envelope, with the credential ``Engine.identify`` holds);
* for K received messages, signed by K members with their own credentials:
  ``verify`` (envelope, credential and signature), ``decode``, ``guard`` (the
  pack's guard over the group's messages, every test running: the messages are
  the ego's own protocol map as each sender sees it, slightly noised, from two
  models, so they are plausible, overlap the ego's view and witness each other),
  ``reverter`` and ``warp`` (each group's ``reverter_warp`` in one batched call;
  ``warp`` is that call less the reverter alone at the same batch);
* ``receive``: the one ``Engine.receive`` call that does all of that, timed as a
  whole with freshness and replay checks on; ``rest`` is what it costs beyond its
  stages timed one by one (the frame's own checks and copies; within the noise
  it may come out negative);
* ``fuse_decode``: the agent pack's fusion layer and decoder on the ego's map and
  the K received (``Engine.fuse_decode``). The agent is zoo-style at the local
  shape: a pyramid fusion with levels of C/4, C/2 and C channels (at 256
  channels 64, 128 and 256, as HEAL's pyramid fusion) and the zoo's detection
  head, random weights, exported by the agent exporter.

Every timed run is a frame the engine has not seen, stage after stage as a
vehicle runs them (the stages on one frame, the whole ``receive`` on the next),
not one stage repeated on the same data, which would run on warm caches; the
stages' features are checked to be the receive's.

total = adapter + encode + sign + receive + fuse_decode, against the 100 ms of a
10 Hz frame and against the compute floor: the convolution FLOPs (transposed
ones included) of the adapters, K reverters, the fusion layer and the decoder
over the fp32 matrix-product rate measured in the same run. The guard's time per
message is compared with the reverter's. K = 1, 2, 4, 8 in one group and spread
over two; an ego in two groups broadcasts in both (two adapters).
"""

from __future__ import annotations

import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from types import SimpleNamespace
from typing import Callable, Sequence

import numpy as np

from ..spec import FeatureSpec

__all__ = [
    "KS",
    "STAGES",
    "FRAME_MS",
    "MODELS",
    "random_pack",
    "random_packs",
    "random_agent",
    "random_agent_pack",
    "sender_poses",
    "sender_model",
    "plausible_traffic",
    "traffic_profile",
    "Members",
    "frame_bench",
    "draw_frame",
]

KS = (1, 2, 4, 8)
STAGES = ("adapter", "encode", "sign", "verify", "decode", "guard", "reverter", "warp", "fuse_decode")
RECEIVE_STAGES = ("verify", "decode", "guard", "alignment", "reverter", "warp")  # Engine.receive's, timed one by one
FRAME_MS = 100.0  # a 10 Hz frame
MODELS = ("model-a", "model-b")  # the models the senders' credentials name
PROTOCOL = ("random", "0")  # what random_pack's manifests say
T0 = 1_800_000_000.0  # the bench's clock: the first frame's time, seconds since the epoch
_ZERO = "0" * 64
_DAY = 86400.0
_WARMUP = 2  # untimed frames before the timed ones


def random_pack(out_dir: Path, pair, name: str, group: str, golden: int = 2, guard=None) -> Path:
    """A real, verifiable pack of ``pair`` (an AdapterReverterPair with random weights, for benchmarks): golden
    samples on random inputs, identities saying ``random`` (no zoo model behind it); ``guard``: a GuardProfile to
    record (default none)."""
    return random_packs(out_dir.parent, pair, {group: (out_dir, name)}, golden, guard)[group]


def random_packs(work: Path, pair, packs: dict, golden: int = 2, guard=None) -> dict:
    """:func:`random_pack` for several groups at once, exported once: ``packs`` maps each group to (its pack's
    folder, its name); returns ``{group: folder}``. ``work``: where the pair's weights are saved."""
    import torch

    from ..models.train import save_weights
    from .make import FittedPair, export_pair, golden_outputs
    from .write import write_pack

    fit_dir = Path(work) / f"{next(iter(packs.values()))[1]}.fit"
    fit_dir.mkdir(parents=True, exist_ok=True)
    save_weights(pair, fit_dir / "pair.safetensors")
    rng = torch.Generator().manual_seed(0)
    x_l = torch.randn(golden, *pair.local.shape, generator=rng)
    x_p = torch.randn(golden, *pair.protocol.shape, generator=rng)
    made = export_pair(pair.eval(), golden_outputs(pair, x_l, x_p), "random")
    if guard is not None:
        made.guard = guard.to_dict()
    card = SimpleNamespace(name="random", protocol={"id": PROTOCOL[0], "version": PROTOCOL[1], "weights_sha256": _ZERO})
    fit = {"agent": {"ref": "random", "sha256": _ZERO}, "recipe": {}, "validation": {}, "wall_s": {}, "data": {}}
    agent = SimpleNamespace(feature_spec=pair.local, main_metric="none", task=None)
    loaded = FittedPair(fit_dir, fit, card, agent, SimpleNamespace(feature_spec=pair.protocol), pair)
    for group, (out_dir, name) in packs.items():
        write_pack(out_dir, loaded, made, name, group)
    return {group: out_dir for group, (out_dir, _) in packs.items()}


def random_agent(local: FeatureSpec):
    """A zoo-style agent model at ``local``'s shape (random weights): a pyramid fusion with levels of C/4, C/2 and C
    channels (the zoo's depths) and the zoo's detection head; no encoder (its features come from the receive)."""
    from torch import nn

    from ..models.agent import AgentModel
    from ..models.fusion import PyramidFusion
    from ..models.heads import DetectionHead

    c = local.channels
    fusion = PyramidFusion(c, level_channels=(max(c // 4, 4), max(c // 2, 4), c), level_blocks=(1, 1, 2))
    return AgentModel(
        "random-pyramid-det", "lidar", "detection", local, nn.Identity(), fusion, DetectionHead(local)
    ).eval()


def random_agent_pack(out_dir: Path, agent, name: str = "random-pyramid-det") -> Path:
    """A real agent pack of ``agent`` (an AgentModel with ``fusion`` and ``head``) by the agent exporter
    (:mod:`stamp_deploy.export.agent_pack`): checked against torch on golden samples of random features (three
    agents, and the ego alone, as after warping: a neighbour's uncovered third zero)."""
    import torch

    from ..pack.io import AGENT_INPUT, AGENTS_AXIS
    from .agent_pack import AgentGraph, FusionDecoder, check_agent_graph, write_agent_pack
    from .onnx_graph import export_module

    spec = agent.feature_spec
    rng = np.random.default_rng(0)
    scene = rng.standard_normal((3, *spec.shape), dtype=np.float32)
    scene[1:, :, : spec.height // 3] = 0
    inputs = [scene, scene[:1]]
    with torch.no_grad():
        names = list(agent.decode(agent.fusion(torch.from_numpy(scene), None)))
        graph = export_module(
            FusionDecoder(agent, names),
            torch.from_numpy(scene),
            AGENT_INPUT,
            names,
            axis=AGENTS_AXIS.name,
            max_axis=AGENTS_AXIS.max,
        )
        golden = {}
        for i, x in enumerate(inputs):
            out = agent.decode(agent.fusion(torch.from_numpy(x), None))
            golden[f"sample{i}.{AGENT_INPUT}"] = x
            golden.update({f"sample{i}.{k}": out[k].numpy() for k in names})
    made = AgentGraph(graph, graph.SerializeToString(), names, golden, len(inputs), "random")
    check_agent_graph(made, "random")
    write_agent_pack(out_dir, name, "random", agent, made)
    return out_dir


# --------------------------------------------------------------------------- the traffic of a frame


def sender_poses(n: int, rng: np.random.Generator, near: float = 5.0, far: float = 40.0) -> list[list[float]]:
    """``n`` senders' poses around an ego at the origin: ``near`` to ``far`` metres away in every direction, each
    turned its own way."""
    out = []
    for i in range(n):
        r = near + (far - near) * i / max(n - 1, 1)
        a = rng.uniform(-np.pi, np.pi)
        out.append([r * np.cos(a), r * np.sin(a), 0.0, 0.0, float(rng.uniform(-180, 180)), 0.0])
    return out


def sender_model(i: int) -> str:
    """The model sender ``i`` runs: a, b, b, a, a, b, ...: both models among the first two senders, and in each of
    two groups when senders alternate between them."""
    return MODELS[(i + i // 2) % 2]


def plausible_traffic(
    own_protocol: np.ndarray,
    poses: Sequence[Sequence[float]],
    spec: FeatureSpec,
    rng: np.random.Generator,
    noise: float = 0.05,
    ego: Sequence[float] = (0.0,) * 6,
) -> np.ndarray:
    """(N, 1, C, H, W) float16: the ego's own protocol map ``own_protocol`` (C, H, W) as a sender at each of
    ``poses`` sees it (warped into the sender's frame; zero beyond the ego's grid), plus white noise of ``noise``
    times each channel's spread: messages the guard finds plausible, agreeing with the ego's view, in register and
    witnessing each other, so that every test of the guard runs on them."""
    from ..runtime.guard import message_theta, warp_map

    own = np.asarray(own_protocol, np.float32)
    scale = own.std((1, 2), keepdims=True)
    out = np.empty((len(poses), 1, *own.shape), np.float16)
    for i, pose in enumerate(poses):
        seen, _ = warp_map(own, message_theta(ego, pose, spec))  # the ego's map in the sender's frame
        out[i, 0] = seen + noise * scale * rng.standard_normal(own.shape, dtype=np.float32)
    return out


def traffic_profile(
    own_protocol: np.ndarray,
    frames: Sequence[Sequence[tuple]],
    spec: FeatureSpec,
    margin: float = 0.1,
    ego: Sequence[float] = (0.0,) * 6,
):
    """A GuardProfile that lets ``frames`` through with ``margin``: each frame a list of (feature (1, C, H, W),
    pose, model) as one group's pack judges them together, against the ego's ``own_protocol`` (C, H, W), or a
    list of one such map per frame. The plausibility model and the basis are the messages'
    own (:func:`~.guard_profile.plausibility_model`, fitted on every other message, its ceiling at least the
    highest atypicality among them all times 1 + ``margin``); every floor is the lowest score the guard gives them
    less ``margin``, for each model its own, so that every test runs."""
    from ..runtime.guard import (
        PROFILE_VERSION,
        Floors,
        Guard,
        GuardProfile,
        Whitening,
        channel_statistics,
        message_theta,
        open_profile,
    )
    from .guard_profile import basis_of, plausibility_model

    feats = [np.asarray(f, np.float32)[0] for frame in frames for f, _, _ in frame]
    stats = [channel_statistics(f) for f in feats]
    draft = plausibility_model(np.stack([st for st, _ in stats]), np.arange(len(stats)) % 2 == 0)
    ceiling = max(draft.max_atypicality, max(Whitening(draft)(st) for st, _ in stats) * (1 + margin) + margin)
    base = dict(
        version=PROFILE_VERSION,
        plausibility=draft.model_copy(update={"max_atypicality": ceiling}),
        min_smoothness=min(sm for _, sm in stats) - margin,
        basis=basis_of(feats),
        min_overlap=0.1,
    )
    probe = Guard(GuardProfile(**base, floors=open_profile(1).floors))
    mines = own_protocol if isinstance(own_protocol, (list, tuple)) else [own_protocol] * len(frames)
    scores: dict = {}
    for mine, frame in zip(mines, frames):
        mine = np.asarray(mine, np.float32)
        views = [
            probe.view(np.asarray(f, np.float32)[0], message_theta(pose, ego, spec), model) for f, pose, model in frame
        ]
        for (_, _, model), sc in zip(frame, probe.scores(views, mine)):
            for test in ("agreement", "witness", "registration", "texture"):
                value = getattr(sc, test)
                if value is not None:
                    scores.setdefault((test, model), []).append(value)
                    scores.setdefault(test, []).append(value)
    lowest = probe.profile.floors

    def floors(model=None) -> Floors:
        key = (lambda t: t) if model is None else (lambda t: (t, model))
        return Floors(
            **{
                t: float(min(scores[key(t)])) - margin if scores.get(key(t)) else getattr(lowest, t)
                for t in ("agreement", "witness", "registration", "texture")
            }
        )

    return GuardProfile(
        **base,
        floors=floors(),
        model_floors={m: floors(m) for m in MODELS},
        calibration={
            "source": "the bench's own traffic (stamp_deploy.export.frame.traffic_profile)",
            "messages": len(feats),
            "margin": margin,
        },
    )


@dataclass
class Members:
    """A group authority per group and members with keys and a credential in every group (files in ``folder``):
    what a bench's senders sign with."""

    folder: Path
    authorities: dict  # group -> (private key path, public key path)
    keys: dict  # member -> (private key path, public key path)
    credentials: dict  # (member, group) -> credential file
    _identities: dict = field(default_factory=dict)

    @classmethod
    def issue(cls, folder: Path, groups: Sequence[str], members: dict, now: float = T0) -> "Members":
        """``members``: ``{member: model}``; credentials valid a day either side of ``now``."""
        from ..pack.signing import generate_keys
        from ..runtime.trust import issue_credential

        folder = Path(folder)
        authorities = {g: generate_keys(folder / "authorities", g) for g in groups}
        keys = {m: generate_keys(folder / "members", m) for m in members}
        creds = {}
        for m, model in members.items():
            for g in groups:
                creds[(m, g)] = folder / "credentials" / f"{m}.{g}.cred"
                creds[(m, g)].parent.mkdir(parents=True, exist_ok=True)
                creds[(m, g)].write_bytes(
                    issue_credential(
                        authorities[g][0], keys[m][1], m, g, *PROTOCOL, now - _DAY, now + _DAY, model=model
                    )
                )
        return cls(folder, authorities, keys, creds)

    def identity(self, member: str, group: str):
        """``member``'s Identity in ``group`` (loaded once)."""
        from ..runtime.trust import Identity

        if (member, group) not in self._identities:
            self._identities[(member, group)] = Identity.load(self.keys[member][0], self.credentials[(member, group)])
        return self._identities[(member, group)]

    def trusted_by(self, engine) -> None:
        for g, (_, pub) in self.authorities.items():
            engine.trust_group(g, pub)


def signed_message(identity, group: str, timestamp: float, pose: Sequence[float], feature: np.ndarray) -> bytes:
    """The signed fp16 message of ``feature`` (1, C, H, W) that ``identity``'s member sends in ``group``."""
    from ..runtime.compress import compress
    from ..runtime.message import Message

    c = identity.credential
    wire, _ = compress(Message(*PROTOCOL, group, c.member, timestamp, tuple(pose), feature), "fp16")
    return identity.sign(wire)


# --------------------------------------------------------------------------- the frame


@dataclass
class _Bench:
    """What every frame of the bench shares: the engine with its packs, the ego's maps and the senders."""

    engine: object
    groups: tuple
    own: np.ndarray  # (1, C, H, W) the ego's local map
    own_protocol: np.ndarray  # (1, C', H', W') its adapter's output
    poses: list
    traffic: np.ndarray  # (N, 1, C', H', W') float16: sender i's message
    members: Members
    runs: int
    t: float = T0  # the time of the next frame received: each a second after the last (replay cache and freshness on)


def _frame_messages(b: _Bench, k: int, groups: tuple, t: float) -> list[bytes]:
    """The frame of the first ``k`` senders at time ``t``, round-robin over ``groups``, each signed by its member."""
    return [
        signed_message(
            b.members.identity(f"cav-{i}", groups[i % len(groups)]),
            groups[i % len(groups)],
            t,
            b.poses[i],
            b.traffic[i],
        )
        for i in range(k)
    ]


def _stages(b: _Bench, packs: dict, msgs: list[bytes], now: float) -> tuple[dict, np.ndarray]:
    """One frame as a vehicle runs it, stage after stage, on messages it has not seen: seconds per stage (the
    receive's stages as :meth:`Engine.receive` runs them, one by one), and the scene fused."""
    from ..runtime.compress import compress
    from ..runtime.guard import message_theta
    from ..runtime.message import Message

    engine, trust, ego = b.engine, b.engine.group_trust, np.zeros(6)
    out, last = {}, time.perf_counter()

    def lap(stage: str) -> None:
        nonlocal last
        t = time.perf_counter()
        out[stage], last = t - last, t

    mine = {g: engine.run(p.name, "adapter", b.own) for g, p in packs.items()}
    lap("adapter")
    wires = {g: compress(Message(*PROTOCOL, g, "ego", now, tuple(ego), mine[g]), "fp16")[0] for g in packs}
    lap("encode")
    for g, wire in wires.items():
        engine.identity(g).sign(wire)
    lap("sign")
    opened = [trust.open(m, now) for m in msgs]
    for o in opened:
        trust.check_signature(o)
    lap("verify")
    decoded = [o.decode() for o in opened]
    lap("decode")
    by_group = {g: [(m, o.credential.model) for m, o in zip(decoded, opened) if m.group == g] for g in packs}
    by_group = {g: ms for g, ms in by_group.items() if ms}
    for g, ms in by_group.items():
        p = packs[g]
        p.guard.decide(
            [p.guard.view(m.feature[0], message_theta(m.pose, ego, p.protocol_spec), model) for m, model in ms],
            b.own_protocol[0],
        )
    lap("guard")
    aligned = {g: _corrected(packs[g], [m for m, _ in ms], b.own_protocol[0], ego) for g, ms in by_group.items()}
    lap("alignment")
    for g, ms in by_group.items():
        engine.run(packs[g].name, "reverter", np.concatenate([m.feature for m, _ in ms], dtype=np.float32))
    lap("reverter")
    features = [engine.revert_warp(packs[g], aligned[g], ego) for g in by_group]
    lap("revert_warp")
    scene = np.concatenate([b.own, *features])
    engine.fuse_decode(scene)
    lap("fuse_decode")
    return out, scene


def _corrected(pack, msgs: list, own: np.ndarray, ego: np.ndarray) -> list:
    """The messages with their poses corrected against the ego's view, as the engine's receive corrects them (no
    motion to compensate: the bench's frames are a second apart, beyond what motion is estimated over)."""
    from dataclasses import replace

    from ..runtime.alignment import corrector

    fix = corrector(own, pack.protocol_spec)
    return [replace(m, pose=fix.correct(m.feature[0], m.pose, ego).pose) for m in msgs]


def _frame(b: _Bench, k: int, groups: tuple) -> dict:
    """Every stage's median ms for frames of ``k`` messages over ``groups``, and the ``Engine.receive`` call's: each
    timed run on a new frame (the stages one by one on one, the receive as a whole on the next)."""
    engine, ego = b.engine, [0.0] * 6
    packs = {g: engine.for_group(g) for g in groups}
    laps, receptions = [], []
    for r in range(_WARMUP + b.runs):
        t = b.t + 2 * r
        stages, scene = _stages(b, packs, _frame_messages(b, k, groups, t), t + 0.01)
        wire = _frame_messages(b, k, groups, t + 1)
        start = time.perf_counter()
        receptions.append(engine.receive(wire, ego, now=t + 1.01, own_protocol=b.own_protocol))
        stages["receive"] = time.perf_counter() - start
        laps.append(stages)
    b.t += 2 * (_WARMUP + b.runs)
    laps = laps[_WARMUP:]
    ms = {s: 1e3 * float(np.median([lap[s] for lap in laps])) for s in laps[0]}
    ms["warp"] = max(ms.pop("revert_warp") - ms["reverter"], 0.0)
    ms["rest"] = ms["receive"] - sum(ms[s] for s in RECEIVE_STAGES)
    refused = sorted({v.reason for r in receptions for v in r.refused})
    order = [i for g in groups for i in range(k) if groups[i % len(groups)] == g]  # the stages' features: by group
    return {
        "ms": {s: round(v, 2) for s, v in ms.items()},
        "accepted": min(len(r.accepted) for r in receptions),
        "refused": refused,
        "guard_judged": all(v.guard is not None for r in receptions for v in r.verdicts),
        "same_features": len(receptions[-1].accepted) == k
        and bool(np.array_equal(scene[1:], receptions[-1].features[order])),
    }


def _row(f: dict, k: int, groups: int, flops: dict, rate: float) -> dict:
    ms = f["ms"]
    floor = (groups * flops["adapter"] + k * flops["reverter"] + flops["fuse_decode"][k]) / (rate * 1e9) * 1e3
    total = ms["adapter"] + ms["encode"] + ms["sign"] + ms["receive"] + ms["fuse_decode"]
    guard, reverter, alignment = ms["guard"] / k, ms["reverter"] / k, ms["alignment"] / k
    return {
        "k": k,
        "groups": groups,
        **f,
        "total_ms": round(total, 2),
        "floor_ms": round(floor, 2),
        "total_over_floor": round(total / floor, 3),
        "total_over_frame": round(total / FRAME_MS, 3),
        "guard_ms_per_message": round(guard, 2),
        "reverter_ms_per_message": round(reverter, 2),
        "guard_over_reverter": round(guard / reverter, 3) if reverter > 0 else None,
        "alignment_ms_per_message": round(alignment, 2),
        "alignment_over_reverter": round(alignment / reverter, 3) if reverter > 0 else None,
    }


def frame_bench(
    threads: int = 2,
    runs: int = 10,
    ks: Sequence[int] = KS,
    progress: Callable[[str], None] | None = None,
    local: FeatureSpec | None = None,
    protocol: FeatureSpec | None = None,
) -> dict:
    """Per-frame stage times for K senders in one and in two groups, against 100 ms and the floor (the paper's
    shapes unless ``local`` and ``protocol`` say otherwise)."""
    import torch

    from ..cfa.translator import AdapterReverterPair
    from ..runtime.engine import Engine
    from ..runtime.sessions import use_global_pool
    from .agent_pack import FusionDecoder
    from .bench import PAPER_LOCAL, PAPER_PROTOCOL, conv_flops, matmul_gflops

    local, protocol = local or PAPER_LOCAL, protocol or PAPER_PROTOCOL
    say = progress or (lambda msg: None)
    ks = sorted(set(ks))
    use_global_pool(threads)
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    pair = AdapterReverterPair(local, protocol).eval()
    agent = random_agent(local)
    rng = np.random.default_rng(0)
    own = rng.standard_normal((1, *local.shape), dtype=np.float32)
    with torch.no_grad():
        own_protocol = pair.adapter(torch.from_numpy(own)).numpy()
    say("FLOPs and the matrix-product rate")
    heads = FusionDecoder(agent, ["heatmap", "reg"])
    flops = {
        "adapter": conv_flops(pair.adapter, torch.from_numpy(own)),
        "reverter": conv_flops(pair.reverter, torch.from_numpy(own_protocol)),
        "fuse_decode": {k: conv_flops(heads, torch.zeros(k + 1, *local.shape)) for k in ks},
    }
    rate = matmul_gflops(threads)
    n = max(ks)
    poses = sender_poses(n, rng)
    traffic = plausible_traffic(own_protocol[0], poses, protocol, rng)
    groups_of = [("g1",), ("g1", "g2")]
    frames = [
        [(traffic[i], poses[i], sender_model(i)) for i in range(k) if i % len(gs) == j]
        for k in ks
        for gs in groups_of
        for j in range(len(gs))
    ]
    profile = traffic_profile(own_protocol[0], [f for f in frames if f], protocol)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        engine = Engine(threads=threads, clock=lambda: T0)
        members = Members.issue(
            Path(tmp) / "trust", ("g1", "g2"), {"ego": MODELS[0], **{f"cav-{i}": sender_model(i) for i in range(n)}}
        )
        members.trusted_by(engine)
        say(
            f"exporting a random pack at {list(local.shape)} -> {list(protocol.shape)} with a guard, for groups g1 and g2"
        )
        for g, pack in random_packs(
            Path(tmp), pair, {g: (Path(tmp) / g, f"{g}--random") for g in ("g1", "g2")}, guard=profile
        ).items():
            engine.load(pack)
            engine.identify(g, members.keys["ego"][0], members.credentials[("ego", g)])
        say(f"exporting a random agent pack at {list(local.shape)} (pyramid fusion + detection head)")
        engine.load_agent(random_agent_pack(Path(tmp) / "agent", agent))
        own_protocol = engine.run("g1--random", "adapter", own)  # what the ego's broadcast computed
        b = _Bench(engine, ("g1", "g2"), own, own_protocol, poses, traffic, members, runs)
        for k in ks:
            for gs in groups_of if k > 1 else groups_of[:1]:
                say(f"K = {k} in {len(gs)} group(s)")
                rows.append(_row(_frame(b, k, gs), k, len(gs), flops, rate))
    return {
        "threads": threads,
        "runs": runs,
        "matmul_gflops_fp32": round(rate, 1),
        "shapes": {"local": list(local.shape), "protocol": list(protocol.shape)},
        "gflop": {
            "adapter": round(flops["adapter"] / 1e9, 3),
            "reverter": round(flops["reverter"] / 1e9, 3),
            "fuse_decode": {str(k): round(v / 1e9, 3) for k, v in flops["fuse_decode"].items()},
        },
        "message_codec": "fp16",
        "frame_ms": FRAME_MS,
        "agent": "zoo-style pyramid fusion (levels C/4, C/2, C) + detection head, random weights",
        "guard": {"models": list(MODELS), "profile": "floors from the bench's own traffic less 0.1"},
        "frames": rows,
    }


def draw_frame(report: dict, path: Path) -> Path:
    """A PNG of time per stage against K (one group), stacked, with the compute floor and the 100 ms of a frame."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [r for r in report["frames"] if r["groups"] == 1]
    ks = [str(r["k"]) for r in rows]
    fig, ax = plt.subplots(figsize=(8.0, 4.6))
    bottom = np.zeros(len(rows))
    for stage in (*STAGES[:-1], "rest", "fuse_decode"):
        v = np.array([max(r["ms"][stage], 0.0) for r in rows])
        ax.bar(ks, v, bottom=bottom, label=stage)
        bottom += v
    ax.plot(ks, [r["floor_ms"] for r in rows], "k--", marker="o", label="compute floor")
    ax.axhline(report.get("frame_ms", FRAME_MS), color="r", linestyle=":", label="10 Hz frame")
    ax.set_xlabel("received messages K (one group)")
    ax.set_ylabel("ms per frame")
    shapes = report["shapes"]
    ax.set_title(
        f"One ego's frame: local {'x'.join(map(str, shapes['local']))}, protocol "
        f"{'x'.join(map(str, shapes['protocol']))}, {report['threads']} threads",
        fontsize=10,
    )
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
