"""Measured tables kept in markdown files (``docs/results.md``): one section per table, regenerated in place.

A results section is a block of lines between two markers, each alone on its line::

    <!-- stamp:results NAME -->
    | the | table |
    |---|---|
    | ... | ... |

    `COMMAND` — DATE, MACHINE
    <!-- /stamp:results NAME -->

The block holds the table, then the line naming the command that produced it,
the date it ran and the machine it ran on, and nothing else; headings and
prose around a table sit outside its markers, so regenerating the table keeps
them. ``NAME`` is lower case letters, digits, ``.``, ``_`` and ``-``, and names
one section per file.

:func:`update_section` replaces a section (or appends it at the end of the
file) in one atomic write (:mod:`stamp_deploy.atomic`), leaving every other
byte of the file as it was. A file whose markers are malformed (an opening
marker without its closing one, a closing marker without an opening one,
nested or repeated names, an HTML comment line that mentions ``stamp:results``
but is not a well-formed marker) is refused with :class:`ResultsFileError` naming the file and line,
before anything is written. :func:`machine_summary` describes the CPU a
measurement ran on.

Ground floor: imports only :mod:`stamp_deploy.atomic` (and the standard library).
"""

from __future__ import annotations

import datetime
import os
import platform
import re
from pathlib import Path

from .atomic import write_text

__all__ = ["ResultsFileError", "update_section", "read_section", "section_names", "machine_summary", "NAME_PATTERN"]

NAME_PATTERN = re.compile(r"[a-z0-9][a-z0-9._-]*")
_MARKER = re.compile(r"<!--\s*(/?)stamp:results\s+(\S+)\s*-->")
_TAG = "stamp:results"


class ResultsFileError(ValueError):
    """A results file's markers are malformed, or a section asked for is not there."""


def _check_name(name: str) -> str:
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ValueError(
            f"results section name {name!r}: use lower case letters, digits, '.', '_' and '-' "
            "(starting with a letter or digit)"
        )
    return name


def _opening(name: str) -> str:
    return f"<!-- {_TAG} {name} -->"


def _closing(name: str) -> str:
    return f"<!-- /{_TAG} {name} -->"


def _sections(text: str, where: str) -> dict[str, tuple[int, int]]:
    """``{name: (index of the opening marker line, index of the closing marker line)}``, checking every marker."""
    found: dict[str, tuple[int, int]] = {}
    open_name, open_line = None, -1
    for i, line in enumerate(text.splitlines()):
        if _TAG not in line or not line.lstrip().startswith("<!--"):
            continue
        m = _MARKER.fullmatch(line.strip())
        if m is None or not NAME_PATTERN.fullmatch(m.group(2)):
            raise ResultsFileError(
                f"{where}:{i + 1}: malformed results marker {line.strip()!r}; expected "
                f"'{_opening('NAME')}' or '{_closing('NAME')}' alone on the line"
            )
        closing, name = m.group(1) == "/", m.group(2)
        if not closing:
            if open_name is not None:
                raise ResultsFileError(
                    f"{where}:{i + 1}: section {name!r} opens inside section {open_name!r} "
                    f"(opened on line {open_line + 1}, never closed)"
                )
            if name in found:
                raise ResultsFileError(
                    f"{where}:{i + 1}: a second section {name!r} (the first is on line {found[name][0] + 1})"
                )
            open_name, open_line = name, i
        else:
            if open_name is None:
                raise ResultsFileError(
                    f"{where}:{i + 1}: closing marker of section {name!r} without its opening marker"
                )
            if name != open_name:
                raise ResultsFileError(
                    f"{where}:{i + 1}: closing marker of section {name!r}, but section {open_name!r} "
                    f"(line {open_line + 1}) is the one open"
                )
            found[name] = (open_line, i)
            open_name = None
    if open_name is not None:
        raise ResultsFileError(
            f"{where}:{open_line + 1}: section {open_name!r} is never closed (expected '{_closing(open_name)}')"
        )
    return found


def _single_line(what: str, value: str) -> str:
    if not isinstance(value, str) or not value.strip():
        raise ValueError(f"results section {what} must be a non-empty string, got {value!r}")
    if "\n" in value or "\r" in value:
        raise ValueError(f"results section {what} must be one line, got {value!r}")
    return value.strip()


def _date(when) -> str:
    if when is None:
        return datetime.date.today().isoformat()
    if isinstance(when, datetime.datetime):
        return when.date().isoformat()
    if isinstance(when, datetime.date):
        return when.isoformat()
    return _single_line("date", when)


