"""RESULTS.md and the README's headline table, rendered from the data files of ``companion report``.

Pure functions of ``<out>/data/<section>.json`` (and the campaign records beside them): the
document always says what the data says. Every table and every figure is followed by one line,
:func:`provenance`: ``Command: ... · Date: ... · Host: ... · Commit: ...``. The sections, their
data and the commands that produce them are in :mod:`companion.commands.report`.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

SECTIONS = ("bench", "baselines", "ablations", "campaigns", "demo", "ardupilot", "response")
CONTROLLERS: dict[str, list[str]] = {  # name in the tables -> the options that select it
    "pf": [],
    "sliding-mode": ["--controller", "sliding-mode"],
    "pid-wall": ["--controller", "pid-wall"],
    "paper-literal": ["--paper-literal"],
}
HEADLINE_START = "<!-- results:headline:start -->"
HEADLINE_END = "<!-- results:headline:end -->"


def short_name(obstacle: str) -> str:
    return Path(obstacle).stem if obstacle.endswith(".json") else obstacle


def read_jsonl(path: Path) -> list[dict]:
    out = []
    if path.exists():
        for line in path.read_text(encoding="utf-8").splitlines():
            try:
                out.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return out


# ---------------------------------------------------------------------------------------------
# rendering


def _get(run: dict | None, key: str) -> Any:
    if not run:
        return None
    v = (run.get("result") or {}).get(key)
    return None if isinstance(v, float) and not math.isfinite(v) else v


def fmt(v: Any, spec: str = ".2f", unit: str = "") -> str:
    if v is None or (isinstance(v, float) and not math.isfinite(v)):
        return "–"
    if isinstance(v, (int, float)) and not isinstance(v, bool):
        return format(v, spec) + unit
    return str(v)


def md_table(header: Sequence[str], rows: Iterable[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join("---" for _ in header) + " |"]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in row) + " |" for row in rows]
    return "\n".join(lines)


def _span(runs: Iterable[dict]) -> str:
    runs = [r for r in runs if r and r.get("started_utc")]
    if not runs:
        return "–"
    a = min(r["started_utc"] for r in runs).replace("T", " ").rstrip("Z")
    b = max(r.get("finished_utc") or r["started_utc"] for r in runs).replace("T", " ").rstrip("Z")
    if a[:10] == b[:10]:
        return f"{a[:16]}–{b[11:16]} UTC"
    return f"{a[:16]} – {b[:16]} UTC"


def host_line(h: dict, load: bool = True) -> str:
    """The host of a run: CPU, cores, vector ISA, numba's target and threads, and (``load``) the
    load average from its start to its end."""
    cpu = h.get("cpu_model") or "unknown CPU"
    if h.get("cpu_family"):
        cpu += f" (family {h['cpu_family']}, model {h.get('cpu_model_number')})"
    parts = [cpu, f"{h.get('cores')} cores"]
    if h.get("vector_isa"):
        parts.append(h["vector_isa"])
    if h.get("numba_target"):
        parts.append(f"numba {h.get('numba')} for {h['numba_target']}, {h.get('numba_threads')} threads by default")
    elif h.get("numba"):
        parts.append(f"numba {h['numba']}")
    if load and h.get("loadavg"):
        end = h.get("loadavg_end")
        parts.append(f"load average {h['loadavg'][0]:g}" + (f" to {end[0]:g}" if end else "") + " (1 min)")
    return ", ".join(parts)


def commit_line(g: dict) -> str:
    if not g.get("commit"):
        return g.get("note", "unknown")
    state = "clean"
    if g.get("dirty"):
        files = g.get("dirty_files") or []
        state = "dirty: " + ", ".join(files[:5]) + (" ..." if len(files) > 5 else "")
    return f"`{g['commit'][:10]}` ({state})"


def provenance(command: str, runs: Iterable[dict], data: dict) -> str:
    """The line under every table and figure: its command, time, host and commit."""
    prov = data["provenance"]
    return (
        f"Command: {command} · Date: {_span(runs)} · Host: {host_line(prov['host'])} · "
        f"Commit: {commit_line(prov['git'])}"
    )


def _commands_detail(runs: Sequence[dict]) -> str:
    cmds = list(dict.fromkeys(r["command"] for r in runs if r.get("command")))
    if len(cmds) <= 1:
        return ""
    body = "\n".join(cmds)
    return f"<details><summary>the {len(cmds)} commands</summary>\n\n```\n{body}\n```\n\n</details>"


def _quick_note(data: dict) -> str:
    name = data["provenance"]["scale"]["name"]
    if name == "full":
        return ""
    how = "`companion report --quick`" if name == "quick" else f"the reduced scale `{name}`"
    return (
        f"**{name.capitalize()} run** ({how}: fewer particles, obstacles and episodes). "
        "These are not the full suite's figures.\n\n"
    )


def _load_note(data: dict) -> str:
    """A warning when the machine was busier than its cores: the timings are then the machine's."""
    h = data["provenance"]["host"]
    cores = h.get("cores") or 1
    loads = [x[0] for x in (h.get("loadavg"), h.get("loadavg_end")) if x]
    if not loads or max(loads) <= cores:
        return ""
    return (
        f"**The machine was busy** (load average up to {max(loads):g} on {cores} cores while this ran): the "
        "times below are those of a shared machine, not of the code alone; the other figures do not "
        "depend on it.\n\n"
    )


