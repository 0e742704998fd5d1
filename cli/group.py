"""`stamp group ...`: collaboration groups, their admission decisions, and the credentials of admitted members."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Optional

import typer
from rich.console import Console

from .errors import clean_errors

app = typer.Typer(
    help="Collaboration groups: a protocol plus a membership rule; the credentials of their members.",
    no_args_is_help=True,
)
console = Console()


@app.command()
@clean_errors
def admit(
    groups_file: Path = typer.Argument(..., help="Groups file (JSON)."),
    as_json: bool = typer.Option(False, "--json", help="Print the decisions as JSON."),
) -> None:
    """Decide every candidate's admission from its fit.json and say why; exit 1 if any is refused."""
    from stamp_deploy.cfa.groups import resolve_members

    _, decisions = resolve_members(groups_file)
    refused = 0
    if as_json:
        typer.echo(
            json.dumps(
                {g: {a: {"admitted": ok, "reasons": r} for a, (ok, r, _) in d.items()} for g, d in decisions.items()},
                indent=2,
            )
        )
    for g, d in decisions.items():
        for a, (ok, reasons, _) in d.items():
            refused += not ok
            if not as_json:
                console.print(f"[bold]{g}[/] <- {a}: " + ("[green]admitted[/]" if ok else "[red]refused[/]"))
                for r in reasons:
                    console.print(f"    {r}", highlight=False)
    raise typer.Exit(1 if refused else 0)


@app.command()
@clean_errors
def authority(
    group: str = typer.Option(..., "--group", help="The collaboration group this authority admits members to."),
    out: Path = typer.Option(Path("keys"), "--out", help="Folder for NAME.pem (private) and NAME.pub."),
    name: Optional[str] = typer.Option(None, "--name", help="Key file name stem (default GROUP-authority)."),
) -> None:
    """Make a group's authority key pair (P-256): NAME.pem issues and revokes credentials (keep it), NAME.pub goes to
    every vehicle of the group (Engine.trust_group)."""
    from stamp_deploy.pack.signing import generate_keys
    from stamp_deploy.runtime.trust import authority_key_id, load_public_key

    stem = name or f"{group}-authority"
    if not re.fullmatch(r"[A-Za-z0-9][A-Za-z0-9._-]*", stem):
        raise ValueError(
            f"key name {stem!r}: use letters, digits, '.', '_' and '-' (pass --name for a group whose name is not one)"
        )
    priv, pub = generate_keys(out, stem)
    key_id = authority_key_id(load_public_key(pub)).hex()
    console.print(
        f"authority of group {group!r}, key id {key_id}: wrote {priv} (private: issues and revokes "
        f"credentials, keep it) and {pub} (give it to every vehicle of the group)",
        highlight=False,
        soft_wrap=True,
    )


