"""Data-parallel fitting under torchrun: real processes, gloo on 127.0.0.1, real files.

Tolerance of a 2-process fit against the single-process fit of the same
recipe and data (stated in the README): the feature terms are weighted by each
rank's share of the global batch's agents, so their gradients are those of the
global batch; the task losses normalise per rank (the detection loss by its
positives), so the two fits differ slightly. Validation feature MSEs must
agree within 3 % (relative), the main metrics within 0.02 (absolute), the
per-epoch feature terms within 3 %.

Every rank must end with its process group freed and no gloo thread left:
one still running when the interpreter finalizes can abort the process at
exit (stamp_deploy.cfa.distributed's docstring).
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
from contextlib import contextmanager
from pathlib import Path

import pytest
import torch
import torch.distributed as dist

from stamp_deploy.cfa.distributed import (
    Ranks,
    check_batch_size,
    epoch_batches,
    init_from_env,
    shutdown,
    steps_per_epoch,
)

REPO = Path(__file__).resolve().parents[1]
BIN = Path(sys.executable).parent
AGENT = "agent4-lidar-pillars-pyramid-dynamic"
TINY = ["--epochs", "2", "--hidden", "16", "--blocks", "1", "--train-samples", "4", "--val-samples", "2"]
REL, ABS = 0.03, 0.02


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun(nproc: int, *args: str, zoo: Path, timeout: int = 240) -> subprocess.CompletedProcess:
    """``torchrun`` on 127.0.0.1 with the gloo backend (CPU), a fresh port each time."""
    cmd = [
        str(BIN / "torchrun"),
        "--nnodes",
        "1",
        "--nproc-per-node",
        str(nproc),
        "--master-addr",
        "127.0.0.1",
        "--master-port",
        str(_free_port()),
        *args,
    ]
    env = {**os.environ, "STAMP_ZOO": str(zoo), "OMP_NUM_THREADS": "1", "GLOO_SOCKET_IFNAME": "lo", "COLUMNS": "200"}
    r = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r


GLOO_THREADS = ("pt_gloo_runloop", "gloo_tcp_loop")  # torch's names for gloo's worker and transport threads


def gloo_threads() -> list[str]:
    """The gloo threads running in this process (Linux: from /proc)."""
    names = []
    for task in Path("/proc/self/task").iterdir():
        try:
            names.append((task / "comm").read_text().strip())
        except OSError:  # the thread ended meanwhile
            continue
    return sorted(n for n in names if n in GLOO_THREADS)


def _close(a: float, b: float, rel: float = REL) -> bool:
    return abs(a - b) <= rel * max(abs(a), abs(b), 1e-12)


def test_sampler_gives_every_rank_its_share_of_the_single_process_batches():
    batch, seed = 4, 3
    for n in (8, 9):
        for epoch in (0, 1):
            order = torch.randperm(
                n, generator=torch.Generator().manual_seed(seed * 1000 + epoch)
            ).tolist()  # run_epochs' order
            single = epoch_batches(n, batch, seed, epoch, Ranks())
            assert single == [order[i : i + batch] for i in range(0, n, batch)]
            shares = [epoch_batches(n, batch, seed, epoch, Ranks(rank=r, world_size=2)) for r in (0, 1)]
            assert len(shares[0]) == len(shares[1]) == steps_per_epoch(n, batch, Ranks(world_size=2))
            merged = [sorted(a + b) for a, b in zip(*shares)]
            assert merged[:2] == [
                sorted(b) for b in single[:2]
            ]  # full global batches: the same scenes, split over the ranks
            if n == 9:  # an odd scene count is padded with the first scene of the order, so both ranks step alike
                assert merged[2] == sorted(order[8:] + order[:1])
    with pytest.raises(ValueError, match="does not split over 4 processes"):
        check_batch_size(2, Ranks(world_size=4))


def test_shutdown_frees_the_process_group_or_warns(monkeypatch):
    for k, v in {"RANK": "0", "WORLD_SIZE": "1", "LOCAL_RANK": "0", "MASTER_ADDR": "127.0.0.1"}.items():
        monkeypatch.setenv(k, v)
    monkeypatch.setenv("MASTER_PORT", str(_free_port()))
    ranks = init_from_env("gloo")
    held = dist.group.WORLD  # what a module binding the group into a default argument does
    with pytest.warns(RuntimeWarning, match="still referenced after destroy_process_group"):
        assert not shutdown(ranks, barrier=True)
    del held
    assert not dist.is_initialized() and gloo_threads() == []

    monkeypatch.setenv("MASTER_PORT", str(_free_port()))
    ranks = init_from_env("gloo")
    torch.optim.Adam(
        torch.nn.Linear(1, 1).parameters()
    )  # imports torch._dynamo, and with it torch.distributed.nn.functional
    assert shutdown(ranks, barrier=True) and gloo_threads() == []
    assert shutdown(ranks) and shutdown(Ranks())  # nothing left to destroy


@contextmanager
def one_thread():
    """In-process fits with one torch thread, as torchrun's processes (OMP_NUM_THREADS=1): the same reduction
    order, so a one-process torchrun fit can be compared bit for bit."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        yield
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def single(tiny_zoo, tmp_path_factory):
    """The single-process fit the data-parallel ones are compared with."""
    from stamp_deploy.cfa.fit import FitRecipe
    from stamp_deploy.cfa.job import fit_adapter

    out = tmp_path_factory.mktemp("single") / "fit"
    recipe = FitRecipe(epochs=2, hidden=16, blocks=1)
    with one_thread():
        return fit_adapter(
            AGENT,
            "protocol",
            out,
            recipe,
            4,
            2,
            root=tiny_zoo["root"],
            cache_root=tiny_zoo["base"] / "cache",
            zoo=tiny_zoo["zoo"],
        )


