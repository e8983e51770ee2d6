"""The user guide: README.md and docs/ stay short, their links resolve, the quick start is the
command CI runs, the README's results are the committed report's, and docs/benchmarks.md is
what ``bench/make_docs.py`` generates from the benchmark results."""

from __future__ import annotations

import importlib
import json
import math
import re
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
README = REPO / "README.md"
DOCS = sorted((REPO / "docs").glob("*.md"))
README_MAX_LINES = 200
# The quick start is a contract (CI and users copy it): these two lines, character for character.
QUICK_START = [
    "python3 -m venv .venv && . .venv/bin/activate && pip install -e . && "
    "python -m run.draw --sim --drawing data/drawings/heart.svg --yes",
    "python3 -m venv .venv && . .venv/bin/activate && pip install -e '.[test]' && python -m pytest -q",
]
LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")
FENCE = "```"


@pytest.fixture(scope="module")
def make_docs():
    """``bench/make_docs.py`` as a module (bench/ is a folder of scripts, not a package)."""
    sys.path.insert(0, str(REPO / "bench"))
    try:
        yield importlib.import_module("make_docs")
    finally:
        sys.path.remove(str(REPO / "bench"))


def prose_lines(text: str) -> list[str]:
    """The lines of a Markdown text outside fenced code blocks."""
    out, fenced = [], False
    for line in text.splitlines():
        if line.startswith(FENCE):
            fenced = not fenced
        elif not fenced:
            out.append(line)
    return out


def section(text: str, heading: str) -> str:
    """The text under ``## heading`` up to the next ``## `` heading."""
    match = re.search(rf"^## {re.escape(heading)}\n(.*?)(?=^## |\Z)", text, flags=re.S | re.M)
    assert match, f"README has no '## {heading}' section"
    return match.group(1)


def quick_start_commands(readme: str) -> list[str]:
    """The command lines of the Quick start section's code block (comments left out)."""
    block = section(readme, "Quick start").split(FENCE)[1]
    return [line for line in block.splitlines()[1:] if line.strip() and not line.startswith("#")]


