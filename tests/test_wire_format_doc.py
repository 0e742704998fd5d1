"""docs/formats/wire-message.md, the normative text of the wire format, says what the code does: its versions,
magics, limits, byte sizes, metadata keys, codec tags, revocation list keys and refusal reasons are read from the
page and compared with the code's constants (and, where the code has no constant, with what the code does)."""

from __future__ import annotations

import functools
import inspect
import itertools
import json
import re
from pathlib import Path

import pytest
from cryptography.hazmat.primitives.asymmetric import ec

from stamp_deploy.runtime import codecs, message
from stamp_deploy.runtime.reception import REASONS as RECEPTION_REASONS
from stamp_deploy.runtime.reception import Limits
from stamp_deploy.runtime.trust import (
    CLOCK_SKEW_S,
    CREDENTIAL_MAGIC,
    CREDENTIAL_VERSION,
    ENVELOPE_MAGIC,
    ENVELOPE_VERSION,
    FRESHNESS_WINDOW_S,
    KEY_ID_BYTES,
    MAX_REVOCATIONS_BYTES,
    POINT_BYTES,
    REASONS,
    REVOCATIONS_FORMAT,
    REVOCATIONS_VERSION,
    SIGNATURE_BYTES,
    GroupTrust,
    TrustError,
    envelope_overhead,
    issue_credential,
    sign_revocations,
)
from stamp_deploy.runtime.trust.credentials import _TIME
from stamp_deploy.runtime.trust.envelope import _ENVELOPE_PREFIX
from stamp_deploy.runtime.trust.revocation import _BODY_KEYS

ROOT = Path(__file__).resolve().parents[1]
DOC = ROOT / "docs" / "formats" / "wire-message.md"
_HEADING = re.compile(r"^(#{1,6})\s+(.*?)\s*$", re.MULTILINE)


_AUTHORITY, _MEMBER = ec.generate_private_key(ec.SECP256R1()), ec.generate_private_key(ec.SECP256R1())


def _credential(member: str = "a") -> bytes:
    return issue_credential(_AUTHORITY, _MEMBER.public_key(), member, "b", "c", "d", 0.0, 1.0, model="e")


def _string_limit() -> int:
    """The longest credential string the code issues, in bytes."""
    for n in range(1, 4096):
        try:
            _credential("x" * (n + 1))
        except TrustError:
            return n
    raise AssertionError("no limit on credential strings")


@functools.cache
def code_constants() -> dict[str, object]:
    """What each row of the page's Constants table must say, from the code."""
    return {
        "message format version": message.MESSAGE_VERSION,
        "message `format`": message.FORMAT,
        "header length prefix, bytes": message._PREFIX,
        "header length limit, bytes (64 KiB)": message.MAX_HEADER_BYTES,
        "header alignment written, bytes": message._ALIGN,
        "payload limit by default, bytes (64 MiB)": message.MAX_PAYLOAD_BYTES,
        "tensor dimension limit": message.MAX_DIM,
        "identifying string limit, code points": message.MAX_STRING_CHARS,
        "feature tensor key": codecs.TENSOR_KEY,
        "cell index tensor key": codecs.INDEX_KEY,
        "credential magic": CREDENTIAL_MAGIC.decode("ascii"),
        "credential version": CREDENTIAL_VERSION,
        "credential string limit, bytes": _string_limit(),
        "credential fixed bytes (beyond the strings)": len(_credential()) - len("abcde"),
        "signed envelope magic": ENVELOPE_MAGIC.decode("ascii"),
        "signed envelope version": ENVELOPE_VERSION,
        "signed envelope prefix, bytes": _ENVELOPE_PREFIX,
        "revocation list `format`": REVOCATIONS_FORMAT,
        "revocation list version": REVOCATIONS_VERSION,
        "revocation list size limit, bytes (16 MiB)": MAX_REVOCATIONS_BYTES,
        "authority key id, bytes": KEY_ID_BYTES,
        "signature, bytes": SIGNATURE_BYTES,
        "public key point, bytes": POINT_BYTES,
        "validity time, bytes": _TIME,
        "freshness window by default, s": FRESHNESS_WINDOW_S,
        "clock skew by default, s": CLOCK_SKEW_S,
        "replay cache capacity by default": inspect.signature(GroupTrust).parameters["replay_capacity"].default,
    }