@app.command()
@clean_errors
def credential(
    authority_key: Path = typer.Option(
        ..., "--authority", help="The group's authority private key (`stamp group authority`)."
    ),
    group: str = typer.Option(..., "--group", help="The group the member is admitted to."),
    member: str = typer.Option(..., "--member", help="The member's id: the sender its messages name."),
    member_key: Path = typer.Option(
        ..., "--member-key", help="The member's public key (NAME.pub of `stamp keys generate`)."
    ),
    pack: Optional[Path] = typer.Option(
        None,
        "--pack",
        help="The member's pack of the group: the protocol id and version and the model it runs are its.",
    ),
    protocol_id: Optional[str] = typer.Option(None, "--protocol-id", help="The protocol id (instead of --pack)."),
    protocol_version: Optional[str] = typer.Option(
        None, "--protocol-version", help="The protocol version (with --protocol-id)."
    ),
    model: Optional[str] = typer.Option(
        None,
        "--model",
        help="The model the member runs, its pack's agent ref (with --protocol-id; from --pack otherwise).",
    ),
    days: Optional[float] = typer.Option(
        None, "--days", help="Valid for this many days from --not-before (default 30)."
    ),
    not_after: Optional[str] = typer.Option(
        None, "--not-after", help="Valid until this ISO 8601 time (instead of --days; UTC unless it names a zone)."
    ),
    not_before: Optional[str] = typer.Option(None, "--not-before", help="Valid from this ISO 8601 time (default now)."),
    out: Path = typer.Option(..., "--out", help="The credential file to write (binary, about 180 bytes)."),
) -> None:
    """Issue an admitted member its credential: its public key, group, protocol, the model it runs and validity,
    signed by the group's authority. The member's engine sends it with every message (Engine.identify); receivers'
    guards judge its messages by that model's calibration."""
    import time

    from stamp_deploy.atomic import write_bytes
    from stamp_deploy.runtime.trust import issue_credential, read_credential

    if pack is not None and (protocol_id or protocol_version or model):
        raise ValueError("give --pack or --protocol-id/--protocol-version/--model, not both")
    if pack is not None:
        from stamp_deploy.pack.manifest import load_manifest

        manifest = load_manifest(pack)
        if manifest.group != group:
            raise ValueError(f"{pack}: a pack of group {manifest.group!r}, not {group!r}")
        protocol_id, protocol_version, model = manifest.protocol.id, manifest.protocol.version, manifest.agent.ref
    elif not (protocol_id and protocol_version and model):
        raise ValueError(
            "the protocol and model: give --pack PACK_DIR (the member's pack), or --protocol-id, "
            "--protocol-version and --model"
        )
    if days is not None and not_after is not None:
        raise ValueError("give --days or --not-after, not both")
    start = _iso_seconds("--not-before", not_before) if not_before else time.time()
    if not_after is not None:
        end = _iso_seconds("--not-after", not_after)
    else:
        span = 30.0 if days is None else days
        if not span > 0:
            raise ValueError(f"--days must be > 0, got {days}")
        end = start + span * 86400.0
    data = issue_credential(
        authority_key, member_key, member, group, protocol_id, protocol_version, start, end, model=model
    )
    write_bytes(out, data)
    c = read_credential(data)
    console.print(
        f"credential {c.id} for {member!r} in group {group!r} ({protocol_id} v{protocol_version}, model "
        f"{model}), valid "
        f"{_iso(c.not_before_ms)} to {_iso(c.not_after_ms)}: wrote {out} ({len(data)} bytes)",
        highlight=False,
        soft_wrap=True,
    )


@app.command()
@clean_errors
def revoke(
    authority_key: Path = typer.Option(..., "--authority", help="The group's authority private key."),
    credential_file: Path = typer.Option(..., "--credential", help="The credential to revoke."),
    list_file: Path = typer.Option(
        ..., "--list", help="The group's revocation list (created when missing, else extended)."
    ),
) -> None:
    """Revoke a credential: add it to the group's signed revocation list, with the next sequence number (written
    atomically). Vehicles load the list with Engine.load_revocations."""
    import time

    from stamp_deploy.runtime.trust import read_credential
    from stamp_deploy.runtime.trust import revoke as revoke_credential

    if not credential_file.is_file():
        raise FileNotFoundError(f"{credential_file}: no such credential file")
    data = credential_file.read_bytes()
    rl, changed = revoke_credential(list_file, authority_key, data, time.time())
    c = read_credential(data)
    if not changed:
        console.print(
            f"credential {c.id} of {c.member!r} is already revoked in {list_file} (#{rl.sequence}); left as it is",
            highlight=False,
            soft_wrap=True,
        )
        return
    console.print(
        f"revoked credential {c.id} of {c.member!r} in group {rl.group!r}: wrote {list_file} "
        f"(#{rl.sequence}, {len(rl.revoked)} revoked)",
        highlight=False,
        soft_wrap=True,
    )


def _iso_seconds(option: str, text: str) -> float:
    """An ISO 8601 time as seconds since the epoch (UTC unless it names a zone)."""
    import datetime

    try:
        t = datetime.datetime.fromisoformat(text.strip())
    except ValueError:
        raise ValueError(
            f"{option} {text!r}: not an ISO 8601 time (e.g. 2030-01-31 or 2030-01-31T12:00:00+01:00)"
        ) from None
    if t.tzinfo is None:
        t = t.replace(tzinfo=datetime.timezone.utc)
    return t.timestamp()


def _iso(ms: int) -> str:
    import datetime

    return datetime.datetime.fromtimestamp(ms / 1000, datetime.timezone.utc).isoformat(timespec="seconds")