def slug(heading: str) -> str:
    """GitHub's anchor of a Markdown heading: lower case, punctuation dropped, spaces as '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors(path: Path) -> set[str]:
    return {slug(line.lstrip("#")) for line in prose_lines(path.read_text()) if line.startswith("#")}


def test_readme_is_at_most_200_lines():
    n = len(README.read_text().splitlines())
    assert n <= README_MAX_LINES, f"README.md has {n} lines; move detail into docs/"


def test_quick_start_is_the_two_contract_commands():
    assert quick_start_commands(README.read_text()) == QUICK_START


def test_quick_start_test_command_is_what_ci_runs():
    ci = (REPO / ".ci" / "run").read_text()
    commands = [line.strip() for line in ci.splitlines() if line.strip() and not line.lstrip().startswith("#")]
    test_command = quick_start_commands(README.read_text())[1]
    assert commands[-1] == test_command.split(" && ")[-1]  # python -m pytest -q
    assert "-e '.[test]'" in test_command and "-e '.[test]'" in ci


@pytest.mark.parametrize("page", [README, *DOCS], ids=lambda p: p.name)
def test_every_relative_link_resolves(page):
    broken = []
    for line in prose_lines(page.read_text()):
        for target in LINK.findall(line):
            if re.match(r"[a-z]+:", target):  # http:, https:, mailto:
                continue
            file_part, _, anchor = target.partition("#")
            path = (page.parent / file_part).resolve() if file_part else page
            if not path.exists():
                broken.append(f"{target} (no such file)")
            elif anchor and path.suffix == ".md" and anchor not in anchors(path):
                broken.append(f"{target} (no such heading)")
    assert not broken, f"{page.name}: broken links {broken}"


def code_spans(text: str) -> list[str]:
    """The inline code spans of a Markdown text and the lines of its ``bash`` blocks."""
    spans, fence = [], None
    for line in text.splitlines():
        if line.startswith(FENCE):
            fence = None if fence is not None else line[len(FENCE) :].strip()
        elif fence == "bash":
            spans.append(line)
        elif fence is None:
            spans += re.findall(r"`([^`]+)`", line)
    return spans


def declared_options() -> set[str]:
    """Every ``--option`` the commands declare (``add_argument("--name"`` in run/, fit/, bench/)."""
    sources = [f for folder in ("run", "fit", "bench") for f in (REPO / folder).rglob("*.py")]
    return {m for f in sources for m in re.findall(r'add_argument\(\s*"(--[a-z][\w-]*)"', f.read_text())}


def test_every_option_the_docs_name_exists():
    """An option in a page's code (``--colour``, say) that no command declares fails here."""
    known = declared_options() | {"--help"}  # argparse's own
    assert {"--inject-fault", "--plan-only", "--jobs", "--method"} <= known  # the sources were read
    for page in [README, *DOCS]:
        named = {m for span in code_spans(page.read_text()) for m in re.findall(r"(?<![\w-])--[a-z][\w-]*", span)}
        unknown = sorted(named - known)
        assert not unknown, f"{page.name} names options no command has: {unknown}"


def test_the_fault_kinds_are_the_simulated_cells():
    from sim.loop import FAULT_KINDS

    running = (REPO / "docs" / "running.md").read_text()
    faults = section(running, "Injected faults (simulated cell)")
    (row,) = [line for line in README.read_text().splitlines() if line.startswith("| `… --inject-fault")]
    for kind in FAULT_KINDS:
        assert f"`{kind}`" in faults, kind
        assert kind in row, kind


def test_the_drawing_limits_are_the_codes():
    """docs/drawing.md's table of ``ka.drawing.MAX_*``: every limit, at its value."""
    import ka.drawing

    limits = {name: value for name, value in vars(ka.drawing).items() if name.startswith("MAX_")}
    rendered = {
        "MAX_DRAWING_BYTES": lambda v: f"{v / 2**20:g} MiB",
        "MAX_IMAGE_PIXELS": lambda v: f"{math.isqrt(v)} × {math.isqrt(v)}",
        "MAX_COORDINATE_MM": lambda v: f"±{v:,.0f} mm",
    }
    page = (REPO / "docs" / "drawing.md").read_text().splitlines()
    rows = {line.split("|")[1].strip(" `"): line for line in page if line.startswith("| ")}
    assert len(limits) >= 6
    for name, value in limits.items():
        assert name in rows, f"docs/drawing.md does not state {name}"
        assert f"| {rendered.get(name, lambda v: f'{v:,}')(value)} |" in rows[name], name


def test_docs_pages_are_linked_from_the_readme():
    linked = {Path(t.partition("#")[0]).name for t in LINK.findall(README.read_text())}
    assert not [p.name for p in DOCS if p.name not in linked]


def test_readme_results_are_the_committed_reports():
    """Every figure of the README's results tables is in a generated, committed page —
    report/report.md (``python -m fit.report``) or docs/benchmarks.md (the benchmarks' JSON,
    the cross-world table among them): a re-run that changes them fails here until the README
    says the same."""
    sources = (REPO / "report" / "report.md").read_text() + (REPO / "docs" / "benchmarks.md").read_text()
    table = [line for line in section(README.read_text(), "Results").splitlines() if line.startswith("| ")]
    figures = {f for line in table[1:] for f in re.findall(r"\d+/\d+|\d+\.\d+", line) if f != "0.8"}
    assert len(figures) > 20  # the table was found and read
    assert not sorted(f for f in figures if f not in sources)


def test_benchmarks_page_is_generated_from_the_results(make_docs):
    expected = make_docs.render(make_docs.load_results(make_docs.benchmeta.RESULTS_DIR))
    assert (REPO / "docs" / "benchmarks.md").read_text() == expected, "run python bench/make_docs.py"


def test_every_committed_result_carries_its_command_and_machine(make_docs):
    for doc in make_docs.load_results(make_docs.benchmeta.RESULTS_DIR):
        assert doc["command"].startswith(("python", "time python")), doc["name"]
        assert doc["machine"].get("cpu") or doc["machine"].get("description"), doc["name"]
        if "run" in doc:
            assert doc["run"]["date"] and "load_avg_1min" in doc["run"], doc["name"]


def test_a_result_written_by_benchmeta_renders(make_docs, tmp_path):
    meta = make_docs.benchmeta
    header = meta.start("demo_bench", "Demo", "What it measures.", argv=[str(REPO / "bench" / "demo_bench.py"), "--x"])
    assert header["command"] == "python bench/demo_bench.py --x"
    meta.write(header, [meta.table("caption", ["a", "b"], [[1, None], ["x|y", 0.5]])], out=tmp_path / "demo_bench.json")
    page = make_docs.render(make_docs.load_results(tmp_path, report_result=None))
    assert "| 1 | – |" in page and "| x\\|y | 0.5 |" in page
    assert f"load average {header['run']['load_avg_1min']} at the start, " in page
    assert json.loads((tmp_path / "demo_bench.json").read_text())["run"]["load_avg_1min_end"] >= 0


def test_a_table_row_of_the_wrong_length_is_refused(make_docs):
    with pytest.raises(ValueError, match="every row needs 2 values"):
        make_docs.benchmeta.table("t", ["a", "b"], [[1]])


def test_check_reports_a_stale_page_and_leaves_it(make_docs, tmp_path, capsys):
    out = tmp_path / "benchmarks.md"
    out.write_text("old\n")
    assert make_docs.main(["--check", "--out", str(out)]) == 1
    assert out.read_text() == "old\n"
    assert "is not up to date" in capsys.readouterr().err


def test_a_malformed_result_is_refused_and_nothing_is_written(make_docs, tmp_path, capsys):
    results = tmp_path / "results"
    results.mkdir()
    (results / "bad.json").write_text(json.dumps({"format": "ka.bench/1", "name": "bad"}))
    out = tmp_path / "benchmarks.md"
    assert make_docs.main(["--results", str(results), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "bad.json: missing title, summary, command, machine, tables, run or measured" in err
    assert len(err.strip().splitlines()) == 1
    assert not out.exists()
