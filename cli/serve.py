"""`stamp serve`: serve packs over the KServe v2 / Triton HTTP API (see :mod:`stamp_deploy.runtime.server`)."""

from __future__ import annotations

import signal
from pathlib import Path
from typing import List, Optional

import typer
from rich.console import Console

from .errors import clean_errors

console = Console()


def _stop(signum, frame) -> None:
    raise KeyboardInterrupt  # SIGTERM stops the server as Ctrl-C does


@clean_errors
def serve(
    packs: List[Path] = typer.Argument(..., help="Pack folders to serve (one pack per collaboration group)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on (0.0.0.0: every interface)."),
    port: int = typer.Option(8000, "--port", help="TCP port (0: any free port)."),
    trust: Optional[Path] = typer.Option(None, "--trust", help="Public key every pack must be signed with."),
    threads: int = typer.Option(2, "--threads", help="onnxruntime intra-op threads (shared by all models)."),
    fp16: bool = typer.Option(False, "--fp16", help="Run the packs' fp16-weight twins (export them with --fp16)."),
    max_body_mib: int = typer.Option(64, "--max-body-mib", help="Largest request body accepted, in MiB."),
) -> None:
    """Serve packs as `<pack>.adapter` / `<pack>.reverter` models, for tritonclient or any KServe v2 client."""
    from stamp_deploy.runtime.engine import Engine
    from stamp_deploy.runtime.server import StampServer, model_names

    if threads < 1:
        raise ValueError(f"--threads must be at least 1, got {threads}")
    if max_body_mib < 1:
        raise ValueError(f"--max-body-mib must be at least 1, got {max_body_mib}")
    engine = Engine(threads=threads, trust=trust, fp16=fp16)
    for pack_dir in packs:
        engine.load(pack_dir)  # a PackError/EngineError names the pack folder; @clean_errors: one line, exit 2
    try:
        server = StampServer(engine, host=host, port=port, max_body_bytes=max_body_mib << 20)
    except OSError as exc:
        raise ValueError(f"cannot listen on {host}:{port}: {exc.strerror or exc}") from None
    for pack in engine.packs.values():
        for name in model_names(pack.name):
            entry = pack.entries[name.rsplit(".", 1)[1]]
            console.print(f"  {name}  [dim]{entry.input.name} {entry.input.shape} {entry.input.dtype} -> "
                          f"{entry.output.name} {entry.output.shape} {entry.output.dtype}  (group {pack.group})[/]",
                          highlight=False, soft_wrap=True)
    console.print(f"serving {2 * len(engine.packs)} models at {server.url} (KServe v2 / Triton HTTP API); Ctrl-C to stop",
                  highlight=False, soft_wrap=True)
    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        console.print("stopping", highlight=False, soft_wrap=True)
    finally:
        signal.signal(signal.SIGTERM, previous)
        server.shutdown()