def _failed(run: dict | None) -> str | None:
    if not run:
        return "not run"
    return run.get("error")


def render_bench(data: dict) -> str:
    (run,) = data["runs"]
    parts = [_quick_note(data), _load_note(data)]
    res = (run.get("result") or {}).get("results")
    if not res:
        parts.append(f"The bench failed: {run.get('error')}\n\n" + provenance(f"`{run['command']}`", [run], data))
        return "".join(parts)
    rows = []
    for r in res:
        rows.append(
            [
                f"{r['particles']:,}",
                fmt(r.get("update_ms_p50"), ".2f", " ms"),
                fmt(r.get("update_ms_p99"), ".2f", " ms"),
                fmt(r.get("fixed_work_ms_p99"), ".2f", " ms"),
                f"{fmt(r.get('estimator_ms_p50'))} / {fmt(r.get('planner_ms_p50'))} ms",
                fmt(r.get("reference_ms_p50"), ".1f", " ms"),
                fmt(r.get("speedup_vs_reference"), ".0f", "x"),
                fmt(r.get("setpoints_match_reference")),
                fmt(r.get("queries_per_update"), ",.0f"),
                fmt((r.get("queries_per_s") or math.nan) / 1e6, ".0f", " M"),
            ]
        )
    parts.append(
        "One control update is the estimator and the planner on one reading, replayed from a closed-loop "
        "run of `complex`; the numpy reference is the same update in plain numpy on the same inputs, and "
        '"fixed work" is a compute loop as long as the median update, timed the same way (the machine\'s '
        "own tail).\n\n"
    )
    parts.append(
        md_table(
            [
                "particles",
                "update p50",
                "update p99",
                "fixed work p99",
                "estimator / planner p50",
                "numpy reference p50",
                "speed-up over numpy",
                "setpoints equal",
                "queries / update",
                "queries / s",
            ],
            rows,
        )
    )
    parts.append("\n\n" + provenance(f"`{run['command']}`", [run], data) + "\n")
    if data.get("figure"):
        parts.append(f"\n![update time against the particle count]({data['figure']})\n\n")
        parts.append(provenance(f"`{run['command']}` (drawn from `data/bench.json`)", [run], data) + "\n")
    return "".join(parts)


def geomean(vals: Iterable[float]) -> float | None:
    v = [x for x in vals if x is not None and x > 0 and math.isfinite(x)]
    return math.exp(sum(map(math.log, v)) / len(v)) if v else None


def baseline_ratios(data: dict) -> tuple[dict[str, float], float | None]:
    """pf / sliding-mode lap ratio per obstacle (both a full lap) and their geometric mean."""
    lap = {(r["obstacle"], r["controller"]): _get(r, "lap_time_s") for r in data["runs"]}
    ratios = {}
    for o in dict.fromkeys(r["obstacle"] for r in data["runs"]):
        a, b = lap.get((o, "pf")), lap.get((o, "sliding-mode"))
        if a is not None and b:
            ratios[o] = a / b
    return ratios, geomean(ratios.values())


def random_ratio(data: dict, out: Path) -> tuple[float | None, int]:
    by = {r["controller"]: r for r in data.get("random", [])}
    if "pf" not in by or "sliding-mode" not in by:
        return None, 0
    pf = {r["seed"]: r for r in read_jsonl(out / "data" / by["pf"]["records"])}
    sm = {r["seed"]: r for r in read_jsonl(out / "data" / by["sliding-mode"]["records"])}
    ratios = [
        pf[s]["lap_time_s"] / sm[s]["lap_time_s"]
        for s in pf
        if s in sm and pf[s].get("completed") and sm[s].get("completed") and sm[s].get("lap_time_s")
    ]
    return geomean(ratios), len(ratios)


