"""Pack integrity, checked before anything in a pack is parsed or run (no torch).

Order matters: the manifest is validated first; then every file's digest is
checked against it (and nothing unlisted may be there) before any ONNX byte
is parsed; ONNX models are then inspected as data (no session is created):
no external data, only the default domain, ``onnx.checker`` full check, and
the graph's inputs and outputs equal to the manifest's.
"""

from __future__ import annotations

import os
import stat
from pathlib import Path

from ..atomic import sha256_file
from .io import dtype_of_onnx
from .manifest import MANIFEST, SIGNATURE, Manifest, ModelEntry, PackError, load_manifest

__all__ = [
    "file_problems",
    "onnx_problems",
    "graph_problems",
    "graph_io",
    "check_pack",
    "check_agent_pack",
    "require_intact",
    "ALLOWED_SUFFIXES",
]

ALLOWED_SUFFIXES = (".onnx", ".safetensors", ".pbtxt")
DEFAULT_DOMAINS = ("", "ai.onnx")


def file_problems(pack_dir: Path, manifest: Manifest) -> list[str]:
    """Missing, changed, unlisted, linked or executable files."""
    root = pack_dir.resolve()
    problems = []
    for rel, digest in manifest.files.items():
        p = pack_dir / rel
        if p.is_symlink():
            problems.append(f"{rel}: is a symbolic link; packs hold plain files only")
            continue
        if not p.is_file():
            problems.append(f"{rel}: listed in the manifest but missing")
            continue
        if root not in p.resolve().parents:
            problems.append(f"{rel}: resolves outside the pack")
            continue
        if p.suffix not in ALLOWED_SUFFIXES:
            problems.append(
                f"{rel}: file type {p.suffix or '(none)'} is not allowed in a pack ({', '.join(ALLOWED_SUFFIXES)})"
            )
        if p.stat().st_mode & (stat.S_IXUSR | stat.S_IXGRP | stat.S_IXOTH):
            problems.append(f"{rel}: is executable; packs hold data only")
        if sha256_file(p) != digest:
            problems.append(f"{rel}: sha256 does not match the manifest (changed after export)")
    for dirpath, dirnames, filenames in os.walk(pack_dir, followlinks=False):
        for d in list(dirnames):
            if (Path(dirpath) / d).is_symlink():
                problems.append(
                    f"{(Path(dirpath) / d).relative_to(pack_dir)}: is a symbolic link; packs hold plain files only"
                )
                dirnames.remove(d)
        for f in filenames:
            rel = (Path(dirpath) / f).relative_to(pack_dir).as_posix()
            if rel not in manifest.files and rel not in (MANIFEST, SIGNATURE):
                problems.append(f"{rel}: not listed in the manifest (unexpected extra file)")
    return problems


def _tensors(graph):
    """Every tensor stored in a graph, its subgraphs included."""
    yield from graph.initializer
    for sp in graph.sparse_initializer:
        yield sp.values
        yield sp.indices
    for node in graph.node:
        for a in node.attribute:
            if a.HasField("t"):
                yield a.t
            yield from a.tensors
            if a.HasField("g"):
                yield from _tensors(a.g)
            for g in a.graphs:
                yield from _tensors(g)


def _nodes(graph):
    for node in graph.node:
        yield node
        for a in node.attribute:
            if a.HasField("g"):
                yield from _nodes(a.g)
            for g in a.graphs:
                yield from _nodes(g)


def graph_io(value_info) -> tuple[str, str | None, list[int]]:
    """(name, dtype, shape with -1 for symbolic dims) of a graph input or output."""
    tt = value_info.type.tensor_type
    dims = [d.dim_value if d.HasField("dim_value") else -1 for d in tt.shape.dim]
    d = dtype_of_onnx(tt.elem_type)
    return value_info.name, d.name if d else None, dims


def onnx_problems(path: Path, entry: ModelEntry, key: str) -> list[str]:
    """Inspect one group-pack ONNX file as data; never creates a session."""
    return graph_problems(path, f"{entry.file} ({key})", entry.opset, entry.inputs, [entry.output])


