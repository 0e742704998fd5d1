"""stamp_deploy.results: results sections of a markdown file, replaced or appended in place (real files)."""

from __future__ import annotations

import datetime
import re
from pathlib import Path

import pytest

from stamp_deploy.results import ResultsFileError, machine_summary, read_section, section_names, update_section

ROOT = Path(__file__).resolve().parents[1]
TABLE = "| a | b |\n|---|---:|\n| x | 0.5 |"
DAY = datetime.date(2026, 12, 15)

DOC = """# Results

Prose before.

## Accuracy

<!-- stamp:results accuracy -->
| old | table |
|---|---|
| 1 | 2 |

`stamp bench accuracy` — 2026-12-01, old machine
<!-- /stamp:results accuracy -->

Prose between, kept as it is.

<!-- stamp:results bandwidth -->
| bw |
|---|
| 9 |

`stamp bench bandwidth` — 2026-12-02
<!-- /stamp:results bandwidth -->

Trailing prose.
"""


def test_replace_keeps_everything_else(tmp_path):
    path = tmp_path / "results.md"
    path.write_text(DOC)
    update_section(
        path, "accuracy", TABLE, "stamp bench accuracy --markdown a.md", when=DAY, machine="AMD EPYC, 2 cores, AVX2"
    )
    expected = DOC.replace(
        "| old | table |\n|---|---|\n| 1 | 2 |\n\n`stamp bench accuracy` — 2026-12-01, old machine",
        TABLE + "\n\n`stamp bench accuracy --markdown a.md` — 2026-12-15, AMD EPYC, 2 cores, AVX2",
    )
    assert path.read_text() == expected
    assert read_section(path, "bandwidth") == "| bw |\n|---|\n| 9 |\n\n`stamp bench bandwidth` — 2026-12-02\n"
    assert section_names(path) == ["accuracy", "bandwidth"]


def test_replace_twice_is_stable(tmp_path):
    path = tmp_path / "results.md"
    path.write_text(DOC)
    update_section(path, "bandwidth", TABLE, "stamp bench bandwidth", when="2026-12-15", machine="")
    once = path.read_text()
    update_section(path, "bandwidth", TABLE, "stamp bench bandwidth", when="2026-12-15", machine="")
    assert path.read_text() == once
    assert read_section(path, "bandwidth") == TABLE + "\n\n`stamp bench bandwidth` — 2026-12-15\n"


def test_append_to_existing_file(tmp_path):
    path = tmp_path / "results.md"
    path.write_text("# Results\n\nSome prose without a newline at the end")
    update_section(
        path,
        "int8",
        TABLE,
        "stamp bench int8 --json int8.json",
        when=datetime.datetime(2026, 12, 15, 11, 4),
        machine="m",
    )
    assert path.read_text() == (
        "# Results\n\nSome prose without a newline at the end\n\n"
        "<!-- stamp:results int8 -->\n" + TABLE + "\n\n`stamp bench int8 --json int8.json` — 2026-12-15, m\n"
        "<!-- /stamp:results int8 -->\n"
    )


def test_append_creates_missing_file_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "new.md"
    update_section(path, "pack-size", TABLE + "\n\n", "stamp bench pack", when=DAY, machine="")
    assert (
        path.read_text()
        == "<!-- stamp:results pack-size -->\n"
        + TABLE
        + "\n\n`stamp bench pack` — 2026-12-15\n<!-- /stamp:results pack-size -->\n"
    )
    assert sorted(p.name for p in tmp_path.iterdir()) == ["new.md"]


def test_default_date_and_machine(tmp_path):
    path = tmp_path / "r.md"
    update_section(path, "serve", TABLE, "stamp bench serve PACK")
    last = read_section(path, "serve").splitlines()[-1]
    assert last == f"`stamp bench serve PACK` — {datetime.date.today().isoformat()}, {machine_summary()}"


def test_crlf_file_keeps_its_line_endings(tmp_path):
    path = tmp_path / "r.md"
    path.write_bytes(DOC.replace("\n", "\r\n").encode())
    update_section(path, "bandwidth", TABLE, "stamp bench bandwidth", when=DAY, machine="")
    data = path.read_bytes()
    assert b"\n" not in data.replace(b"\r\n", b"")
    assert read_section(path, "accuracy").startswith("| old | table |")


