"""How much road and lane information each agent's BEV feature carries.

A diagnostic behind the heterogeneous table: STAMP can only give the
static-segmentation agent (agent3) what its neighbours' features know about
road and lane. For every model named on the command line this trains two
probes on the frozen encoder's features of every CAV of the first ``--train``
training scenes (a 1x1 linear map, and a small 3-layer conv net that can use
context such as kerbside buildings and parked cars), at a common 64x64 label
grid over the model's extent, and scores them (IoU of road and lane, and
their mean) on every CAV of the first ``--val`` validation scenes.

    python examples/probe_road_information.py protocol agent1-lidar-voxel-attn-det \
        agent2-camera-lss-pyramid-det agent3-lidar-pillars-pyramid-static \
        agent4-lidar-pillars-pyramid-dynamic --json probe.json

Uses the default simulated dataset (``stamp`` generates it on first use).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from stamp_deploy.atomic import write_json
from stamp_deploy.metrics import SegmentationAccumulator
from stamp_deploy.models.heads.common import scaled_spec
from stamp_deploy.world.dataset import SceneShards, default_dataset
from stamp_deploy.world.labels import STATIC_CLASSES, bev_static
from stamp_deploy.world.loader import collate_scenes
from stamp_deploy.zoo.resolve import resolve_agent

GRID = 64


def features_and_labels(model, scenes):
    spec = scaled_spec(model.feature_spec, GRID, GRID, channels=3)
    feats, labels = [], []
    for s in scenes:
        with torch.no_grad():
            f = model.encode(collate_scenes([s]))
        feats.append(F.interpolate(f, size=(GRID, GRID), mode="bilinear", align_corners=False))
        labels.append(
            torch.from_numpy(np.stack([bev_static(s, k, spec) for k in range(s.num_agents)]).astype(np.int64))
        )
    return torch.cat(feats), torch.cat(labels)


def probe(kind: str, channels: int) -> nn.Module:
    if kind == "linear":
        return nn.Conv2d(channels, 3, 1)
    return nn.Sequential(
        nn.Conv2d(channels, 64, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(64, 64, 3, padding=1),
        nn.ReLU(),
        nn.Conv2d(64, 3, 1),
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("models", nargs="+", help="zoo names (or package.module:factory)")
    ap.add_argument("--train", type=int, default=80)
    ap.add_argument("--val", type=int, default=40)
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    data = default_dataset(None, 0)
    train, val = SceneShards(data, "train")[: args.train], SceneShards(data, "val")[: args.val]
    results = {}
    for name in args.models:
        t0 = time.time()
        model = resolve_agent(name).eval()
        x_tr, y_tr = features_and_labels(model, train)
        x_va, y_va = features_and_labels(model, val)
        mu, sd = x_tr.mean((0, 2, 3), keepdim=True), x_tr.std((0, 2, 3), keepdim=True) + 1e-6
        x_tr, x_va = (x_tr - mu) / sd, (x_va - mu) / sd
        results[name] = {"channels": int(x_tr.shape[1])}
        for kind in ("linear", "conv3"):
            torch.manual_seed(0)
            p = probe(kind, x_tr.shape[1])
            opt = torch.optim.Adam(p.parameters(), lr=3e-3)
            for _ in range(args.steps):
                idx = torch.randint(0, len(x_tr), (16,))
                loss = F.cross_entropy(p(x_tr[idx]), y_tr[idx], weight=torch.tensor([1.0, 2.0, 4.0]))
                opt.zero_grad()
                loss.backward()
                opt.step()
            acc = SegmentationAccumulator(3, {1: STATIC_CLASSES[1], 2: STATIC_CLASSES[2]})
            with torch.no_grad():
                for i in range(0, len(x_va), 32):
                    acc.add(p(x_va[i : i + 32]).argmax(1).numpy(), y_va[i : i + 32].numpy())
            results[name][kind] = acc.compute()
        r = results[name]
        print(
            f"{name}: "
            + "; ".join(
                f"{k} mIoU {r[k]['miou']:.3f} (road {r[k]['iou/road']:.3f}, lane {r[k]['iou/lane']:.3f})"
                for k in ("linear", "conv3")
            )
            + f"  [{time.time() - t0:.0f} s]",
            flush=True,
        )
    if args.json:
        write_json(args.json, {"train_scenes": len(train), "val_scenes": len(val), "grid": GRID, "results": results})


if __name__ == "__main__":
    main()