def graph_problems(path: Path, where: str, opset: int, inputs: list, outputs: list) -> list[str]:
    """Inspect an ONNX file as data against the declared opset and input/output TensorInfos; never creates a session."""
    import onnx

    try:
        model = onnx.load_model_from_string(path.read_bytes())
    except Exception as exc:  # protobuf decode errors have no common public type
        return [f"{where}: not an ONNX model ({type(exc).__name__}: {str(exc)[:120]})"]
    if not model.graph.node:
        return [f"{where}: not an ONNX model (no graph)"]
    problems = []
    for t in _tensors(model.graph):
        if t.data_location == onnx.TensorProto.EXTERNAL:
            loc = next((e.value for e in t.external_data if e.key == "location"), "?")
            problems.append(
                f"{where}: tensor {t.name!r} keeps its data outside the model (external data {loc!r}); "
                "packs must be self-contained"
            )
    domains = {o.domain for o in model.opset_import} | {n.domain for n in _nodes(model.graph)}
    foreign = sorted(d for d in domains if d not in DEFAULT_DOMAINS)
    if foreign:
        problems.append(f"{where}: uses operator domain(s) {foreign}; only the default ONNX domain is allowed")
    if len(model.functions):
        problems.append(f"{where}: defines {len(model.functions)} local function(s); packs use plain graphs only")
    if problems:
        return problems  # do not hand a hostile model to the checker
    have_opset = next((o.version for o in model.opset_import if o.domain in DEFAULT_DOMAINS), None)
    if have_opset != opset:
        problems.append(f"{where}: opset {have_opset}, manifest says {opset}")
    try:
        onnx.checker.check_model(model, full_check=True)
    except Exception as exc:
        problems.append(f"{where}: fails onnx.checker ({str(exc).splitlines()[0][:200]})")
    for kind, graph_side, declared in (("input", model.graph.input, inputs), ("output", model.graph.output, outputs)):
        if len(graph_side) != len(declared):
            problems.append(f"{where}: has {len(graph_side)} {kind}s, expected {len(declared)}")
            continue
        for value_info, want_info in zip(graph_side, declared):
            name, dtype, shape = graph_io(value_info)
            have = {"name": name, "dtype": dtype, "shape": shape}
            want = want_info.model_dump()
            for field in ("name", "dtype", "shape"):
                if have[field] != want[field]:
                    problems.append(
                        f"{where}: {kind} {field} is {have[field]!r} in the graph, {want[field]!r} in the manifest"
                    )
    return problems


def _spec_problems(key: str, entry: ModelEntry) -> list[str]:
    out = []
    for side, t, spec in (("input", entry.input, entry.input_spec), ("output", entry.output, entry.output_spec)):
        if list(t.shape[1:]) != [spec.channels, spec.height, spec.width]:
            out.append(
                f"models.{key}: {side} shape {t.shape} does not match its FeatureSpec "
                f"{spec.channels}x{spec.height}x{spec.width}"
            )
    return out


def _manifest_and_files(pack_dir: Path, trust, schema=None):
    """(manifest or None, problems, files whose presence or digest is wrong)."""
    try:
        manifest = load_manifest(pack_dir, schema)
    except PackError as exc:
        return None, [str(exc)], set()
    problems = []
    if trust is not None:
        from .signing import signature_problems

        problems += signature_problems(pack_dir, trust)
    files = file_problems(pack_dir, manifest)
    return manifest, problems + files, {line.split(":")[0] for line in files}


def check_pack(pack_dir: str | Path, trust: str | Path | None = None) -> tuple[Manifest | None, list[str]]:
    """(manifest, problems): every integrity problem of a group pack, in the order they were found."""
    pack_dir = Path(pack_dir)
    manifest, problems, bad = _manifest_and_files(pack_dir, trust)
    if manifest is None:
        return None, problems
    for key, entry in manifest.models.items():
        problems += _spec_problems(key, entry)
        if entry.file in bad:
            continue  # never parse a file whose digest or presence is wrong
        problems += onnx_problems(pack_dir / entry.file, entry, key)
    return manifest, problems


def check_agent_pack(pack_dir: str | Path, trust: str | Path | None = None):
    """(AgentManifest, problems) of an agent pack (fusion + decoder), with the same checks as a group pack."""
    from .agent_manifest import AgentManifest

    pack_dir = Path(pack_dir)
    manifest, problems, bad = _manifest_and_files(pack_dir, trust, AgentManifest)
    if manifest is not None and manifest.model.file not in bad:
        m = manifest.model
        problems += graph_problems(pack_dir / m.file, m.file, m.opset, [m.input], m.outputs)
    return manifest, problems


def require_intact(pack_dir: str | Path, trust: str | Path | None = None, agent: bool = False):
    """The manifest of an intact pack (an agent pack with ``agent``); otherwise a PackError listing every problem."""
    manifest, problems = (check_agent_pack if agent else check_pack)(pack_dir, trust)
    if problems:
        raise PackError(f"{pack_dir}: refused:\n  " + "\n  ".join(problems))
    return manifest