def render_baselines(data: dict, out: Path) -> str:
    runs = data["runs"]
    obstacles = list(dict.fromkeys(r["obstacle"] for r in runs))
    at = {(r["obstacle"], r["controller"]): r for r in runs}
    ratios, gm = baseline_ratios(data)
    parts = [_quick_note(data), _load_note(data)]
    parts.append(
        "`pf` is this project with its defaults; `sliding-mode` (Matveev, Teimoori & Savkin, 2011) and "
        "`pid-wall` run at their tuned constant speeds (`companion.core.baselines.DEFAULT_SPEED`); "
        "`paper-literal` is the paper's algorithm with every departure off. Seed 0, sensor noise "
        "uniform ±0.1 m, one lap each; a lap time of – means no full lap within the time limit.\n\n"
    )
    parts.append("### Lap time on the obstacles\n\n")
    rows = []
    for o in obstacles:
        cells = [f"`{o}`"]
        for c in CONTROLLERS:
            r = at.get((o, c))
            err = _failed(r)
            cells.append(f"failed ({err})" if err and _get(r, "laps") is None else fmt(_get(r, "lap_time_s"), ".1f"))
        cells.append(fmt(ratios.get(o), ".2f"))
        cells += [fmt(_get(at.get((o, c)), "standoff_rms_m"), ".3f") for c in CONTROLLERS]
        rows.append(cells)
    gap = [""] * len(CONTROLLERS)
    rows.append(["geometric mean", *gap, f"**{fmt(gm, '.2f')}** (over {len(ratios)})", *gap])
    header = ["obstacle", *[f"{c} lap (s)" for c in CONTROLLERS], "pf / sliding-mode"]
    parts.append(md_table([*header, *[f"{c} standoff RMS (m)" for c in CONTROLLERS]], rows))
    template = data.get("templates", {}).get("simulate", "companion simulate ...")
    cmd_text = f"`{template}` for each obstacle and controller (the commands below)"
    parts.append("\n\n" + provenance(cmd_text, runs, data) + "\n\n" + _commands_detail(runs) + "\n\n")
    parts.append("### Each run\n\n")
    rows = []
    for o in obstacles:
        for c in CONTROLLERS:
            r = at.get((o, c))
            rows.append(
                [
                    f"`{short_name(o)}`",
                    c,
                    fmt(_get(r, "laps"), ".2f"),
                    fmt(_get(r, "lap_time_s"), ".1f", " s"),
                    fmt(_get(r, "min_clearance_m"), ".2f", " m"),
                    fmt(_get(r, "collisions"), "d"),
                    " / ".join(fmt(_get(r, f"speed_{k}_mps"), ".3f") for k in ("straight", "convex", "concave")),
                    fmt(_get(r, "yaw_rate_tv_dps2"), ".1f"),
                    " / ".join(fmt(_get(r, f"standoff_{k}_m"), ".3f") for k in ("rms", "p95")),
                    " / ".join(fmt(_get(r, f"standoff_{k}_rms_m"), ".3f") for k in ("straight", "convex", "concave")),
                    fmt(_get(r, "crossings_per_side_max"), "d"),
                    fmt(_get(r, "max_stall_s"), ".1f", " s"),
                    fmt(_get(r, "fallbacks"), "d"),
                ]
            )
    parts.append(
        md_table(
            [
                "obstacle",
                "controller",
                "laps",
                "lap time",
                "min clearance",
                "collisions",
                "mean speed straight / convex / concave (m/s)",
                "yaw-rate TV (deg/s²)",
                "standoff RMS / p95 (m)",
                "standoff RMS straight / convex / concave (m)",
                "most crossings on a side",
                "longest stall",
                "fallbacks",
            ],
            rows,
        )
    )
    parts.append("\n\n" + provenance(cmd_text, runs, data) + "\n\n")
    parts.append(
        "Collisions count control periods in which the true distance fell below d0 = 0.3 m. The stretch "
        "speeds are the mean speed where the nearest boundary point is straight, convex, or within 2 m of "
        "arc of a concave part; the yaw-rate TV is the mean absolute change of the yaw-rate command per "
        "second; the longest stall is the longest window without 5 cm of progress along the boundary. "
        "The standoff is the true distance minus the distance the controller holds (its own `d_target` for "
        "the baselines, `planner.d_des` = 1.4 m otherwise) after the approach (which ends when that error "
        "first comes within 0.1 m, or 15 s after the first step): its RMS over the lap and on the same "
        "three stretches, the 95th percentile of its absolute value, and the most crossings of the target "
        "(through a ±2 cm band) in one visit of a straight side.\n\n"
    )
    if data.get("figure"):
        parts.append(f"![lap time per obstacle and controller]({data['figure']})\n\n")
        parts.append(provenance(cmd_text + " (drawn from `data/baselines.json`)", runs, data) + "\n\n")
    parts.append("### Random obstacles\n\n")
    rnd = data.get("random", [])
    rows = []
    for r in rnd:
        s = r.get("result") or {}
        recs = read_jsonl(out / "data" / r["records"])
        stall = max((x.get("max_stall_s") or 0.0 for x in recs), default=None)
        rows.append(
            [
                r["controller"],
                fmt(s.get("episodes"), "d"),
                f"{fmt(s.get('completed'), 'd')} / {fmt(s.get('episodes'), 'd')}",
                fmt(s.get("collisions"), "d"),
                fmt(s.get("min_clearance_m"), ".2f", " m"),
                fmt(s.get("lap_time_s_p50"), ".1f", " s"),
                fmt(s.get("mean_speed_mps"), ".3f", " m/s"),
                fmt(s.get("standoff_rms_m_p50"), ".3f", " m"),
                fmt(stall, ".1f", " s"),
                fmt(s.get("wall_time_s"), ".0f", " s"),
            ]
        )
    g, n = random_ratio(data, out)
    parts.append(
        "Episode i of `--seed 0` flies `sim.scenarios.random_obstacle(i)` (a rounded obstacle with "
        "concave radius ≥ 1 m and no notch narrower than 2 m).\n\n"
    )
    parts.append(
        md_table(
            [
                "controller",
                "episodes",
                "full laps",
                "episodes with collisions",
                "smallest clearance",
                "lap p50",
                "mean speed",
                "standoff RMS p50",
                "longest stall",
                "wall time",
            ],
            rows,
        )
    )
    template = data.get("templates", {}).get("campaign", "companion campaign ...")
    cmd_text = f"`{template}` for each controller (the commands below)"
    parts.append("\n\n" + provenance(cmd_text, rnd, data) + "\n\n" + _commands_detail(rnd) + "\n\n")
    parts.append(
        f"pf / sliding-mode over the episodes both completed: geometric mean **{fmt(g, '.2f')}** of {n} "
        "per-seed lap ratios (from the records in `data/random-pf.jsonl` and `data/random-sliding-mode.jsonl`).\n"
    )
    return "".join(parts)


