"""``companion response``: the same command sequence flown by ArduPilot's SITL and by the built-in model.

    companion response --model rover                 # ArduRover --model rover vs companion sim --model rover
    companion response --model rover-skid --plot skid.png --data skid.json
    companion response --model quad --speedup 2      # ArduCopter --model quad at 3 m vs the built-in quad
    companion response --model rover --reference builtin:unicycle   # two built-in models, no ArduPilot

Each side flies the response test (sim/response_test.py, the sequence of ``companion identify
--fly``) and is recorded (``--log-dir``), then fitted by ``companion identify``'s fit
(companion/core/identify.py: delays, time constants, limits):

- the reference: ArduPilot's SITL model of the same name (``sim.ardupilot.response_setup``: the
  binary from ``ARDUPILOT_ROVER`` / ``ARDUPILOT_COPTER``, its default parameters, ``rover-skid.parm``
  for the skid model, ArduPilot's avoidance off), on a free loopback UDP port; without the binary
  this side is skipped with the reason. ``--reference builtin:NAME`` flies the built-in SITL with
  the preset NAME in its place.
- the model: ``companion sim --model NAME`` (sim/vehicle_models.py), a copter identity for ``quad``.

Both run at the same ``--speedup`` (the response test's loop answers in wall time, so its latency
in vehicle time grows with the speed-up alike on both). Prints the fitted figures side by side
and, last, one JSON line: per side the command, the recording, the outcome and the fit; and the
RMS between the two measured responses on the common time (``between``), the model's recording
shifted in time onto the reference's commands (:func:`align`). ``--data`` writes that
and the decimated series (what ``--plot`` and ``companion report``'s section ``response`` draw).
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

SERIES_KEYS = ("t", "u_v", "y_v", "u_w", "y_w")
SERIES_STEP = 2  # keep every 2nd sample of the 20 ms fitting grid in --data: 40 ms
#: the figures of the table, in order: (key in :func:`summary`, label, unit, digits)
FIGURES: tuple[tuple[str, str, str, int], ...] = (
    ("speed_delay_s", "speed delay", "s", 2),
    ("speed_tau_s", "speed time constant", "s", 3),
    ("accel_max", "acceleration limit", "m/s^2", 2),
    ("decel_max", "deceleration limit", "m/s^2", 2),
    ("v_max", "speed reached", "m/s", 2),
    ("yaw_delay_s", "yaw-rate delay", "s", 2),
    ("yaw_tau_s", "yaw-rate time constant", "s", 3),
    ("yaw_rate_max", "yaw-rate limit", "rad/s", 2),
    ("turn_radius_min", "minimum turn radius", "m", 2),
    ("yaw_gain_speed", "yaw gain speed (gain v / it below it)", "m/s", 2),
    ("course_tau_s", "course lag behind the heading", "s", 2),
    ("rest_speed", "speed read at rest (p95)", "m/s", 3),
    ("heading_lag_s", "heading lag in a turn", "s", 2),
    ("speed_rms", "speed fit RMS", "m/s", 3),
    ("yaw_rms", "yaw-rate fit RMS", "rad/s", 3),
)


def add_arguments(p: argparse.ArgumentParser) -> None:
    from sim.ardupilot import RESPONSE_MODELS

    p.add_argument("--model", required=True, choices=list(RESPONSE_MODELS), help="the built-in model to compare")
    p.add_argument(
        "--reference",
        default="ardupilot",
        metavar="ardupilot|builtin:NAME",
        help="the other side: ArduPilot's SITL model of the same name (default; ARDUPILOT_ROVER / "
        "ARDUPILOT_COPTER), or the built-in SITL with the preset NAME",
    )
    p.add_argument("--speedup", type=float, default=2.0, help="both SITLs' speed-up (default 2)")
    p.add_argument("--log-dir", default="logs/response", help="where the two recordings go (default logs/response/)")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="draw both responses against the commands")
    p.add_argument("--data", metavar="FILE.json", default=None, help="write the fits and the decimated series")
    p.add_argument("--altitude", type=float, default=3.0, help="copters: take-off altitude in m (default 3)")
    p.add_argument("--max-wall", type=float, default=None, metavar="S", help="give up a side after S wall s")


# --- the two sides ------------------------------------------------------------------------------


def _wall_budget(speedup: float) -> float:
    """Wall s for one side: ArduPilot's ~45 s to arm, a copter's take-off, the ~150 s sequence, a
    landing; at ``speedup``, with room for a loaded machine."""
    return 120.0 + 3.0 * 260.0 / speedup


def fly_ardupilot(setup: Any, workdir: Path, log_dir: Path, name: str, altitude: float, max_wall: float) -> dict:
    """ArduPilot's SITL on a free port, the response test on its SERIAL0; the side's record."""
    from companion.commands.identify import fly_response_test
    from sim import ardupilot

    label = f"ArduPilot SITL --model {setup.model}"
    port = ardupilot.free_udp_port()
    instance = ardupilot.free_instance()
    if instance is None:
        return {"kind": "ardupilot", "label": label, "skipped": "no free ArduPilot instance ports on loopback"}
    cmd = ardupilot.autopilot_command(setup, instance, ardupilot.parm_file(workdir), [port])
    shown = ardupilot._shown(cmd).replace(str(workdir), '"$WORKDIR"')
    started = time.perf_counter()
    with open(workdir / "ardupilot.log", "w") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, cwd=workdir)
        try:
            path, rt = fly_response_test(
                f"udpin:127.0.0.1:{port}", log_dir, name, altitude_m=altitude, max_wall_s=max_wall, console=None
            )
        finally:
            ardupilot.stop(proc)
    return {
        "kind": "ardupilot",
        "label": label,
        "command": shown,
        "binary": str(setup.binary),
        "defaults": [Path(d).name for d in setup.defaults] + ["AVOID_ENABLE 0, FENCE_ENABLE 0"],
        "log": str(path),
        "outcome": rt.outcome,
        "params": rt.params,
        "wall_s": round(time.perf_counter() - started, 1),
    }


def fly_builtin(model: str, speedup: float, log_dir: Path, name: str, altitude: float, max_wall: float) -> dict:
    """``companion sim --model MODEL`` on a free port, the response test against it; the side's record."""
    from companion.commands.identify import fly_response_test
    from sim import ardupilot, vehicle_models

    port = ardupilot.free_udp_port()
    identity = "copter" if model in vehicle_models.COPTERS else "rover"
    cmd = ardupilot.companion_command(
        "sim",
        "--model",
        model,
        "--vehicle",
        identity,
        "--listen",
        f"udpin:127.0.0.1:{port}",
        "--speedup",
        f"{speedup:g}",
    )
    started = time.perf_counter()
    with tempfile.TemporaryFile("w+") as out:
        proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=ardupilot.child_env())
        try:
            path, rt = fly_response_test(
                f"udpout:127.0.0.1:{port}", log_dir, name, altitude_m=altitude, max_wall_s=max_wall, console=None
            )
        finally:
            ardupilot.stop(proc)
    return {
        "kind": "builtin",
        "label": f"built-in SITL --model {model}",
        "command": ardupilot._shown(cmd).replace(f"127.0.0.1:{port}", "127.0.0.1:PORT"),
        "log": str(path),
        "outcome": rt.outcome,
        "params": rt.params,
        "wall_s": round(time.perf_counter() - started, 1),
    }


