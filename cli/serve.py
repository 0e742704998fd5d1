"""`stamp serve`: serve packs on the KServe ModelServer, REST and gRPC v2 (see :mod:`stamp_deploy.serve`)."""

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


def _server(engine, host: str, port: int, grpc_port: int, max_body_mib: int, log_requests: bool):
    try:
        from stamp_deploy.serve import StampServer
    except ImportError as exc:
        raise ValueError(
            f"stamp serve needs the serve extra (KServe): pip install 'stamp-deploy[serve]' ({exc})"
        ) from None
    try:
        return StampServer(
            engine,
            host=host,
            http_port=port,
            grpc_port=None if grpc_port < 0 else grpc_port,
            max_body_bytes=max_body_mib << 20,
            log_requests=log_requests,
        )
    except OSError as exc:
        raise ValueError(str(exc)) from None


@clean_errors
def serve(
    packs: List[Path] = typer.Argument(..., help="Pack folders to serve (one pack per collaboration group)."),
    host: str = typer.Option("127.0.0.1", "--host", help="Address to listen on (0.0.0.0: every interface)."),
    port: int = typer.Option(8080, "--port", help="REST port (0: any free port)."),
    grpc_port: int = typer.Option(8081, "--grpc-port", help="gRPC port (0: any free port; -1: no gRPC)."),
    trust: Optional[Path] = typer.Option(None, "--trust", help="Public key every pack must be signed with."),
    threads: int = typer.Option(2, "--threads", help="onnxruntime intra-op threads (shared by all models)."),
    fp16: bool = typer.Option(False, "--fp16", help="Run the packs' fp16-weight twins (export them with --fp16)."),
    max_body_mib: int = typer.Option(64, "--max-body-mib", help="Largest REST body and gRPC message accepted, in MiB."),
    log_requests: bool = typer.Option(False, "--log-requests", help="Log every request (KServe and uvicorn, INFO)."),
) -> None:
    """Serve packs as `<pack>.adapter` / `<pack>.reverter` models on KServe's ModelServer (REST and gRPC v2,
    Prometheus metrics at /metrics), for tritonclient or any KServe v2 client."""
    from stamp_deploy.runtime.engine import Engine
    from stamp_deploy.runtime.oip import ROLES, model_names

    if threads < 1:
        raise ValueError(f"--threads must be at least 1, got {threads}")
    if max_body_mib < 1:
        raise ValueError(f"--max-body-mib must be at least 1, got {max_body_mib}")
    engine = Engine(threads=threads, trust=trust, fp16=fp16)
    for pack_dir in packs:
        engine.load(pack_dir)  # a PackError/EngineError names the pack folder; @clean_errors: one line, exit 2
    server = _server(engine, host, port, grpc_port, max_body_mib, log_requests)
    server.start()
    for pack in engine.packs.values():
        for name, role in zip(model_names(pack.name), ROLES):
            entry = pack.entries[role]
            console.print(
                f"  {name}  [dim]{entry.input.name} {entry.input.shape} {entry.input.dtype} -> "
                f"{entry.output.name} {entry.output.shape} {entry.output.dtype}  (group {pack.group})[/]",
                highlight=False,
                soft_wrap=True,
            )
    grpc = f" and {server.grpc_address} (gRPC)" if server.grpc_address else ""
    console.print(
        f"serving {len(ROLES) * len(engine.packs)} models at {server.url} (REST){grpc}, metrics at "
        f"{server.url}/metrics (KServe ModelServer, Open Inference Protocol v2); Ctrl-C to stop",
        highlight=False,
        soft_wrap=True,
    )
    previous = signal.signal(signal.SIGTERM, _stop)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        console.print("stopping", highlight=False, soft_wrap=True)
    finally:
        signal.signal(signal.SIGTERM, previous)
        server.shutdown()