# --------------------------------------------------------------------------- reading the page


def _sections(text: str) -> dict[str, str]:
    """{heading text: the body up to the next heading}."""
    heads = list(_HEADING.finditer(text))
    return {
        m.group(2): text[m.end() : heads[i + 1].start() if i + 1 < len(heads) else len(text)]
        for i, m in enumerate(heads)
    }


def _section(text: str, start: str) -> str:
    found = [body for head, body in _sections(text).items() if head.startswith(start)]
    assert len(found) == 1, f"{DOC.name}: expected one section whose heading starts with {start!r}, found {len(found)}"
    return found[0]


def _table(body: str) -> list[list[str]]:
    """The cells of the first markdown table in ``body``, less its header and separator rows."""
    lines = body.splitlines()
    first = next((i for i, line in enumerate(lines) if line.startswith("|")), len(lines))
    rows = list(itertools.takewhile(lambda line: line.startswith("|"), lines[first:]))
    assert len(rows) >= 3 and set(rows[1]) <= set("|-: "), f"{DOC.name}: no table in {body[:80]!r}"
    return [[c.strip() for c in row.strip().strip("|").split("|")] for row in rows[2:]]


def _ticked(cell: str) -> list[str]:
    return re.findall(r"`([^`]*)`", cell)


def _fenced(body: str) -> list[list[str]]:
    """The rows of the first fenced block in ``body`` (a layout: offset, size, content), split on runs of spaces."""
    block = re.search(r"```\n(.*?)```", body, re.DOTALL)
    assert block, f"{DOC.name}: no layout block in {body[:80]!r}"
    return [re.split(r"\s{2,}", line.strip(), maxsplit=2) for line in block.group(1).splitlines()[1:] if line.strip()]


def _size(layout: list[list[str]], content: str) -> int:
    rows = [r for r in layout if len(r) == 3 and r[2].startswith(content)]
    assert len(rows) == 1, f"{DOC.name}: expected one layout row starting {content!r}, found {len(rows)}"
    return int(rows[0][1])


def _prose(text: str) -> str:
    return re.sub(r"\s+", " ", text)


# --------------------------------------------------------------------------- the checks, on any text of the page


def check_constants_table(text: str) -> None:
    rows = _table(_section(text, "Constants"))
    doc = {name: json.loads(_ticked(value)[0]) for name, value in rows}
    code = code_constants()
    assert sorted(doc) == sorted(code), (
        f"{DOC.name}, Constants: rows {sorted(set(doc) - set(code))} are not "
        f"checked here, rows {sorted(set(code) - set(doc))} are missing"
    )
    wrong = {name: (doc[name], code[name]) for name in code if doc[name] != code[name]}
    assert not wrong, f"{DOC.name}, Constants: (the page, the code) differ: {wrong}"


def check_versions_and_layouts(text: str) -> None:
    heads = {m.group(2) for m in _HEADING.finditer(text)}
    for title, version in (
        ("Wire message format", message.MESSAGE_VERSION),
        ("Credential", CREDENTIAL_VERSION),
        ("Signed envelope", ENVELOPE_VERSION),
        ("Revocation list", REVOCATIONS_VERSION),
    ):
        assert f"{title} (version {version})" in heads, f"{DOC.name}: no heading '{title} (version {version})'"
    layout = _fenced(_section(text, "Byte layout"))
    assert _size(layout, "N, the header length") == message._PREFIX
    cred = _fenced(_section(text, "Credential"))
    assert _size(cred, f'magic "{CREDENTIAL_MAGIC.decode()}"') == len(CREDENTIAL_MAGIC)
    assert _size(cred, f"version: {CREDENTIAL_VERSION}") == 1
    for content, size in (
        ("the member's public key", POINT_BYTES),
        ("not_before", _TIME),
        ("not_after", _TIME),
        ("authority key id", KEY_ID_BYTES),
        ("the authority's signature", SIGNATURE_BYTES),
    ):
        assert _size(cred, content) == size, f"{DOC.name}, Credential: {content} is not {size} bytes"
    strings = [r for r in cred if r[1].startswith("1 + n")]
    fixed = sum(int(r[1]) for r in cred if r[1].isdigit()) + len(strings)
    assert len(strings) == 5 and f"A credential is `{fixed} + n1 + n2 + n3 + n4 + n5` bytes" in text
    assert fixed == len(_credential()) - len("abcde")
    env = _fenced(_section(text, "Signed envelope"))
    assert _size(env, f'magic "{ENVELOPE_MAGIC.decode()}"') == len(ENVELOPE_MAGIC)
    assert _size(env, f"version: {ENVELOPE_VERSION}") == 1
    prefix = sum(int(r[1]) for r in env if r[1].isdigit() and "signature" not in r[2])
    assert prefix == _ENVELOPE_PREFIX and _size(env, "the sender's signature") == SIGNATURE_BYTES
    cred_bytes = _credential()
    assert f"The envelope adds `{prefix + SIGNATURE_BYTES} + L`" in _prose(text)
    assert envelope_overhead(cred_bytes) == prefix + SIGNATURE_BYTES + len(cred_bytes)