def _interrupted_after_one_epoch(tiny_zoo, out: Path) -> None:
    """A single-process fit killed during its second epoch (its checkpoint holds epoch 1)."""
    from stamp_deploy.cfa.fit import FitRecipe
    from stamp_deploy.cfa.job import fit_adapter

    @contextmanager
    def stage(desc, total):
        calls = {"n": 0}

        def advance(n=1, info=None):
            calls["n"] += 1
            if desc.startswith("fit") and calls["n"] == 3:  # first step of epoch 2 (2 steps per epoch)
                raise KeyboardInterrupt

        yield advance

    with one_thread(), pytest.raises(KeyboardInterrupt):
        fit_adapter(
            AGENT,
            "protocol",
            out,
            FitRecipe(epochs=2, hidden=16, blocks=1),
            4,
            2,
            root=tiny_zoo["root"],
            cache_root=tiny_zoo["base"] / "cache",
            zoo=tiny_zoo["zoo"],
            stage=stage,
        )
    assert json.loads((out / ".checkpoint" / "state.json").read_text())["epoch"] == 1


def test_two_gloo_processes_fit_like_one_and_resume(tiny_zoo, single, tmp_path):
    from safetensors.torch import load_file

    _interrupted_after_one_epoch(tiny_zoo, tmp_path / "resumed")
    plan = tmp_path / "plan.json"
    plan.write_text(json.dumps({"pairs": [{"agent": AGENT, "out": "fresh"}, {"agent": AGENT, "out": "resumed"}]}))
    # one torchrun job: a fresh fit (its feature caches built by the 2 ranks) and the resumption of a 1-process fit
    r = torchrun(
        2,
        __file__,
        "stamp",
        "fit-adapter",
        "--plan",
        str(plan),
        *TINY,
        "--root",
        str(tiny_zoo["root"]),
        "--cache",
        str(tmp_path / "cache"),
        zoo=tiny_zoo["zoo"],
    )
    assert sorted(line for line in r.stdout.splitlines() if line.startswith("GLOO-THREADS")) == [
        "GLOO-THREADS 0 []",
        "GLOO-THREADS 1 []",
    ]  # each rank's group freed, its threads joined before exit
    assert "still referenced" not in r.stderr
    assert "data-parallel fit: 2 processes, gloo, global batch 2" in r.stdout
    assert "fitting (interrupted after epoch 1: resuming)" in r.stdout
    assert r.stdout.count("plan done") == 1  # rank 0 alone reports

    fresh = json.loads((tmp_path / "fresh" / "fit.json").read_text())
    resumed = json.loads((tmp_path / "resumed" / "fit.json").read_text())
    for fit, d in ((fresh, tmp_path / "fresh"), (resumed, tmp_path / "resumed")):
        assert sorted(p.name for p in d.iterdir()) == ["fit.json", "pair.safetensors"]  # same outputs, no leftovers
        assert fit.keys() == single.keys() and fit["recipe"] == single["recipe"] and fit["data"] == single["data"]
        assert fit["data_parallel"] == {"processes": 2, "backend": "gloo"}
        assert [e["lr"] for e in fit["epochs"]] == [e["lr"] for e in single["epochs"]]
        for got, want in zip(fit["epochs"], single["epochs"]):
            for k in ("feature_adapt", "feature_revert", "feature_cycle"):
                assert _close(got[k], want[k]), (k, got[k], want[k])
        v, w = fit["validation"], single["validation"]
        assert _close(v["feature_mse_adapt"], w["feature_mse_adapt"]) and _close(
            v["feature_mse_revert"], w["feature_mse_revert"]
        )
        for m in ("protocol_metric_on_adapted", "local_metric_on_reverted"):
            (name, a), (_, b) = next(iter(v[m].items())), next(iter(w[m].items()))
            assert abs(a - b) <= ABS, (m, name, a, b)
    assert resumed["epochs"][0] == single["epochs"][0]  # epoch 1 ran in one process, epoch 2 in two
    assert not all(resumed["epochs"][1][k] == single["epochs"][1][k] for k in ("decision_adapt", "feature_adapt"))

    # the 2-rank job built each feature cache once (rank 0 wrote it), the same features as one process computes
    assert not any(c["reused"] for c in fresh["feature_cache"].values())
    assert all(c["reused"] for c in resumed["feature_cache"].values())
    for key, c in fresh["feature_cache"].items():
        manifest = json.loads((Path(c["dir"]) / "manifest.json").read_text())
        assert manifest["built_by_processes"] == 2 and manifest["identity"]["model_sha256"] == c["model_sha256"]
        ref = Path(single["feature_cache"][key]["dir"])
        a, b = (
            load_file(str(Path(c["dir"]) / "shard-00000.safetensors")),
            load_file(str(ref / "shard-00000.safetensors")),
        )
        assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)