@pytest.mark.parametrize(
    "text, message",
    [
        ("<!-- stamp:results a -->\n| t |\n", r":1: section 'a' is never closed"),
        ("x\n<!-- /stamp:results a -->\n", r":2: closing marker of section 'a' without its opening marker"),
        (
            "<!-- stamp:results a -->\n<!-- stamp:results b -->\n<!-- /stamp:results b -->\n<!-- /stamp:results a -->\n",
            r":2: section 'b' opens inside section 'a'",
        ),
        (
            "<!-- stamp:results a -->\n<!-- /stamp:results b -->\n",
            r":2: closing marker of section 'b', but section 'a'",
        ),
        (
            "<!-- stamp:results a -->\n<!-- /stamp:results a -->\n<!-- stamp:results a -->\n<!-- /stamp:results a -->\n",
            r":3: a second section 'a'",
        ),
        ("<!-- stamp:results -->\n", r":1: malformed results marker"),
        ("<!-- stamp:results Accuracy -->\n<!-- /stamp:results Accuracy -->\n", r":1: malformed results marker"),
        ("<!--stamp:results a--> trailing\n", r":1: malformed results marker"),
    ],
)
def test_malformed_markers_are_refused_and_nothing_is_written(tmp_path, text, message):
    path = tmp_path / "bad.md"
    path.write_text(text)
    with pytest.raises(ResultsFileError, match=re.escape(str(path)) + message):
        update_section(path, "c", TABLE, "stamp bench pack", when=DAY, machine="")
    assert path.read_text() == text
    assert [p.name for p in tmp_path.iterdir()] == ["bad.md"]


def test_prose_mentioning_the_marker_is_not_a_marker(tmp_path):
    path = tmp_path / "r.md"
    path.write_text("Sections sit between `<!-- stamp:results NAME -->` markers.\n")
    update_section(path, "a", TABLE, "stamp bench pack", when=DAY, machine="")
    assert section_names(path) == ["a"]


def test_missing_section_is_named(tmp_path):
    path = tmp_path / "r.md"
    path.write_text(DOC)
    with pytest.raises(ResultsFileError, match=r"no results section 'efficiency' \(sections: accuracy, bandwidth\)"):
        read_section(path, "efficiency")


@pytest.mark.parametrize(
    "name, markdown, command, message",
    [
        ("Bad Name", TABLE, "stamp bench pack", "results section name 'Bad Name'"),
        ("a", "  \n", "stamp bench pack", "the markdown \\(the table\\) is empty"),
        ("a", TABLE + "\n<!-- /stamp:results a -->", "stamp bench pack", "must not contain results markers"),
        ("a", TABLE, "stamp bench pack\nrm -rf /", "command must be one line"),
        ("a", TABLE, "stamp `bench`", "contains a backtick"),
    ],
)
def test_invalid_arguments(tmp_path, name, markdown, command, message):
    path = tmp_path / "r.md"
    with pytest.raises(ValueError, match=message):
        update_section(path, name, markdown, command, when=DAY, machine="")
    assert not path.exists()


def _cpuinfo(tmp_path, model, flags) -> Path:
    path = tmp_path / "cpuinfo"
    block = f"processor\t: 0\nvendor_id\t: x\nmodel name\t: {model}\nflags\t\t: {flags}\n\n"
    path.write_text(block + block.replace("processor\t: 0", "processor\t: 1"))
    return path


@pytest.mark.parametrize(
    "flags, named",
    [
        ("fpu sse2 avx avx2 avx512f avx512bw avx512_vnni", "AVX2, AVX-512, VNNI"),
        ("fpu sse2 avx avx2 fma", "AVX2"),
        ("fpu sse2 avx avx2 avx_vnni", "AVX2, VNNI"),
        ("fpu sse2", "no AVX2"),
    ],
)
def test_machine_summary_from_cpuinfo(tmp_path, flags, named):
    summary = machine_summary(_cpuinfo(tmp_path, "Intel(R) Xeon(R) Platinum 8480C", flags))
    model, cores, *rest = summary.split(", ")
    assert model == "Intel(R) Xeon(R) Platinum 8480C"
    assert re.fullmatch(r"\d+ cores?", cores)
    assert ", ".join(rest) == named


def test_machine_summary_of_this_machine_and_without_cpuinfo(tmp_path):
    here = machine_summary()
    assert re.search(r", \d+ cores?", here) and "\n" not in here
    elsewhere = machine_summary(tmp_path / "missing")
    assert re.search(r", \d+ cores?$", elsewhere)


def test_results_doc_sections_are_well_formed():
    path = ROOT / "docs" / "results.md"
    names = section_names(path)
    assert len(names) >= 8
    for name in names:
        body = read_section(path, name).splitlines()
        tables = [line for line in body if not line.startswith(("#", "**")) and line]  # headings of blocks aside
        assert tables and tables[0].startswith("|"), f"section {name}: starts with a table"
        assert body[-2] == "", f"section {name}: a blank line before the command line"
        assert re.fullmatch(r"`[^`]+` — \d{4}-\d{2}-\d{2}(, .+)?", body[-1]), f"section {name}: {body[-1]!r}"
