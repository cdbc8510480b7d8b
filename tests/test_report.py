"""``companion report``: a tiny suite into a temporary directory, and the README's generated headline.

The tiny report runs every section at a reduced scale through the real commands (subprocesses of
``companion bench``, ``simulate``, ``campaign`` and ``demo``), then checks that the document exists,
that every table and figure carries its command, date, host and commit, that every data file
parses and every run succeeded, and that ``--only`` refreshes one section and keeps the others.
"""

from __future__ import annotations

import json
import re
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from companion import cli
from companion.commands import report
from companion.core import config

ROOT = Path(__file__).resolve().parents[1]
TINY = report.Scale(
    name="tiny",
    bench_particles=(500,),
    bench_steps=20,
    bench_reference_steps=2,
    obstacles=("tests/obstacles/tiny-circle-ccw.json",),
    particles=200,
    max_time=6.0,
    random_episodes=2,
    ablation_obstacles=("tests/obstacles/tiny-circle-ccw.json",),
    campaign_episodes=2,
    fault_episodes=1,
    demo_seeds=(0,),
    ardupilot=("rover",),
)


@dataclass(frozen=True)
class _Departure:
    """The registry's record, for a checkout that does not have ``config.departures()`` yet."""

    field: str
    paper: Any
    default: Any
    kind: str
    why: str


_STAND_IN = [
    _Departure("planner.short_commit", False, True, "default", "a stand-in entry"),
    _Departure("planner.extra_first_dv", (), (0.2, 0.0, -0.2), "default", "refused alone: steer_at_hold needs 0"),
    _Departure("planner.distance_quantile", None, 0.1, "default", "None is the mean in a parameters file"),
    _Departure("planner.steer_at_hold", False, True, "default", "what extra_first_dv's paper value needs"),
    _Departure("planner.rest_speed", 0.0, 0.0, "ablation", "an ablation without its own switched-on value"),
]