def test_one_torchrun_process_is_the_single_process_fit(tiny_zoo, single, tmp_path):
    torchrun(
        1,
        str(BIN / "stamp"),
        "fit-adapter",
        AGENT,
        "--out",
        str(tmp_path / "fit"),
        *TINY,
        "--root",
        str(tiny_zoo["root"]),
        "--cache",
        str(tiny_zoo["base"] / "cache"),
        zoo=tiny_zoo["zoo"],
    )
    fit = json.loads((tmp_path / "fit" / "fit.json").read_text())
    assert fit["data_parallel"] == {"processes": 1, "backend": "gloo"}
    assert fit["epochs"] == single["epochs"] and fit["validation"] == single["validation"]  # bit for bit


def _cache_worker(zoo: str, data: str, cache: str) -> None:
    """torchrun target: build one feature cache of 4 scenes in 4 shards with 2 ranks; report what each rank encoded."""
    import stamp_deploy.cfa.cache as cache_mod
    from stamp_deploy.cfa.distributed import init_from_env, shutdown
    from stamp_deploy.world.dataset import SceneShards
    from stamp_deploy.zoo.registry import load_model

    cache_mod.SHARD_SCENES = 1
    ranks = init_from_env()
    model = load_model(AGENT, zoo)
    encoded = []
    encode = model.encode
    model.encode = lambda batch: (encoded.append(batch.scenes[0].scene_id), encode(batch))[1]
    scenes = SceneShards(data, "train")[:4]
    c = cache_mod.FeatureCache(cache, model, AGENT, {"w": 1}, "train", 4).build(scenes, ranks=ranks)
    assert c.is_complete()  # every rank sees the finished cache
    # one write(2) of the whole line: the two ranks share torchrun's stdout, and print() writes the text and the newline apart
    os.write(1, f"ENCODED {ranks.rank} {json.dumps(encoded, separators=(',', ':'))} {c.dir}\n".encode())
    shutdown(ranks)