ABLATION_METRICS = (
    ("lap_time_s", "Lap time (s)", ".1f"),
    ("min_clearance_m", "Min clearance (m)", ".2f"),
    ("max_stall_s", "Longest stall (s)", ".1f"),
    ("yaw_rate_tv_dps2", "Yaw-rate TV (deg/s²)", ".1f"),
)


def render_ablations(data: dict) -> str:
    parts = [_quick_note(data)]
    obstacles = data["obstacles"]
    rows = data["rows"]
    ref = next(r for r in rows if r["kind"] == "reference")
    if data.get("registry_missing"):
        parts.append(f"The departures were not measured: {data['registry_missing']}.\n\n")
    parts.append(
        "Each row is the defaults with one switch changed: a departure that is on by default (kind "
        "`default`) set to the paper's value, an ablation (kind `ablation`, off by default) switched on. "
        "The parameters files are in `data/configs/`; `companion/DESIGN.md` §4 says what each switch does "
        "and why. Seed 0, noise ±0.1 m, one lap per obstacle.\n\n"
    )
    all_runs = [run for r in rows for run in r.get("runs", {}).values()]
    srows = []
    ref_tv = [_get(ref["runs"].get(o), "yaw_rate_tv_dps2") for o in obstacles]
    for r in rows:
        if r.get("skipped"):
            srows.append([f"`{r['name']}`", r["kind"], _value_text(r), f"not run: {r['skipped']}", "", "", "", "", ""])
            continue
        runs = [r["runs"].get(o) for o in obstacles]
        laps_ok = sum(1 for x in runs if (_get(x, "laps") or 0) >= 1.0 - 1e-9)
        ratio = geomean(
            (_get(a, "lap_time_s") or math.nan) / (_get(ref["runs"].get(o), "lap_time_s") or math.nan)
            for a, o in zip(runs, obstacles)
        )
        worst = max(
            (
                _get(a, "lap_time_s") / _get(ref["runs"].get(o), "lap_time_s")
                for a, o in zip(runs, obstacles)
                if _get(a, "lap_time_s") and _get(ref["runs"].get(o), "lap_time_s")
            ),
            default=None,
        )
        clear = [c for c in (_get(x, "min_clearance_m") for x in runs) if c is not None]
        stall = [c for c in (_get(x, "max_stall_s") for x in runs) if c is not None]
        tv = sorted(c for c in (_get(x, "yaw_rate_tv_dps2") for x in runs) if c is not None)
        srows.append(
            [
                f"`{r['name']}`",
                r["kind"],
                _value_text(r),
                f"{laps_ok} / {len(obstacles)}",
                fmt(ratio, ".2f") + (f" ({fmt(worst, '.2f')})" if worst is not None else ""),
                fmt(min(clear) if clear else None, ".2f", " m"),
                fmt(sum(_get(x, "collisions") or 0 for x in runs), "d"),
                fmt(max(stall) if stall else None, ".1f", " s"),
                fmt(tv[len(tv) // 2] if tv else None, ".1f"),
            ]
        )
    tvs = sorted(v for v in ref_tv if v is not None)
    parts.append(
        md_table(
            [
                "switch",
                "kind",
                "set to",
                "full laps",
                "lap / defaults' lap, geometric mean (worst)",
                "smallest clearance",
                "collision periods",
                "longest stall",
                "yaw-rate TV median (deg/s²)",
            ],
            srows,
        )
    )
    cmd_text = f"`{data.get('template', 'companion simulate ...')}` for each row and obstacle (the commands below)"
    parts.append("\n\n" + provenance(cmd_text, all_runs, data) + "\n\n" + _commands_detail(all_runs) + "\n\n")
    if tvs:
        parts.append(f"The defaults' yaw-rate TV median over these obstacles: {tvs[len(tvs) // 2]:.1f} deg/s².\n\n")
    for key, title, spec in ABLATION_METRICS:
        parts.append(f"### {title}\n\n")
        mrows = []
        for r in rows:
            if r.get("skipped"):
                continue
            mrows.append([f"`{r['name']}`", *[fmt(_get(r["runs"].get(o), key), spec) for o in obstacles]])
        parts.append(md_table(["switch", *[f"`{short_name(o)}`" for o in obstacles]], mrows))
        parts.append("\n\n" + provenance(cmd_text, all_runs, data) + "\n\n")
    if data.get("figure"):
        parts.append(f"![lap-time ratio of each switch to the defaults]({data['figure']})\n\n")
        parts.append(provenance(cmd_text + " (drawn from `data/ablations.json`)", all_runs, data) + "\n\n")
    up = data.get("unfiltered_plot")
    if up and "error" not in up:
        parts.append(
            f"The `--unfiltered` preset on `{up['obstacle']}`: eq. (8)'s turns chosen jointly with the "
            f"first-step change, the turn rate switching among a few values from period to period "
            f"(lap {fmt(_get(up, 'lap_time_s'), '.1f', ' s')}, yaw-rate TV "
            f"{fmt(_get(up, 'yaw_rate_tv_dps2'), '.1f')} deg/s²).\n\n"
        )
        parts.append(f"![the unfiltered planner's path and turn rate]({up['file']})\n\n")
        parts.append(provenance(f"`{up['command']}`", [up], data) + "\n")
    return "".join(parts)


def _value_text(r: dict) -> str:
    if r["kind"] in ("reference", "preset"):
        return "–"
    value = r.get("value_text", json.dumps(r.get("value")))
    text = f"`{value}` (default `{json.dumps(r.get('default'))}`)"
    also = r.get("also") or {}
    if also:
        text += "; with " + ", ".join(f"`{k}` = `{json.dumps(v)}`" for k, v in also.items())
    return text


def render_campaigns(data: dict, out: Path) -> str:
    parts = [_quick_note(data), _load_note(data)]
    parts.append(
        "Seeded episodes on random obstacles (episode i of `--seed 0`: `random_obstacle(i)`), the defaults, "
        "5000 particles unless the command says otherwise, noise ±0.1 m. Completion: one lap within "
        "120 s + perimeter / 0.1 m/s. With `--faults` every episode has bursts of dropped or invalid "
        "readings, readings beyond the noise bound and odometry jumps of 0.1-0.5 m.\n\n"
    )
    rows = []
    for r in data["runs"]:
        s = r.get("result") or {}
        recs = read_jsonl(out / "data" / r["records"])
        stall = max((x.get("max_stall_s") or 0.0 for x in recs), default=None)
        f = s.get("faults") or {}
        rows.append(
            [
                r["name"],
                f"{fmt(s.get('completed'), 'd')} / {fmt(s.get('episodes'), 'd')}",
                fmt(s.get("collisions"), "d"),
                " / ".join(
                    fmt(s.get(k), ".3f")
                    for k in ("min_clearance_m", "min_clearance_m_p1", "min_clearance_m_p5", "min_clearance_m_p50")
                ),
                fmt(s.get("lap_time_s_p50"), ".1f", " s"),
                fmt(s.get("mean_speed_mps"), ".3f", " m/s"),
                fmt(stall, ".1f", " s"),
                f"{fmt(s.get('depletions'), 'd')} / {fmt(s.get('fallbacks'), 'd')}",
                (
                    f"{fmt(f.get('fault_windows'), '.0f')} windows, {fmt(f.get('recoveries'), '.0f')} recovered, "
                    f"{fmt(f.get('unrecovered'), '.0f')} unrecovered"
                )
                if f
                else "–",
                fmt(s.get("wall_time_s"), ".0f", " s"),
                r.get("error") or "",
            ]
        )
    parts.append(
        md_table(
            [
                "campaign",
                "full laps",
                "episodes with collisions",
                "min clearance: smallest / p1 / p5 / p50 (m)",
                "lap p50",
                "mean speed",
                "longest stall",
                "depletions / fallbacks",
                "faults",
                "wall time",
                "error",
            ],
            rows,
        )
    )
    runs = data["runs"]
    parts.append("\n\n" + provenance(" and ".join(f"`{r['command']}`" for r in runs), runs, data) + "\n\n")
    if data.get("figure"):
        parts.append(f"![lap time and min clearance over the random episodes]({data['figure']})\n\n")
        parts.append(provenance(f"`{runs[0]['command']}` (drawn from its records)", runs[:1], data) + "\n")
    return "".join(parts)


def render_demo(data: dict) -> str:
    parts = [_quick_note(data), _load_note(data)]
    parts.append(
        "`companion demo`: the built-in SITL and the service over MAVLink on UDP loopback, lockstep, "
        "telemetry recorded (Zenoh off), one lap of `complex`. Lap time counts from the first control "
        "step; latency is DISTANCE_SENSOR out of the SITL to its setpoint back.\n\n"
    )
    rows = []
    for r in data["runs"]:
        s = r.get("result") or {}
        rows.append(
            [
                fmt(s.get("seed"), "d"),
                fmt(s.get("laps"), ".2f"),
                fmt(s.get("lap_time_s"), ".1f", " s"),
                fmt(s.get("min_clearance_m"), ".2f", " m"),
                fmt(s.get("collisions"), "d"),
                fmt(s.get("max_stall_s"), ".1f", " s"),
                fmt(s.get("updates"), "d"),
                fmt(s.get("sim_speedup"), ".1f", "x"),
                f"{fmt(s.get('latency_ms_p50'))} / {fmt(s.get('latency_ms_p99'))} ms",
                f"{fmt(s.get('update_ms_p50'))} / {fmt(s.get('update_ms_p99'))} ms",
                fmt(s.get("lockstep_timeouts"), "d"),
                fmt(s.get("startup_s"), ".2f", " s"),
                r.get("error") or "",
            ]
        )
    parts.append(
        md_table(
            [
                "seed",
                "laps",
                "lap time",
                "min clearance",
                "collisions",
                "longest stall",
                "updates",
                "lockstep speed",
                "latency p50 / p99",
                "update p50 / p99",
                "lockstep timeouts",
                "start-up",
                "error",
            ],
            rows,
        )
    )
    runs = data["runs"]
    cmd_text = '`companion demo --seed N --json --no-zenoh --log-dir "$(mktemp -d)"`'
    if data["provenance"]["scale"].get("particles"):
        cmd_text = cmd_text[:-1] + f" --particles {data['provenance']['scale']['particles']}`"
    parts.append("\n\n" + provenance(cmd_text + " for each seed", runs, data) + "\n\n" + _commands_detail(runs))
    if data.get("figure"):
        parts.append(
            "\n\n![companion demo: the path around complex coloured by speed, speed and turn rate]"
            f"({data['figure']})\n\n"
        )
        parts.append(provenance(f"`{runs[0]['command']}`", runs[:1], data) + "\n")
    return "".join(parts)


def render_ardupilot(data: dict) -> str:
    parts = [_quick_note(data), _load_note(data)]
    laps = data["laps"]
    flown = [r for r in laps if "skipped" not in r]
    for r in laps:
        if "skipped" in r:
            parts.append(f"- {r['vehicle']}: skipped: {r['skipped']}.\n")
    if laps and not flown:
        parts.append(
            "\nSet `ARDUPILOT_ROVER` / `ARDUPILOT_COPTER` to ArduPilot's SITL binaries (`build/sitl/bin/ardurover`, "
            "`arducopter`) and run `companion report --only ardupilot`.\n"
        )
        return "".join(parts)
    parts.append(
        "\nThe service (`companion run --engage`) on the autopilot's SERIAL0 and the virtual rangefinder "
        "(`companion sim --attach`) on SERIAL1; the figures are the rangefinder's truth at the readings "
        "(the longest stall: the longest time with under 0.05 m of progress, from the first movement to the "
        "lap; the mean speed and the yaw-rate commands' total variation from the service's log, while the "
        "vehicle moved). Every lap flies the built-in preset of the same name as the planner's model "
        "(`--vehicle-model`); beside the laps of `complex` and of the held-out obstacles (`t-block`, "
        "`staircase`, `sawtooth` in `tests/obstacles/`: concave corners, written for these laps and "
        "tuned on by nothing) the same preset's lap in `companion simulate`, and the ratio.\n\n"
    )
    rows = []
    for r in flown:
        t = r.get("result") or {}
        flight = r.get("flight") or {}
        ref = r.get("simulate") or {}
        lap, ref_lap = t.get("lap_time_s"), ref.get("lap_time_s")
        ratio = f"{lap / ref_lap:.2f}" if isinstance(lap, (int, float)) and isinstance(ref_lap, (int, float)) else ""
        rows.append(
            [
                r["vehicle"],
                f"`{r['model']}`",
                r["obstacle"],
                fmt(t.get("laps"), ".2f"),
                fmt(lap, ".1f", " s"),
                fmt(t.get("max_stall_s"), ".1f", " s"),
                fmt(flight.get("mean_speed_mps"), ".2f", " m/s"),
                fmt(flight.get("yaw_rate_tv_dps2"), ".1f"),
                fmt(t.get("min_clearance"), ".2f", " m"),
                fmt(t.get("collisions"), "d"),
                fmt(t.get("readings"), "d"),
                fmt(ref_lap, ".1f", " s") if "simulate" in r else "",
                ratio,
                f"{r.get('speedup'):g}",
                r.get("error") or "",
            ]
        )
    parts.append(
        md_table(
            [
                "vehicle",
                "model",
                "obstacle",
                "laps",
                "lap time",
                "longest stall",
                "mean speed",
                "yaw-rate TV (deg/s²)",
                "min clearance",
                "readings below d0",
                "readings",
                "lap in `simulate`",
                "ratio",
                "speed-up",
                "error",
            ],
            rows,
        )
    )
    cmds = "; ".join(f"`{c}`" for r in flown for c in r["commands"])
    parts.append("\n\n" + provenance(cmds, flown, data) + "\n")
    return "".join(parts)


#: the response comparison's rows: (key of ``companion response``'s fit summary, label, format, unit)
RESPONSE_ROWS: tuple[tuple[str, str, str, str], ...] = (
    ("speed_delay_s", "speed delay", ".2f", " s"),
    ("speed_tau_s", "speed time constant", ".3f", " s"),
    ("accel_max", "acceleration limit", ".2f", " m/s²"),
    ("decel_max", "deceleration limit", ".2f", " m/s²"),
    ("yaw_delay_s", "yaw-rate delay", ".2f", " s"),
    ("yaw_tau_s", "yaw-rate time constant", ".3f", " s"),
    ("yaw_rate_max", "largest steady yaw rate", ".2f", " rad/s"),
    ("turn_radius_min", "minimum turn radius (0: turns on the spot)", ".2f", " m"),
    ("yaw_gain_speed", "yaw gain speed (gain v / it below it; 0: none)", ".2f", " m/s"),
    ("course_tau_s", "course lag behind the heading", ".2f", " s"),
    ("rest_speed", "speed read at rest (p95)", ".3f", " m/s"),
    ("speed_rms", "speed fit RMS (the fitted model against its own log)", ".3f", " m/s"),
    ("yaw_rms", "yaw-rate fit RMS (the fitted model against its own log)", ".3f", " rad/s"),
)


def _response_cell(fit: dict, key: str, spec: str, unit: str) -> str:
    text = fmt(fit.get(key), spec, unit)
    if fit.get(f"{key}_binding") is False and key != "rest_speed":
        text += " (not seen binding)"
    return text


def render_response(data: dict) -> str:
    parts = [_quick_note(data), _load_note(data)]
    comps = data["comparisons"]
    for c in comps:
        if "skipped" in c:
            parts.append(f"- {c['model']}: skipped: {c['skipped']}.\n")
    flown = [c for c in comps if c.get("result")]
    for c in comps:
        if "error" in c and not c.get("result"):
            parts.append(f"- {c['model']}: failed: {c['error']}.\n")
    if not flown:
        parts.append(
            "\nSet `ARDUPILOT_ROVER` / `ARDUPILOT_COPTER` to ArduPilot's SITL binaries and run "
            "`companion report --only response`.\n"
        )
        return "".join(parts)
    parts.append(
        "\nThe response test (`sim/response_test.py`: speed steps, then yaw-rate steps at 0.3, 0.6, 0.8 m/s and at "
        "standstill) flown by ArduPilot's SITL and by the built-in SITL with the preset of the same name "
        f"(`sim/vehicle_models.py`), both at `--speedup {data.get('speedup', 2):g}`, each fitted by "
        "`companion identify`'s fit (`companion/core/identify.py`).\n"
    )
    for c in flown:
        r = c["result"]
        sides = [s for s in r["sides"] if s.get("fit")]
        prov_data = {"provenance": c["kept_provenance"]} if c.get("kept_provenance") else data
        cmd = f"`{c['command']}`"
        parts.append(f"\n### {c['model']}\n\n")
        if c.get("kept"):
            parts.append(f"Kept from an earlier run (not flown this time: {c['kept']}).\n\n")
        for s in r["sides"]:
            if not s.get("fit"):
                parts.append(f"- {s['label']}: {s.get('skipped') or s.get('error') or s.get('outcome')}.\n")
        if c.get("figure"):
            parts.append(
                f"![{c['model']}: commanded and measured speed and yaw rate, ArduPilot's SITL and the built-in model]"
                f"({c['figure']})\n\n"
            )
            parts.append(provenance(cmd, [c], prov_data) + "\n\n")
        rows = [
            [label, *[_response_cell(s["fit"], k, spec, unit) for s in sides]] for k, label, spec, unit in RESPONSE_ROWS
        ]
        rows.append(["turns on the spot", *["yes" if s["fit"].get("turned_at_standstill") else "no" for s in sides]])
        rows.append(["outcome", *[s.get("outcome", "") for s in sides]])
        b = r.get("between")
        if b:
            parts.append(
                f"The measured responses, one against the other over {fmt(b.get('common_s'), '.0f', ' s')}: "
                f"speed RMS {fmt(b.get('speed_rms'), '.3f', ' m/s')}, "
                f"yaw-rate RMS {fmt(b.get('yaw_rms'), '.3f', ' rad/s')}.\n\n"
            )
        parts.append(md_table(["figure", *[f"{s['label']}" for s in sides]], rows))
        inner = "\n".join(s["command"] for s in r["sides"] if s.get("command"))
        parts.append("\n\n" + provenance(cmd, [c], prov_data) + "\n")
        if inner:
            parts.append(f"\n<details><summary>the two SITLs</summary>\n\n```\n{inner}\n```\n\n</details>\n")
    return "".join(parts)


TITLES = {
    "bench": "Bench",
    "baselines": "Baselines",
    "ablations": "Ablations",
    "campaigns": "Campaigns",
    "demo": "Demo",
    "ardupilot": "ArduPilot SITL",
    "response": "Response against ArduPilot",
}


def render_section(name: str, data: dict | None, out: Path) -> str:
    head = f"## {TITLES[name]}\n\n"
    if data is None:
        return head + f"Not measured yet: `companion report --only {name}`.\n"
    body = {
        "bench": lambda: render_bench(data),
        "baselines": lambda: render_baselines(data, out),
        "ablations": lambda: render_ablations(data),
        "campaigns": lambda: render_campaigns(data, out),
        "demo": lambda: render_demo(data),
        "ardupilot": lambda: render_ardupilot(data),
        "response": lambda: render_response(data),
    }[name]()
    return head + body.strip() + "\n"


def load_sections(out: Path) -> dict[str, dict | None]:
    found: dict[str, dict | None] = {}
    for name in SECTIONS:
        path = out / "data" / f"{name}.json"
        try:
            found[name] = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError):
            found[name] = None
    return found


def render_document(out: Path) -> str:
    sections = load_sections(out)
    lines = [
        "# Results",
        "",
        "Written by `companion report` (`companion/commands/report.py`) from the runs it made; do not edit "
        "by hand. Every table and figure names the command that produced it, when it ran, the host and the "
        "commit; the raw output of every run is in `data/`. Regenerate all of it with `companion report`, "
        "or one section with `companion report --only SECTION` (sections: " + ", ".join(SECTIONS) + ").",
        "",
    ]
    for name in SECTIONS:
        d = sections[name]
        if d is None:
            lines.append(f"- [{TITLES[name]}](#{_anchor(TITLES[name])}): not measured yet.")
        else:
            p = d["provenance"]
            lines.append(
                f"- [{TITLES[name]}](#{_anchor(TITLES[name])}): {p['scale']['name']} scale, "
                f"{p['started_utc'].replace('T', ' ').rstrip('Z')} UTC, {p['duration_s']:.0f} s, "
                f"commit {commit_line(p['git'])}."
            )
    quick = [n for n, d in sections.items() if d is not None and d["provenance"]["scale"]["name"] != "full"]
    if quick:
        lines += ["", f"**Reduced runs** in: {', '.join(quick)} (each labelled below)."]
    lines.append("")
    for name in SECTIONS:
        lines += [render_section(name, sections[name], out), ""]
    return "\n".join(lines).rstrip() + "\n"


def _anchor(title: str) -> str:
    return re.sub(r"[^a-z0-9 -]", "", title.lower()).replace(" ", "-")


# ---------------------------------------------------------------------------------------------
# the README's headline


def render_headline(out: Path, link: str = "logs/results/RESULTS.md") -> str:
    """The README's table between the headline markers, from the data in ``out``."""
    s = load_sections(out)
    rows: list[list[str]] = []
    runs: list[dict] = []
    used: list[dict] = []
    b = s.get("baselines")
    if b:
        ratios, gm = baseline_ratios(b)
        pf = [r for r in b["runs"] if r["controller"] == "pf"]
        clear = [c for c in (_get(r, "min_clearance_m") for r in pf) if c is not None]
        laps = sum(1 for r in pf if (_get(r, "laps") or 0) >= 1.0 - 1e-9)
        worst = max(ratios.items(), key=lambda kv: kv[1]) if ratios else None
        rows.append(
            [
                f"lap time against the sliding-mode law, {len(pf)} obstacles (pf / sliding-mode, geometric mean)",
                f"{fmt(gm, '.2f')}" + (f" (worst {worst[1]:.2f}, `{short_name(worst[0])}`)" if worst else ""),
            ]
        )
        rows.append(
            [
                f"safety on the same {len(pf)} obstacles",
                f"{laps} full laps, {sum(_get(r, 'collisions') or 0 for r in pf)} collision periods, "
                f"smallest clearance {fmt(min(clear) if clear else None, '.2f', ' m')} (d0 = 0.3 m)",
            ]
        )
        runs += pf
        used.append(b)
    c = s.get("campaigns")
    if c:
        for r in c["runs"]:
            x = r.get("result") or {}
            label = "random obstacles" if r["name"] == "random" else "random obstacles with injected faults"
            rows.append(
                [
                    f"{label}, `companion campaign{' --faults' if r['name'] == 'faults' else ''} "
                    f"--episodes {fmt(x.get('episodes'), 'd')}`",
                    f"{fmt(x.get('completed'), 'd')} / {fmt(x.get('episodes'), 'd')} full laps, "
                    f"{fmt(x.get('collisions'), 'd')} with collisions, smallest clearance "
                    f"{fmt(x.get('min_clearance_m'), '.2f', ' m')}, "
                    f"lap p50 {fmt(x.get('lap_time_s_p50'), '.1f', ' s')}",
                ]
            )
            runs.append(r)
        used.append(c)
    be = s.get("bench")
    if be:
        res = ((be["runs"][0].get("result") or {}).get("results")) or []
        r5 = next((r for r in res if r["particles"] == 5000), None)
        if r5:
            rows.append(
                [
                    "control update at 5000 particles (`companion bench`)",
                    f"p50 {fmt(r5.get('update_ms_p50'), '.2f', ' ms')}, "
                    f"p99 {fmt(r5.get('update_ms_p99'), '.2f', ' ms')}, "
                    f"{fmt(r5.get('speedup_vs_reference'), '.0f', 'x')} the numpy reference",
                ]
            )
            runs += be["runs"]
            used.append(be)
    d = s.get("demo")
    if d and d["runs"]:
        x = d["runs"][0].get("result") or {}
        rows.append(
            [
                f"`companion demo --seed {fmt(x.get('seed'), 'd')}` (`complex` over MAVLink, lockstep)",
                f"lap {fmt(x.get('lap_time_s'), '.1f', ' s')}, "
                f"min clearance {fmt(x.get('min_clearance_m'), '.2f', ' m')}, "
                f"{fmt(x.get('sim_speedup'), '.0f', 'x')} real time",
            ]
        )
        runs.append(d["runs"][0])
        used.append(d)
    if not rows:
        return f"Not measured yet: run `companion report` (it writes [{link}]({link}) and this table).\n"
    scales = sorted({u["provenance"]["scale"]["name"] for u in used})
    commits = sorted({commit_line(u["provenance"]["git"]) for u in used})
    # every host the sections ran on, in the sections' order (a machine may change between runs;
    # each section's load is in its own provenance line)
    hosts = list(dict.fromkeys(host_line(u["provenance"]["host"], load=False) for u in used))
    table = md_table(["measure", "result"], rows)
    note = "" if scales == ["full"] else f" **Scale: {', '.join(scales)} (reduced runs).**"
    busy = [u["section"] for u in used if _load_note(u)]
    if busy:
        note += (
            f" The machine was busy during {', '.join(busy)} (load average above its cores): "
            "their times are not the code's alone."
        )
    return (
        table
        + "\n\n"
        + f"Command: `companion report` (sections {', '.join(u['section'] for u in used)}; every run's own command "
        + f"is in [{link}]({link})) · Date: {_span(runs)} · Host: {'; '.join(hosts)} · "
        + f"Commit: {', '.join(commits)}.{note}\n"
    )


def write_headline(readme: Path, text: str) -> bool:
    """Replace the text between the markers in ``readme``; False when the markers are missing."""
    doc = readme.read_text(encoding="utf-8")
    a, b = doc.find(HEADLINE_START), doc.find(HEADLINE_END)
    if a < 0 or b < a:
        return False
    new = doc[: a + len(HEADLINE_START)] + "\n" + text.rstrip() + "\n" + doc[b:]
    if new != doc:
        readme.write_text(new, encoding="utf-8")
    return True