def _block(name: str, markdown: str, command: str, when, machine: str | None) -> list[str]:
    if not isinstance(markdown, str) or not markdown.strip():
        raise ValueError(f"results section {name!r}: the markdown (the table) is empty")
    if _TAG in markdown:
        raise ValueError(f"results section {name!r}: the markdown must not contain results markers")
    command = _single_line("command", command)
    if "`" in command:
        raise ValueError(
            f"results section {name!r}: the command {command!r} contains a backtick; it is written as inline code"
        )
    stamp = f"`{command}` — {_date(when)}"
    if machine is None:
        machine = machine_summary()
    if machine:
        stamp += f", {_single_line('machine', machine)}"
    body = [line.rstrip() for line in markdown.strip("\n").splitlines()]
    return [_opening(name), *body, "", stamp, _closing(name)]


def update_section(
    path: str | Path, name: str, markdown: str, command: str, when=None, machine: str | None = None
) -> Path:
    """Write section ``name`` of the markdown file ``path``: ``markdown`` (the table), then the line
    ``` `COMMAND` — DATE, MACHINE ```.

    An existing section of that name is replaced; otherwise the section is
    appended at the end of the file (a missing file is created). Everything
    outside the section is left byte for byte as it was, and the file is
    replaced atomically. ``when``: a ``datetime.date``/``datetime`` or a
    string (default: today); ``machine``: a description of the CPU (default:
    :func:`machine_summary` of this machine; ``""`` leaves the machine out).
    Raises :class:`ResultsFileError` when the file's markers are malformed and
    ``ValueError`` for an invalid name, empty table or multi-line command.
    """
    path = Path(path)
    _check_name(name)
    block = _block(name, markdown, command, when, machine)
    text = _read(path) if path.exists() else ""
    sections = _sections(text, str(path))
    lines = text.splitlines(keepends=True)
    newline = "\r\n" if lines and lines[0].endswith("\r\n") else "\n"
    new = [line + newline for line in block]
    if name in sections:
        first, last = sections[name]
        lines[first : last + 1] = new
    else:
        if lines and not lines[-1].endswith(("\n", "\r")):
            lines[-1] += newline
        if lines and lines[-1].strip():
            lines.append(newline)
        lines.extend(new)
    write_text(path, "".join(lines))
    return path


def read_section(path: str | Path, name: str) -> str:
    """The lines between section ``name``'s markers (the table and its command line), without the markers."""
    path = Path(path)
    _check_name(name)
    text = _read(path)
    sections = _sections(text, str(path))
    if name not in sections:
        raise ResultsFileError(f"{path}: no results section {name!r} (sections: {', '.join(sections) or 'none'})")
    first, last = sections[name]
    return "\n".join(text.splitlines()[first + 1 : last]) + "\n"


def section_names(path: str | Path) -> list[str]:
    """The names of the results sections of ``path``, in file order (the markers checked)."""
    path = Path(path)
    return list(_sections(_read(path), str(path)))


def _read(path: Path) -> str:
    """The file's text exactly as stored (no newline translation)."""
    try:
        return path.read_bytes().decode("utf-8")
    except UnicodeDecodeError as exc:
        raise ResultsFileError(f"{path}: not UTF-8 text ({exc})") from None


def _cpuinfo(text: str) -> tuple[str | None, set[str]]:
    model, flags = None, set()
    for line in text.splitlines():
        key, sep, value = line.partition(":")
        if not sep:
            continue
        key = key.strip().lower()
        if key == "model name" and model is None:
            model = value.strip() or None
        elif key in ("flags", "features") and not flags:
            flags = set(value.split())
    return model, flags


def machine_summary(cpuinfo: str | Path = "/proc/cpuinfo") -> str:
    """The CPU a measurement runs on, in one line: ``"MODEL, N cores, AVX2, AVX-512, VNNI"``.

    The model and instruction-set flags come from ``cpuinfo`` (Linux's
    ``/proc/cpuinfo``), else from :mod:`platform`; only the flags that decide
    the speed of onnxruntime's and torch's CPU kernels are named (AVX2,
    AVX-512, VNNI: the int8 dot product), or ``no AVX2``. ``N`` is the number
    of CPUs this process may run on.
    """
    try:
        text = Path(cpuinfo).read_text(encoding="utf-8", errors="replace")
    except OSError:
        text = ""
    model, flags = _cpuinfo(text)
    model = model or platform.processor() or platform.machine() or "unknown CPU"
    try:
        cores = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        cores = os.cpu_count() or 1
    names = []
    if "avx2" in flags:
        names.append("AVX2")
    if any(f.startswith("avx512") for f in flags):
        names.append("AVX-512")
    if {"avx512_vnni", "avx512vnni", "avx_vnni"} & flags:
        names.append("VNNI")
    if text and not names:
        names.append("no AVX2")
    return ", ".join([model, f"{cores} core" + ("s" if cores != 1 else ""), *names])
