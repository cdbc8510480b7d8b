"""The documents a clone holds: companion/DESIGN.md and README.md.

DESIGN.md has the ten sections the code cites, and its §4 table names exactly the switches that
``companion.core.config.departures()`` lists (so the document and the code cannot drift). Neither
document cites anything outside the repository, every relative link resolves, and the README stays
a user's document: at most 350 lines, the two set-up commands, no dated measurement records (its
one table of results is generated, between markers, by ``companion report``).
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from companion.commands import report
from companion.core import config

ROOT = Path(__file__).resolve().parents[1]
DESIGN = ROOT / "companion" / "DESIGN.md"
README = ROOT / "README.md"
SECTIONS = [
    "§1 The product and the pipeline",
    "§2 Frames and units",
    "§3 The algorithm",
    "§4 Departures from the paper",
    "§5 Safety: why Prop. 4.1 still holds",
    "§6 The MAVLink contract",
    "§7 Telemetry and logs",
    "§8 Command line",
    "§9 Faults and bad input",
    "§10 Kernels, performance and determinism",
]
OUTSIDE = ("/work/", "../shared", "shared/DESIGN", "STYLE.md", "DESIGN section", "seeds/000")
SETUP = [
    "python3 -m venv .venv && .venv/bin/pip install . && .venv/bin/companion demo",
    "python3 -m venv .venv && .venv/bin/pip install '.[test]' && .venv/bin/python -m pytest -q",
]


def _section(text: str, title: str) -> str:
    start = text.index(f"\n## {title}\n")
    nxt = text.find("\n## ", start + 1)
    return text[start : nxt if nxt > 0 else len(text)]


def _switch_rows() -> dict[str, tuple[set[str], str]]:
    """§4's table: first switch of each row -> (every switch named in its first cell, the row)."""
    rows = {}
    for line in _section(DESIGN.read_text(), SECTIONS[3]).splitlines():
        if not line.startswith("| `"):
            continue
        first = line.split("|")[1]
        names = re.findall(r"`((?:planner|estimator|vehicle)\.[a-z_0-9]+)`", first)
        assert names, line
        rows[names[0]] = (set(names), line)
    return rows


def test_design_has_the_ten_sections_in_order():
    heads = [ln[3:] for ln in DESIGN.read_text().splitlines() if ln.startswith("## ")]
    assert heads == SECTIONS


def test_design_section_4_names_exactly_the_registered_departures():
    if not hasattr(config, "departures"):
        pytest.skip("companion.core.config.departures() is not in this checkout")
    deps = {d.field: d for d in config.departures()}
    rows = _switch_rows()
    named = set().union(*(names for names, _ in rows.values()))
    assert sorted(set(deps) - named) == [], "registered but not in companion/DESIGN.md §4"
    assert sorted(set(rows) - set(deps)) == [], "in companion/DESIGN.md §4 but not registered"
    for field, (_, line) in rows.items():
        assert ("ablation:" in line) == (deps[field].kind == "ablation"), line


def test_the_design_switches_are_parameters():
    p = config.Params()
    for field in set().union(*(names for names, _ in _switch_rows().values())):
        section, _, name = field.partition(".")
        assert hasattr(getattr(p, section), name), field


@pytest.mark.parametrize("doc", [DESIGN, README], ids=["DESIGN", "README"])
def test_no_reference_outside_the_repository_and_every_link_resolves(doc):
    text = doc.read_text()
    for pattern in OUTSIDE:
        assert pattern not in text, f"{doc.name} cites {pattern!r}"
    for target in re.findall(r"\]\(([^)]+)\)", text):
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            continue
        path = (doc.parent / target.split("#")[0]).resolve()
        assert path.exists() and ROOT in path.parents, f"{doc.name}: link {target} does not resolve in the repository"


def test_design_holds_no_dated_measurements():
    text = DESIGN.read_text()
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", text)
    assert "UTC" not in text


def test_readme_is_a_users_document():
    text = README.read_text()
    assert len(text.splitlines()) <= 350
    for command in SETUP:
        assert command in text
    head = text.index(report.HEADLINE_START)
    tail = text.index(report.HEADLINE_END)
    outside = text[:head] + text[tail:]  # the generated headline carries its own date
    assert not re.search(r"\b20\d\d-\d\d-\d\d\b", outside)
    assert "UTC" not in outside
    for phrase in ("of that day", "the planner of", "this session", "on this machine", "today"):
        assert phrase not in outside
    assert "companion/DESIGN.md" in text and "§5" in text
    assert "logs/results/RESULTS.md" in text


@pytest.mark.parametrize("doc", [README, DESIGN], ids=lambda p: p.name)
def test_named_files_exist(doc: Path):
    """Every repository path a document names in backticks (``companion/...``, ``sim/...``,
    ``tests/...``, ``protocols/...``, ``logs/...``) exists in the clone: a file that was split or
    removed cannot stay cited."""
    named = set(re.findall(r"`((?:companion|sim|tests|protocols|logs)/[A-Za-z0-9_./-]+)`", doc.read_text()))
    missing = sorted(p for p in named if "<" not in p and "*" not in p and not (ROOT / p.rstrip("/")).exists())
    assert not missing, f"{doc.name} names files the repository does not hold: {missing}"