@pytest.fixture(scope="module")
def tiny(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "results"
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("ARDUPILOT_ROVER", raising=False)  # the section's skip line, whatever the machine has
        mp.chdir(ROOT)
        if not hasattr(config, "departures"):
            mp.setattr(config, "departures", lambda: list(_STAND_IN), raising=False)
        report.build(out, TINY, log=lambda line: None)
    return out


def _blocks(doc: str) -> list[tuple[int, str]]:
    """(line index, first line) of every table and figure in a markdown document."""
    lines = doc.splitlines()
    found = []
    for i, line in enumerate(lines):
        if line.startswith("![") or (line.startswith("|") and (i == 0 or not lines[i - 1].startswith("|"))):
            found.append((i, line))
    return found


def _provenance_after(lines: list[str], i: int) -> str:
    j = i
    while j < len(lines) and (lines[j].startswith("|") or lines[j].startswith("![")):
        j += 1
    while j < len(lines) and not lines[j].strip():
        j += 1
    return lines[j] if j < len(lines) else ""


def check_provenance(doc: str) -> int:
    lines = doc.splitlines()
    blocks = _blocks(doc)
    for i, first in blocks:
        line = _provenance_after(lines, i)
        where = f"after line {i + 1} ({first[:60]!r}): {line[:200]!r}"
        assert line.startswith("Command: `"), where
        assert re.search(r"Date: \d{4}-\d\d-\d\d \d\d:\d\d.*UTC", line), where
        assert re.search(r"Host: .+, \d+ cores", line), where
        assert re.search(r"Commit: `[0-9a-f]{10}` \((clean|dirty)", line), where
    return len(blocks)


def test_the_document_has_every_section_and_each_table_and_figure_its_provenance(tiny):
    doc = (tiny / "RESULTS.md").read_text()
    for title in report.TITLES.values():
        assert f"\n## {title}\n" in doc
    assert "**Tiny run**" in doc  # a reduced scale is labelled as such
    assert check_provenance(doc) >= 10
    for name in re.findall(r"!\[[^\]]*\]\(([^)]+)\)", doc):
        assert (tiny / name).is_file() and (tiny / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
    assert "skipped: ARDUPILOT_ROVER is not set" in doc


def test_every_data_file_parses_and_every_run_succeeded(tiny):
    sections = {p.stem: json.loads(p.read_text()) for p in (tiny / "data").glob("*.json")}
    assert set(sections) == set(report.SECTIONS)
    runs = []
    for name, d in sections.items():
        prov = d["provenance"]
        assert d["section"] == name and prov["scale"]["name"] == "tiny"
        assert prov["host"]["cores"] >= 1 and prov["host"]["cpu_model"]
        assert prov["git"]["commit"] is None or re.fullmatch(r"[0-9a-f]{40}", prov["git"]["commit"])
        runs += d.get("runs", []) if isinstance(d.get("runs"), list) else []
        runs += d.get("random", [])
        for row in d.get("rows", []):
            runs += list(row.get("runs", {}).values())
    assert len(runs) >= 14
    for r in runs:
        assert r["returncode"] == 0 and isinstance(r["result"], dict), r
        assert r["command"].startswith(("companion ", "NUMBA_NUM_THREADS=1 companion "))
    for p in (tiny / "data").glob("*.jsonl"):
        recs = [json.loads(line) for line in p.read_text().splitlines()]
        assert recs and all("seed" in r for r in recs), p
    bench = sections["bench"]["runs"][0]["result"]["results"]
    assert [r["particles"] for r in bench] == [500]
    pf = next(r for r in sections["baselines"]["runs"] if r["controller"] == "pf")
    assert pf["result"]["particles"] == 200 and pf["result"]["collisions"] == 0


def test_every_departure_has_a_row_measured_or_skipped_with_its_reason(tiny):
    d = json.loads((tiny / "data" / "ablations.json").read_text())
    registry = config.departures() if hasattr(config, "departures") else _STAND_IN
    rows = {r["name"]: r for r in d["rows"]}
    assert {"defaults", "--unfiltered", "--paper-literal"} <= set(rows)
    for dep in registry:
        row = rows[dep.field]
        assert row.get("skipped") or set(row["runs"]) == set(TINY.ablation_obstacles), row
        if "options" in row:  # its parameters file sets that field (and what it needs) off the defaults
            path = Path(row["options"][1])
            loaded = config.load(path if path.is_absolute() else ROOT / path)
            for field, want in {dep.field: row["value"], **row["also"]}.items():
                section, _, name = field.partition(".")
                got = getattr(getattr(loaded, section), name)
                assert (list(got) if isinstance(got, tuple) else got) == want, field
        if dep.kind == "ablation":
            assert row["value"] != row["default"], row
    fields = {d.field for d in registry}
    if {"planner.extra_first_dv", "planner.steer_at_hold"} <= fields:
        # eq. (7)'s two first-step changes alone break steer_at_hold's rule: measured with it off too
        assert rows["planner.extra_first_dv"]["also"] == {"planner.steer_at_hold": False}
        assert "steer_at_hold" in rows["planner.extra_first_dv"]["note"]


def test_only_refreshes_one_section_and_keeps_the_others(tiny, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(tiny, out)
    before = {p.name: p.read_bytes() for p in (out / "data").glob("*.json")}
    with pytest.MonkeyPatch.context() as mp:
        mp.delenv("ARDUPILOT_ROVER", raising=False)
        mp.chdir(ROOT)
        report.build(out, TINY, only=("ardupilot",), log=lambda line: None)
    after = {p.name: p.read_bytes() for p in (out / "data").glob("*.json")}
    assert {k for k in before if before[k] != after[k]} == {"ardupilot.json"}
    doc = (out / "RESULTS.md").read_text()
    assert doc.count("| particles | update p50 |") == 1  # the bench table kept from the first run
    check_provenance(doc)


def test_the_headline_goes_between_the_markers(tiny, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\nbefore\n{report.HEADLINE_START}\nold numbers\n{report.HEADLINE_END}\nafter\n")
    assert report.write_headline(readme, report.render_headline(tiny))
    text = readme.read_text()
    assert "old numbers" not in text and text.startswith("# title\n\nbefore\n") and text.endswith("after\n")
    block = text.split(report.HEADLINE_START)[1].split(report.HEADLINE_END)[0]
    assert "| measure | result |" in block and "Scale: tiny" in block
    check_provenance(block)
    readme.write_text("no markers\n")
    assert not report.write_headline(readme, "x")


def test_the_headline_names_every_host_once(tiny, tmp_path):
    """Sections measured on two machines: the headline names both, each once (without the load,
    which each section's own provenance line gives)."""
    out = tmp_path / "copy"
    shutil.copytree(tiny, out)
    path = out / "data" / "demo.json"
    data = json.loads(path.read_text())
    data["provenance"]["host"] = {**data["provenance"]["host"], "cpu_model": "Other CPU", "cpu_family": None}
    path.write_text(json.dumps(data))
    host = report.render_headline(out).split(" · Host: ")[1].split(" · Commit:")[0]
    assert host.count("Other CPU") == 1 and "; " in host and "load average" not in host
    assert report.render_headline(tiny).split(" · Host: ")[1].count("; ") == 0


def test_the_readme_headline_is_the_one_the_committed_results_give():
    text = (ROOT / "README.md").read_text()
    assert text.count(report.HEADLINE_START) == 1 and text.count(report.HEADLINE_END) == 1
    a, b = text.index(report.HEADLINE_START), text.index(report.HEADLINE_END)
    assert a < b
    block = text[a + len(report.HEADLINE_START) : b].strip()
    assert block == report.render_headline(ROOT / "logs" / "results").strip()


def test_report_refuses_an_unknown_section(capsys):
    assert cli.main(["report", "--only", "bench,nope"]) == 2
    assert "unknown section nope" in capsys.readouterr().err


def test_render_only_draws_the_figures_again_from_the_data(tiny, tmp_path):
    out = tmp_path / "copy"
    shutil.copytree(tiny, out)
    before = {p.name: p.read_bytes() for p in (out / "data").glob("*.json")}
    (out / "bench.png").unlink()
    (out / "RESULTS.md").unlink()
    report.build(out, TINY, only=(), redraw=True, log=lambda line: None)
    assert (out / "bench.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert {p.name: p.read_bytes() for p in (out / "data").glob("*.json")} == before
    check_provenance((out / "RESULTS.md").read_text())


def _lap_table(doc: str) -> list[list[str]]:
    lines = doc[doc.index("### Lap time on the obstacles") :].splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("|"))
    rows = []
    for line in lines[start:]:
        if not line.startswith("|"):
            break
        rows.append([c.strip() for c in line.strip("|").split("|")])
    return rows


def test_the_baselines_table_gives_each_controllers_standoff_and_a_dash_without_it():
    """The standoff RMS columns come from the stored simulate summaries; data from before the
    standoff figures (the committed results, say) render as –, never a crash."""
    from companion.commands import results_doc

    out = ROOT / "logs" / "results"
    data = json.loads((out / "data" / "baselines.json").read_text())
    for r in data["runs"]:
        (r.get("result") or {}).pop("standoff_rms_m", None)
    rows = _lap_table(results_doc.render_baselines(data, out))
    header, body = rows[0], rows[2:-1]
    cols = [header.index(f"{c} standoff RMS (m)") for c in results_doc.CONTROLLERS]
    assert body and all(row[i] == "–" for row in body for i in cols)
    first = data["runs"][0]
    first["result"]["standoff_rms_m"] = 0.1234
    rows = _lap_table(results_doc.render_baselines(data, out))
    row = next(r for r in rows if r[0] == f"`{first['obstacle']}`")
    assert row[header.index(f"{first['controller']} standoff RMS (m)")] == "0.123"
    assert len(rows[-1]) == len(header)  # the geometric-mean row spans the new columns too


def test_the_tiny_report_measured_the_standoff(tiny):
    d = json.loads((tiny / "data" / "baselines.json").read_text())
    for r in d["runs"]:
        assert "standoff_rms_m" in r["result"] and "crossings_per_side_max" in r["result"], r["controller"]
    for r in d["random"]:
        assert "standoff_rms_m_p50" in r["result"], r["controller"]