def check_prose_numbers(text: str) -> None:
    """The numbers the sections' prose states, each where it states it."""
    prose = _prose(text)
    said = [
        (r"`0 < N <= (\d+)`", message.MAX_HEADER_BYTES),
        (r"each dimension 1 to (\d+)", message.MAX_DIM),
        (r"at most (\d+) Unicode code points", message.MAX_STRING_CHARS),
        (r"payload limit \((\d+) MiB", message.MAX_PAYLOAD_BYTES // 2**20),
        (r"so that `8 \+ N` is a multiple of (\d+)", message._ALIGN),
        (r"as (\d+) bytes `r \|\| s`", SIGNATURE_BYTES),
        (r"first (\d+) bytes of SHA-256 of the authority's public key", KEY_ID_BYTES),
        (r"signature \(`r \|\| s`, low S\) as (\d+) lowercase hex digits", 2 * SIGNATURE_BYTES),
        (r"the authority key id, (\d+) lowercase hex digits", 2 * KEY_ID_BYTES),
        (r"A JSON file of at most (\d+) MiB", MAX_REVOCATIONS_BYTES // 2**20),
        (r"window (\d+) ms", round(FRESHNESS_WINDOW_S * 1000)),
        (r"skew (\d+) ms by default", round(CLOCK_SKEW_S * 1000)),
        (r"at most ([\d,]+) of them", inspect.signature(GroupTrust).parameters["replay_capacity"].default),
    ]
    for pattern, value in said:
        found = [int(m.replace(",", "")) for m in re.findall(pattern, prose)]
        assert found, f"{DOC.name} no longer says /{pattern}/"
        assert set(found) == {value}, f"{DOC.name} says /{pattern}/ with {found}, the code has {value}"


def check_metadata_and_codecs(text: str) -> None:
    header = _table(_section(text, "Header"))
    keys = [_ticked(row[0])[0] for row in header]
    assert tuple(keys) == message._METADATA_KEYS, f"{DOC.name}, Header: metadata keys {keys}"
    value = {k: row[1] for k, row in zip(keys, header)}
    assert _ticked(value["format"])[0] == json.dumps(message.FORMAT)
    assert _ticked(value["version"])[0] == json.dumps(str(message.MESSAGE_VERSION))
    assert tuple(_ticked(value["codec"])) == codecs.TAGS == message.CODECS
    names, tags = [], []
    for name_cell, tag_cell, keys_cell, _ in _table(_section(text, "Codecs")):
        (tag,) = _ticked(tag_cell)
        tags += [tag] if tag not in tags else []
        for name in _ticked(name_cell):
            codec = codecs.get_codec(name)
            assert codec.tag == tag, f"{DOC.name}, Codecs: {name} has wire tag {codec.tag}, not {tag}"
            assert tuple(_ticked(keys_cell)) == codec.metadata_keys, (
                f"{DOC.name}, Codecs: {name} adds {codec.metadata_keys}, not {_ticked(keys_cell)}"
            )
            assert codecs.tag_codec(tag).metadata_keys == codec.metadata_keys
            names.append(name)
    assert tuple(names) == codecs.NAMES and tuple(tags) == codecs.TAGS, f"{DOC.name}, Codecs: {names}, {tags}"


def check_revocations_and_reasons(text: str) -> None:
    body = _table(_section(text, "Revocation list"))
    keys = [_ticked(row[0])[0] for row in body]
    assert tuple(keys) == _BODY_KEYS, f"{DOC.name}, Revocation list: body keys {keys}"
    value = {k: row[1] for k, row in zip(keys, body)}
    assert json.loads(_ticked(value["format"])[0]) == REVOCATIONS_FORMAT
    assert json.loads(_ticked(value["version"])[0]) == REVOCATIONS_VERSION
    signed = json.loads(sign_revocations(_AUTHORITY, "g", 1, [], 0.0))
    assert sorted(signed) == ["body", "signature"] and list(signed["body"]) == keys
    steps = [(int(number), _ticked(reasons)) for number, _, reasons in _table(_section(text, "Verifying"))]
    assert [n for n, _ in steps] == list(range(1, len(steps) + 1)), f"{DOC.name}, Verifying: steps {steps}"
    in_order = list(dict.fromkeys(r for _, rs in steps for r in rs))
    assert in_order == list(REASONS), f"{DOC.name}, Verifying: reasons {in_order}, the code's {list(REASONS)}"


def check_receiving_a_frame(text: str) -> None:
    """Every reason of the engine's receive path is in the table of its steps, and the table names no other."""
    named = {r for row in _table(_section(text, "Receiving a frame")) for r in _ticked(row[-1]) if r != "guard:<test>"}
    engine_own = set(RECEPTION_REASONS) - set(REASONS)
    guard = {r for r in engine_own if r.startswith("guard:")}
    assert named - set(RECEPTION_REASONS) == set(), (
        f"{DOC.name}, Receiving a frame: unknown {named - set(RECEPTION_REASONS)}"
    )
    assert engine_own - guard <= named, f"{DOC.name}, Receiving a frame: lacks {sorted(engine_own - guard - named)}"
    tested = {f"guard:{r[0].strip('`').lower()}" for r in _table(_section(text, "The guard"))}
    assert guard <= tested, f"{DOC.name}, The guard: lacks the tests of {sorted(guard - tested)}"
    for name, value in (("max_messages", Limits.max_messages), ("max_senders", Limits.max_senders)):
        assert f"`Limits.{name}` ({value}" in text, f"{DOC.name}, Receiving a frame: Limits.{name} is {value}"


CHECKS = [
    check_constants_table,
    check_versions_and_layouts,
    check_prose_numbers,
    check_metadata_and_codecs,
    check_revocations_and_reasons,
    check_receiving_a_frame,
]


@pytest.mark.parametrize("check", CHECKS, ids=lambda c: c.__name__)
def test_the_wire_format_page_says_what_the_code_does(check):
    check(DOC.read_text(encoding="utf-8"))


@pytest.mark.parametrize(
    "check, old, new",
    [
        (check_constants_table, "(64 KiB) | `65536` |", "(64 KiB) | `65535` |"),
        (check_constants_table, "| signature, bytes | `64` |\n", ""),
        (check_versions_and_layouts, "## Credential (version 2)", "## Credential (version 3)"),
        (check_versions_and_layouts, "33       the member's public key", "32       the member's public key"),
        (check_prose_numbers, "window 200 ms", "window 100 ms"),
        (
            check_metadata_and_codecs,
            "| `grid`, `cells`, `fill`, `scale`, `zero_point` |",
            "| `grid`, `cells`, `fill` |",
        ),
        (check_metadata_and_codecs, "| `sender` |", "| `origin` |"),
        (check_revocations_and_reasons, "`expired`, `not-yet-valid`", "`expired`, `not-valid-yet`"),
        (check_revocations_and_reasons, "| `issued_ms` |", "| `issued` |"),
    ],
)
def test_a_page_that_drifted_from_the_code_fails(check, old, new):
    text = DOC.read_text(encoding="utf-8")
    assert old in text, f"{DOC.name} no longer contains {old!r}: update this test"
    with pytest.raises(AssertionError):
        check(text.replace(old, new, 1))
