"""``replay --info``: what a recording holds (topics, counts and rates, duration, vehicles), the
run it records (kind, seed, controller, particles, obstacle) and whether it is complete."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

from companion.telemetry import logreader
from protocols.errors import FieldError


def info(path: str | Path) -> dict[str, Any]:
    """``logreader.info`` plus a short ``run`` summary (kind, vehicle, seed, controller,
    particles, obstacle name) and the per-topic mean rate in Hz."""
    d = logreader.info(path)
    if d["messages"] == 0 and d["error"] and "magic" in d["error"]:
        raise FieldError(str(path), d["error"])
    run_meta = (d.get("metadata") or {}).get("run") or {}
    cfg = run_meta.get("config") if isinstance(run_meta.get("config"), dict) else {}
    obstacle = run_meta.get("obstacle") if isinstance(run_meta.get("obstacle"), dict) else None
    d["run"] = {
        "kind": run_meta.get("kind"),
        "vehicle": run_meta.get("vehicle"),
        "seed": run_meta.get("seed"),
        "controller": run_meta.get("controller"),
        "format": run_meta.get("format"),
        "particles": (cfg.get("estimator") or {}).get("n_particles") if cfg else None,
        "direction": cfg.get("direction") if cfg else None,
        "obstacle": obstacle.get("name") if obstacle else None,
    }
    # "complete" means the whole run is in the file, not only that the file was closed: its "end"
    # record (written at close, after the last message) says nothing was dropped. A file without
    # one (a run that never closed it, or written before end records) is not called complete.
    end = (d.get("metadata") or {}).get("end")
    d["closed"] = bool(d["complete"])
    d["end"] = end
    d["dropped"] = int(end.get("dropped", 0)) + int(end.get("unrecorded", 0)) if isinstance(end, dict) else None
    if d["closed"]:
        if not isinstance(end, dict):
            d["complete"], d["error"] = False, "closed, but no end record: whether the run's end is in it is unknown"
        elif end.get("complete") is not True:
            d["complete"] = False
            d["error"] = (f"closed by {end.get('closed_by')}" if end.get("closed_by") != "service" else "closed") + (
                f", {d['dropped']} items dropped" if d["dropped"] else ""
            )
    dur = d["duration_s"]
    for t in d["topics"].values():
        t["rate_hz"] = (t["count"] - 1) / dur if dur > 0 and t["count"] > 1 else None
    return d


def format_info(d: Mapping[str, Any]) -> str:
    r = d["run"]
    mb = d["bytes"] / 1e6
    state = (
        "complete"
        if d["complete"]
        else (f"INCOMPLETE ({d['error']})" if d.get("closed") else f"UNFINISHED ({d['error']})")
    )
    lines = [f"log       {d['path']}  ({mb:.2f} MB, {state})"]
    if any(v is not None for v in r.values()):
        lines.append(
            f"run       kind {r['kind']}  vehicle {r['vehicle']}  controller {r['controller']}  seed {r['seed']}  "
            f"particles {r['particles']}  obstacle {r['obstacle']}  direction {r['direction']}"
        )
    else:
        lines.append('run       no "run" metadata record')
    start = (d["start_ns"] or 0) / 1e9
    end = (d["end_ns"] or 0) / 1e9
    lines.append(f"duration  {d['duration_s']:.3f} s ({start:.3f} .. {end:.3f} s log time), {d['messages']} messages")
    lines.append(f"vehicles  {', '.join(d['vehicles']) or '-'}")
    end = d.get("end")
    if isinstance(end, dict):
        lines.append(
            f"end       {end.get('messages')} messages recorded, {end.get('dropped')} items dropped before the"
            f" recorder, {end.get('unrecorded')} not written; closed by {end.get('closed_by')}"
        )
    elif d.get("closed"):
        lines.append("end       no end record")
    if d["duration_s"] > 0:
        lines.append(f"size      {d['bytes'] / (d['duration_s'] / 60.0) / 1e6:.2f} MB per minute of log time")
    w = max([len(k) for k in d["topics"]] + [5])
    lines.append(f"  {'topic':<{w}}  {'count':>7}  {'rate':>8}  schema")
    for name, t in d["topics"].items():
        rate = f"{t['rate_hz']:.2f} Hz" if t.get("rate_hz") else "-"
        lines.append(f"  {name:<{w}}  {t['count']:>7}  {rate:>8}  {t['schema']}")
    return "\n".join(lines)