# --- fitting and comparing ----------------------------------------------------------------------


def fit_recording(path: str | Path) -> tuple[Any, dict[str, Any]]:
    """``companion identify``'s fit of a recording: (VehicleFit, the log read)."""
    from companion.commands.identify import read_log
    from companion.core.identify import identify

    log = read_log(path)
    fit = identify(
        log["t_cmd"], log["v_cmd"], log["w_cmd"], log["t_odo"], log["v_odo"], log["w_odo"], v_lat_odo=log["lat_odo"]
    )
    return fit, log


def _num(x: Any) -> float | None:
    return float(x) if x is not None and math.isfinite(float(x)) else None


def summary(fit: Any) -> dict[str, Any]:
    """The figures of the comparison table (None where the fit could not tell)."""
    section = fit.vehicle_section()
    out: dict[str, Any] = {k: _num(section.get(k)) for k, *_ in FIGURES if k in section}
    for k in ("accel_max", "decel_max", "yaw_rate_max", "turn_radius_min", "v_max", "rest_speed"):
        lim = fit.limits.get(k)
        if lim is not None:
            out[k] = _num(lim.value)
            out[f"{k}_binding"] = bool(lim.binding)
    out["turn_radius_min"] = 0.0 if fit.turned_at_standstill else out.get("turn_radius_min")
    out.update(
        heading_lag_s=_num(fit.heading_lag_s),
        speed_rms=_num(fit.speed.rms),
        yaw_rms=_num(fit.yaw.rms),
        speed_rms_ideal=_num(fit.speed.rms_ideal),
        yaw_rms_ideal=_num(fit.yaw.rms_ideal),
        turned_at_standstill=fit.turned_at_standstill,
        turn_gains={f"{lv.v_cmd:g}": _num(lv.gain) for lv in fit.turn_levels},
        duration_s=_num(fit.duration_s),
    )
    return out