def test_ranks_share_one_feature_cache_and_stale_ones_are_detected(tiny_zoo, tmp_path, monkeypatch):
    import stamp_deploy.cfa.cache as cache_mod
    from stamp_deploy.world.dataset import SceneShards, dataset_dir
    from stamp_deploy.world.simulate import WorldConfig
    from stamp_deploy.zoo.registry import load_model

    data = dataset_dir(tiny_zoo["root"], WorldConfig(), 0)
    r = torchrun(
        2, __file__, "cache-worker", str(tiny_zoo["zoo"]), str(data), str(tmp_path / "cache"), zoo=tiny_zoo["zoo"]
    )
    lines = sorted(line.split(" ", 3)[1:] for line in r.stdout.splitlines() if line.startswith("ENCODED "))
    assert [rank for rank, _, _ in lines] == ["0", "1"]
    ids = {rank: json.loads(e) for rank, e, _ in lines}
    assert len(ids["0"]) == len(ids["1"]) == 2  # shards 0, 2 on rank 0 and 1, 3 on rank 1: each scene encoded once
    scenes = SceneShards(data, "train")[:4]
    assert sorted(ids["0"] + ids["1"]) == sorted(s.scene_id for s in scenes)
    cache_dir = Path(lines[0][2])
    manifest = json.loads((cache_dir / "manifest.json").read_text())
    assert [s["indices"] for s in manifest["shards"]] == [[0, 0], [1, 1], [2, 2], [3, 3]]
    assert all(s["bytes"] == (cache_dir / s["file"]).stat().st_size for s in manifest["shards"])

    monkeypatch.setattr(cache_mod, "SHARD_SCENES", 1)
    model = load_model(AGENT, tiny_zoo["zoo"])
    shared = cache_mod.FeatureCache(tmp_path / "cache", model, AGENT, {"w": 1}, "train", 4)
    assert shared.dir == cache_dir and shared.is_complete() and shared.stale() == []
    alone = cache_mod.FeatureCache(tmp_path / "alone", model, AGENT, {"w": 1}, "train", 4).build(scenes)
    assert all(torch.equal(shared[i], alone[i]) for i in range(4))
    # retrained weights or other data: the shared cache is reported stale, never read
    with torch.no_grad():
        next(model.parameters()).add_(0.5)
    retrained = cache_mod.FeatureCache(tmp_path / "cache", model, AGENT, {"w": 1}, "train", 4)
    assert not retrained.is_complete() and retrained.stale() == [
        f"{cache_dir}: made from other weights of the model; not used"
    ]
    other_data = cache_mod.FeatureCache(
        tmp_path / "cache", load_model(AGENT, tiny_zoo["zoo"]), AGENT, {"w": 2}, "train", 4
    )
    assert not other_data.is_complete() and "made from other data" in other_data.stale()[0]
    # a truncated shard makes the cache incomplete (the manifest records every shard's size)
    shard = cache_dir / "shard-00001.safetensors"
    shard.write_bytes(shard.read_bytes()[:-8])
    assert not cache_mod.FeatureCache(
        tmp_path / "cache", load_model(AGENT, tiny_zoo["zoo"]), AGENT, {"w": 1}, "train", 4
    ).is_complete()


def _stamp_worker(args: list[str]) -> None:
    """torchrun target: the ``stamp`` command line in this process, then the gloo threads it left running."""
    from stamp_cli.main import app

    try:
        app(args, prog_name="stamp")
        code = 0
    except SystemExit as exc:  # click ends a command with sys.exit
        code = exc.code
    os.write(1, f"GLOO-THREADS {os.environ['RANK']} {json.dumps(gloo_threads())}\n".encode())
    sys.exit(code)


if __name__ == "__main__" and sys.argv[1:2] == ["cache-worker"]:
    _cache_worker(*sys.argv[2:5])
if __name__ == "__main__" and sys.argv[1:2] == ["stamp"]:
    _stamp_worker(sys.argv[2:])
