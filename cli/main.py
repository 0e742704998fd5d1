"""The `stamp` command line: thin wrappers over stamp_deploy."""

from __future__ import annotations

import typer

from stamp_deploy.version import __version__

from . import (
    agent_pack,
    bench,
    bench_adversarial,
    bench_baselines,
    bench_frame,
    bench_trust,
    demo,
    evaluate,
    fit,
    group,
    pack,
    schemas,
    serve,
    verify,
    world,
    zoo,
)

app = typer.Typer(
    help="stamp: heterogeneous collaborative perception with STAMP adapters and reverters.",
    no_args_is_help=True,
    add_completion=False,
)
app.command("demo")(demo.demo)
app.add_typer(world.app, name="world")
app.add_typer(zoo.app, name="zoo")
app.add_typer(evaluate.app, name="eval")
app.command("fit-adapter")(fit.fit_adapter)
app.add_typer(group.app, name="group")
app.command("export")(pack.export)
app.command("export-agent")(agent_pack.export_agent)
app.command("verify")(verify.verify)
app.add_typer(pack.keys_app, name="keys")
bench_baselines.register(bench.app)  # accuracy, efficiency
bench_adversarial.register(bench.app)  # adversarial
bench_frame.register(bench.app)  # frame, flood
bench_trust.register(bench.app)  # trust
app.add_typer(bench.app, name="bench")
app.command("serve")(serve.serve)
app.command("schemas")(schemas.schemas)


def _version(value: bool) -> None:
    if value:
        typer.echo(f"stamp {__version__}")
        raise typer.Exit()


@app.callback()
def main(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """stamp: heterogeneous collaborative perception with STAMP adapters and reverters."""


def run() -> None:
    app()


if __name__ == "__main__":
    run()