# a grid sample whose latest setpoint is older than this many setpoint periods was not flown on
# the sequence's schedule (the driver was starved, as a paced SITL on a busy machine can make it)
LATE_PERIODS = 2.5


def series(fit: Any, step: int = 1, t_cmd: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """The fit's grid (commands held, odometry interpolated), ``t`` from the first setpoint; every
    ``step``-th sample, samples without odometry as NaN. With the setpoint times ``t_cmd``: ``late``
    (1.0 where the latest setpoint is older than LATE_PERIODS of their median period)."""
    s = fit.series
    valid = np.asarray(s["mask_v"], dtype=bool) & np.asarray(s["mask_w"], dtype=bool)
    out = {"t": s["t"] - s["t"][0], "u_v": s["u_v"], "u_w": s["u_w"]}
    out["y_v"] = np.where(valid, s["y_v"], np.nan)
    out["y_w"] = np.where(valid, s["y_w"], np.nan)
    if t_cmd is not None and len(t_cmd) >= 2:
        tc = np.sort(np.asarray(t_cmd, dtype=float))
        k = np.clip(np.searchsorted(tc, s["t"], side="right") - 1, 0, len(tc) - 1)
        out["late"] = (s["t"] - tc[k] > LATE_PERIODS * float(np.median(np.diff(tc)))).astype(float)
    return {k: np.asarray(v, dtype=float)[::step] for k, v in out.items()}


def align(a: dict[str, np.ndarray], b: dict[str, np.ndarray], max_shift_s: float = 1.0) -> float:
    """The shift (s) to subtract from ``b``'s time so that its commands match ``a``'s best (least
    squares over +-``max_shift_s`` on ``a``'s grid step): the two recordings start their clocks at
    their first setpoints, which may lie a setpoint period or two apart from the sequence's start."""
    dt = float(np.median(np.diff(a["t"])))
    shifts = np.arange(-max_shift_s, max_shift_s + dt / 2, dt)
    end = min(a["t"][-1], b["t"][-1]) - max_shift_s
    t = a["t"][(a["t"] >= max_shift_s) & (a["t"] <= end)]
    cost = [
        sum(np.mean((np.interp(t + sh, b["t"], b[f"u_{k}"]) - np.interp(t, a["t"], a[f"u_{k}"])) ** 2) for k in "vw")
        for sh in shifts
    ]
    return float(shifts[int(np.argmin(cost))])


def between(a: dict[str, np.ndarray], b: dict[str, np.ndarray]) -> dict[str, Any]:
    """RMS of ``b``'s measured speed and yaw rate against ``a``'s on their common time (``b``
    interpolated onto ``a``'s samples), and of their commands (how well the two ran the same
    sequence). Samples where either side's setpoints came late (``late``, see :func:`series`) are
    left out of all four, and counted (``late_s``): there the two did not fly the same commands."""
    end = min(a["t"][-1], b["t"][-1])
    keep = a["t"] <= end
    t = a["t"][keep]
    late = np.zeros(len(t), dtype=bool)
    if "late" in a:
        late |= a["late"][keep] > 0
    if "late" in b:
        late |= np.interp(t, b["t"], b["late"]) > 0
    dt = float(np.median(np.diff(t))) if len(t) > 1 else 0.0
    out: dict[str, Any] = {"common_s": _num(end), "late_s": round(float(late.sum()) * dt, 3)}
    for key in ("v", "w"):
        ya, yb = a[f"y_{key}"][keep], np.interp(t, b["t"], b[f"y_{key}"])
        ok = np.isfinite(ya) & np.isfinite(yb) & ~late
        out[f"{'speed' if key == 'v' else 'yaw'}_rms"] = (
            _num(np.sqrt(np.mean((ya[ok] - yb[ok]) ** 2))) if ok.any() else None
        )
        ua, ub = a[f"u_{key}"][keep][~late], np.interp(t, b["t"], b[f"u_{key}"])[~late]
        out[f"{'speed' if key == 'v' else 'yaw'}_command_rms"] = (
            _num(np.sqrt(np.mean((ua - ub) ** 2))) if len(ua) else None
        )
    out["samples"] = int((~late).sum())
    return out


def _rounded(arr: np.ndarray) -> list[float | None]:
    return [None if not math.isfinite(x) else round(float(x), 4) for x in arr]


def plot(data: dict[str, Any], out: str | Path) -> bool:
    """Draw ``data`` (the ``--data`` JSON): False when no side has a series."""
    from companion.telemetry.plot import plot_response_comparison

    sides = []
    for side in data["sides"]:
        if side.get("series"):
            fit = side.get("fit") or {}
            note = (
                f"speed delay {fit.get('speed_delay_s') or 0:.2f} s, tau {fit.get('speed_tau_s') or 0:.2f} s; "
                f"yaw delay {fit.get('yaw_delay_s') or 0:.2f} s, tau {fit.get('yaw_tau_s') or 0:.2f} s"
            )
            arrays = {k: np.array([np.nan if x is None else x for x in side["series"][k]]) for k in SERIES_KEYS}
            sides.append({"label": side["label"], "note": note, **arrays})
    if not sides:
        return False
    title = f"the response test, {data['model']}: " + " vs ".join(s["label"] for s in sides)
    plot_response_comparison(out, sides, title)
    return True


def table(data: dict[str, Any]) -> list[list[str]]:
    """Rows (figure, one column per side) of the fitted figures."""
    rows = []
    flown = [s for s in data["sides"] if s.get("fit")]
    for key, label, unit, digits in FIGURES:
        cells = []
        for s in flown:
            v = s["fit"].get(key)
            text = "–" if v is None else f"{v:.{digits}f} {unit}"
            if s["fit"].get(f"{key}_binding") is False and key not in ("rest_speed", "v_max"):
                text += " (not binding)"
            cells.append(text)
        rows.append([label, *cells])
    rows.append(["turns on the spot", *["yes" if s["fit"].get("turned_at_standstill") else "no" for s in flown]])
    return rows


# --- the command --------------------------------------------------------------------------------


def compare(args: argparse.Namespace) -> dict[str, Any]:
    from companion.cli import UsageError
    from sim import ardupilot, vehicle_models

    ref = args.reference
    if not (ref == "ardupilot" or (ref.startswith("builtin:") and ref[8:] in vehicle_models.names())):
        raise UsageError(
            f"--reference must be ardupilot or builtin:NAME ({', '.join(vehicle_models.names())}), got {ref!r}"
        )
    if not (math.isfinite(args.speedup) and 0 < args.speedup <= 20):
        raise UsageError(f"--speedup must be in (0, 20], got {args.speedup}")
    log_dir = Path(args.log_dir)
    log_dir.mkdir(parents=True, exist_ok=True)
    wall = args.max_wall if args.max_wall is not None else _wall_budget(args.speedup)
    sides: list[dict[str, Any]] = []
    if ref == "ardupilot":
        setup = ardupilot.response_setup(args.model)
        if isinstance(setup, str):
            sides.append({"kind": "ardupilot", "label": f"ArduPilot SITL --model {args.model}", "skipped": setup})
        else:
            from dataclasses import replace

            setup = replace(setup, speedup=args.speedup)
            with tempfile.TemporaryDirectory(prefix=f"companion-response-{args.model}-") as tmp:
                sides.append(fly_ardupilot(setup, Path(tmp), log_dir, f"ardupilot-{args.model}", args.altitude, wall))
    else:
        side = fly_builtin(ref[8:], args.speedup, log_dir, f"builtin-{ref[8:]}", args.altitude, wall)
        sides.append({**side, "kind": "reference"})
    sides.append(fly_builtin(args.model, args.speedup, log_dir, f"builtin-{args.model}", args.altitude, wall))
    full: list[dict[str, np.ndarray] | None] = []
    for side in sides:
        if "log" not in side:
            full.append(None)
            continue
        try:
            fit, log = fit_recording(side["log"])
        except (ValueError, UsageError) as exc:  # IdentifyError is a ValueError
            side["error"] = f"fit: {exc}"
            full.append(None)
            continue
        side["fit"] = summary(fit)
        full.append(series(fit, t_cmd=log["t_cmd"]))
    data: dict[str, Any] = {"model": args.model, "speedup": args.speedup, "sides": sides}
    if all(f is not None for f in full) and len(full) == 2:
        a, b = full
        assert a is not None and b is not None
        shift = align(a, b)
        b["t"] = b["t"] - shift
        data["between"] = {**between(a, b), "shift_s": round(shift, 3)}
    for side, f in zip(sides, full):
        if f is not None:
            side["series"] = {k: _rounded(f[k][::SERIES_STEP]) for k in SERIES_KEYS}
    return data


def _print_table(data: dict[str, Any]) -> None:
    flown = [s for s in data["sides"] if s.get("fit")]
    print(f"companion response: {data['model']}, speed-up {data['speedup']:g}")
    for s in data["sides"]:
        state = s.get("skipped") and f"skipped: {s['skipped']}" or s.get("error") or s.get("outcome")
        print(f"  {s['label']}: {state}" + (f"; {s['log']}" if s.get("log") else ""))
        if s.get("command"):
            print(f"    {s['command']}")
    if not flown:
        return
    rows = table(data)
    widths = [max(len(r[i]) for r in [["figure", *[s["label"] for s in flown]], *rows]) for i in range(len(rows[0]))]
    head = ["figure", *[s["label"] for s in flown]]
    for r in [head, *rows]:
        print("  " + "  ".join(c.ljust(w) for c, w in zip(r, widths)))
    b = data.get("between")
    if b:
        print(
            f"  measured response, one against the other over {b['common_s']:.0f} s: "
            f"speed RMS {b['speed_rms']:.3f} m/s, yaw-rate RMS {b['yaw_rms']:.3f} rad/s"
        )


def run(args: argparse.Namespace) -> int:
    data = compare(args)
    if args.data:
        Path(args.data).parent.mkdir(parents=True, exist_ok=True)
        Path(args.data).write_text(json.dumps(data) + "\n", encoding="utf-8")
    if args.plot:
        plot(data, args.plot)
    _print_table(data)
    brief = {
        **{k: v for k, v in data.items() if k != "sides"},
        "sides": [{k: v for k, v in s.items() if k != "series"} for s in data["sides"]],
    }
    print(json.dumps(brief))
    flown = [s for s in data["sides"] if s.get("fit")]
    return 0 if flown and all(s.get("outcome") == "completed" for s in flown) else 1
