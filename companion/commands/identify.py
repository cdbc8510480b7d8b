"""``companion identify``: fit the vehicle's response (delays, lags, limits) from a recording.

    companion identify LOG.mcap                          # fit, print, and print the [vehicle] TOML
    companion identify LOG.mcap --toml vehicle.toml --plot fit.png --json fit.json
    companion identify --fly udpin:127.0.0.1:14551       # fly the response test first, then fit it
    companion identify --fly udpout:127.0.0.1:14550 --log-dir logs --reverse -0.3

Any recording with ``setpoint`` and ``pose`` topics will do: a response test (``--fly``,
sim/response_test.py) or an ordinary ``companion run`` / ``demo`` / ``simulate`` log. Odometry
comes from the raw ATTITUDE (yaw rate) and LOCAL_POSITION_NED (velocity along the heading,
signed) frames on ``mavlink/in`` when the log has them, else from ``pose`` (its ``v`` and the
derivative of its heading). The model and how each figure is fitted: companion/core/identify.py.

Prints each figure with how it was found and the goodness of the fit (the RMS of the model's
prediction from the commands against the log, beside the ideal unicycle's), the autopilot
parameters the response test read, and the ``[vehicle]`` section; ``--toml`` writes that
section to a file. A log without setpoints (or without odometry) is an error: exit 2.
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import sys
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np

from protocols import frames


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("log", nargs="?", default=None, help="the MCAP recording to fit (not with --fly)")
    p.add_argument("--vehicle", default=None, help="the vehicle to fit in a log of several (default: the only one)")
    p.add_argument("--toml", metavar="FILE", default=None, help="write the [vehicle] section to FILE")
    p.add_argument("--json", metavar="FILE", default=None, help="write every figure (and the windows) as JSON")
    p.add_argument("--plot", metavar="FILE.png", default=None, help="draw commands, response and the fitted model")
    p.add_argument("--dt", type=float, default=0.02, help="fitting grid step in s (default 0.02)")
    p.add_argument("--max-delay", type=float, default=1.0, help="longest delay searched, s (default 1)")
    p.add_argument("--start", type=float, default=None, metavar="S", help="fit from S s after the first setpoint")
    p.add_argument("--end", type=float, default=None, metavar="S", help="fit until S s after the first setpoint")
    g = p.add_argument_group("flying the response test (sim/response_test.py)")
    g.add_argument("--fly", metavar="URL", default=None, help="connect (pymavlink URL), fly the sequence, then fit")
    g.add_argument("--log-dir", default="logs", help="--fly: where the recording goes (default logs/)")
    g.add_argument("--altitude", type=float, default=3.0, help="--fly, copters: take-off altitude in m (default 3)")
    g.add_argument("--reverse", type=float, default=None, metavar="V", help="--fly: end with a reverse step at V < 0")
    g.add_argument("--odometry-hz", type=float, default=50.0, help="--fly: pose streams requested (default 50 Hz)")
    g.add_argument("--param", action="append", default=[], metavar="NAME", help="--fly: also read this parameter")
    g.add_argument("--sysid", type=int, default=1, help="--fly: the vehicle's system id (default 1)")
    g.add_argument("--name", default="v1", help="--fly: the vehicle's name in the recording (default v1)")
    g.add_argument("--max-wall", type=float, default=None, metavar="S", help="--fly: give up after S wall s")


# --- reading a recording --------------------------------------------------------------------------


Odometry = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]  # t, forward speed, yaw rate, lateral speed


def _frames_odometry(frames_in: list[tuple[int, bytes]]) -> Odometry | None:
    """(t, forward speed, yaw rate, speed across the heading) at the LOCAL_POSITION_NED times of
    the autopilot, from raw frames; None when there are fewer than 10 ATTITUDE or
    LOCAL_POSITION_NED frames."""
    from pymavlink.dialects.v20 import common as mavlink2

    parser = mavlink2.MAVLink(None)
    parser.robust_parsing = True
    att: dict[tuple[int, int], list[tuple[float, float, float]]] = {}
    lpn: dict[tuple[int, int], list[tuple[float, float, float]]] = {}
    autopilots: set[tuple[int, int]] = set()
    for _, data in frames_in:
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:
            parser = mavlink2.MAVLink(None)
            parser.robust_parsing = True
            continue
        for m in msgs:
            mtype = m.get_type()
            src = (m.get_srcSystem(), m.get_srcComponent())
            if mtype == "ATTITUDE":
                att.setdefault(src, []).append((m.time_boot_ms / 1000.0, float(m.yaw), float(m.yawspeed)))
            elif mtype == "LOCAL_POSITION_NED":
                lpn.setdefault(src, []).append((m.time_boot_ms / 1000.0, float(m.vx), float(m.vy)))
            elif mtype == "HEARTBEAT" and m.autopilot != mavlink2.MAV_AUTOPILOT_INVALID:
                autopilots.add(src)
    sources = [s for s in att if s in lpn and len(att[s]) >= 10 and len(lpn[s]) >= 10]
    if not sources:
        return None
    src = max(sources, key=lambda s: (s in autopilots, len(lpn[s])))
    a = np.array(sorted(set(att[src])))
    p = np.array(sorted(set(lpn[src])))
    heading = np.unwrap(np.array([frames.yaw_ned_to_heading(y) for y in a[:, 1]]))
    th = np.interp(p[:, 0], a[:, 0], heading)
    vx_map, vy_map = p[:, 2], p[:, 1]  # map x east = NED y, map y north = NED x
    v = vx_map * np.cos(th) + vy_map * np.sin(th)
    lat = -vx_map * np.sin(th) + vy_map * np.cos(th)
    w = np.interp(p[:, 0], a[:, 0], -a[:, 2])  # map yaw rate = -NED yawspeed
    return p[:, 0], v, w, lat


def _pose_odometry(poses: list[dict]) -> Odometry | None:
    """(t, v, yaw rate, speed across the heading) from ``pose`` messages: v as recorded, the yaw
    rate from the heading, the lateral speed from the positions."""
    keys = ("t", "theta", "v", "x", "y")
    rows = sorted({tuple(float(m[k]) for k in keys) for m in poses if all(m.get(k) is not None for k in keys)})
    rows = [r for r in rows if all(math.isfinite(x) for x in r)]
    if len(rows) < 10:
        return None
    arr = np.array(rows)
    t, th, v = arr[:, 0], np.unwrap(arr[:, 1]), arr[:, 2]
    dx, dy = np.gradient(arr[:, 3], t), np.gradient(arr[:, 4], t)
    return t, v, np.gradient(th, t), -dx * np.sin(th) + dy * np.cos(th)


def read_log(path: str | Path, vehicle: str | None = None) -> dict[str, Any]:
    """Setpoints, odometry and metadata of one vehicle in a recording. Raises UsageError for a log
    that has no setpoints or no odometry, or several vehicles and no ``vehicle``."""
    from companion.cli import UsageError
    from companion.telemetry import logreader

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"{path}: no such file")
    rec = logreader.read_messages(path, ["setpoint", "pose", "mavlink/in"])
    if rec.error and rec.count == 0:
        raise UsageError(f"{path}: {rec.error}")
    vehicles = sorted({m.vehicle for m in rec.messages if m.topic == "setpoint"})
    if not vehicles:
        raise UsageError(
            f"{path} has no setpoint messages: nothing was commanded, so there is no response to fit "
            "(fly the response test: companion identify --fly URL)"
        )
    if vehicle is None:
        if len(vehicles) > 1:
            raise UsageError(f"{path} holds several vehicles ({', '.join(vehicles)}): choose one with --vehicle")
        vehicle = vehicles[0]
    elif vehicle not in vehicles:
        raise UsageError(f"{path} has no setpoints of vehicle {vehicle!r} (it has {', '.join(vehicles)})")
    sp, poses, raw = [], [], []
    bad = 0
    for m in rec.messages:
        if m.vehicle != vehicle:
            continue
        try:
            msg = m.decode()
            if m.topic == "setpoint":
                sp.append((msg["t_ns"] / 1e9, float(msg["v"]), float(msg["yaw_rate"])))
            elif m.topic == "pose":
                poses.append(msg)
            else:
                raw.append((m.log_time, base64.b64decode(msg["data"])))
        except (ValueError, KeyError, TypeError):
            bad += 1
    odo = _frames_odometry(raw) if raw else None
    source = "ATTITUDE + LOCAL_POSITION_NED frames"
    if odo is None:
        odo = _pose_odometry(poses)
        source = "pose topic (yaw rate from the heading)"
    if odo is None:
        raise UsageError(f"{path} has setpoints but no odometry (pose messages or ATTITUDE / LOCAL_POSITION_NED)")
    meta: dict[str, Any] = {}
    for k, v in rec.metadata.get("run", {}).items():
        try:
            meta[k] = json.loads(v)
        except ValueError:
            meta[k] = v
    spa = np.array(sp)
    return {
        "path": str(path),
        "vehicle": vehicle,
        "t_cmd": spa[:, 0],
        "v_cmd": spa[:, 1],
        "w_cmd": spa[:, 2],
        "t_odo": odo[0],
        "v_odo": odo[1],
        "w_odo": odo[2],
        "lat_odo": odo[3],
        "odometry": source,
        "metadata": meta,
        "undecodable": bad,
        "complete": rec.complete,
        "log_error": rec.error,
    }


# --- output -------------------------------------------------------------------------------------


def _fmt(x: float | None, unit: str = "", digits: int = 3) -> str:
    if x is None or not math.isfinite(x):
        return "-"
    return f"{x:.{digits}f}{(' ' + unit) if unit else ''}"


KEY_UNITS = {
    "v_max": "m/s",
    "accel_max": "m/s^2",
    "decel_max": "m/s^2",
    "yaw_rate_max": "rad/s",
    "yaw_delay_s": "s",
    "yaw_tau_s": "s",
    "speed_delay_s": "s",
    "speed_tau_s": "s",
    "turn_radius_min": "m",
    "lateral_accel_max": "m/s^2",
    "yaw_gain_speed": "m/s",
    "course_tau_s": "s",
    "reverse_speed_max": "m/s",
    "rest_speed": "m/s",
}


_MAY = {
    "turn_radius_min": "it may turn tighter",
    "v_max": "it may go faster",
    "accel_max": "it may accelerate harder",
    "decel_max": "it may brake harder",
    "yaw_rate_max": "it may turn faster",
    "lateral_accel_max": "it may take more",
}


def _notes(fit: Any) -> dict[str, str]:
    """Per [vehicle] key: how it was found, and whether it is a limit seen binding or a bound."""
    from companion.core.identify import VEHICLE_KEYS

    out: dict[str, str] = {}
    for k in VEHICLE_KEYS:
        lim = fit.limits.get(k)
        if lim is not None:
            tag = "" if lim.binding or k == "rest_speed" else f"; not seen binding: {_MAY[k]}"
            out[k] = lim.how + tag
    out["speed_delay_s"] = out["speed_tau_s"] = f"speed fit, RMS {fit.speed.rms:.3f} m/s"
    out["yaw_delay_s"] = out["yaw_tau_s"] = f"yaw-rate fit, RMS {fit.yaw.rms:.3f} rad/s"
    if fit.turned_at_standstill is True:
        out["turn_radius_min"] = "0: it turned on the spot"
    elif fit.turned_at_standstill is False:
        out["turn_radius_min"] += f"; it did not turn at standstill (|yaw rate| {fit.standstill_yaw_rate:.3f} rad/s)"
    for k in fit.switched_off():
        out[k] = f"0: off (never seen binding; the most the log showed: {fit.limits[k].value:.4g} {KEY_UNITS[k]})"
    gains = ", ".join(f"{lv.gain:.2f} at {lv.v_mean:.2f} m/s" for lv in fit.turn_levels if lv.v_cmd != 0)
    out["yaw_gain_speed"] = (
        f"the yaw rate reached is v / it times the command below it (gains {gains})"
        if fit.yaw_gain_speed > 0
        else "0: the yaw rate follows the command at every speed"
    )
    out["course_tau_s"] = (
        "the direction of motion trails the heading (steady turns: atan(v_lat outward / v) / w)"
        if fit.course_tau_s > 0
        else "0: it moves along its heading"
        if math.isfinite(fit.lateral_speed)
        else "0: not measured (no speed across the heading in the log)"
    )
    out["reverse_speed_max"] = (
        f"the fastest reverse command it followed (reverse v / v_cmd {fit.reverse_ratio:.2f})"
        if fit.reverse_followed() > 0
        else "0: it did not back up as commanded (or was not asked to)"
    )
    return out


def vehicle_toml(fit: Any, source: str) -> str:
    """The ``[vehicle]`` section: every key the log could tell, with how it was found as a
    comment; the keys it could not tell are left out (and listed)."""
    section = fit.vehicle_section()
    notes = _notes(fit)
    lines = ["[vehicle]", f"# fitted by companion identify from {source}"]
    missing = []
    for k, v in section.items():
        if v is None:
            missing.append(k)
            continue
        lines.append(f"{k} = {v:.4g}  # {KEY_UNITS[k]}, {notes.get(k, '')}".rstrip(", "))
    if missing:
        lines.append(f"# not measured in this log: {', '.join(missing)}")
    gains = [f"{lv.gain:.2f} at {lv.v_cmd:g} m/s" for lv in fit.turn_levels if lv.v_cmd != 0]
    if gains and any(abs(lv.gain - 1.0) > 1.0 - 0.9 for lv in fit.turn_levels if lv.v_cmd != 0):
        lines.append(f"# the steady yaw rate falls short of the command (reached / commanded): {', '.join(gains)}")
    return "\n".join(lines) + "\n"


def report(fit: Any, log: dict[str, Any]) -> str:
    """The human-readable summary."""
    meta = log["metadata"]
    kind = meta.get("kind", "?")
    prof = meta.get("profile") or "?"
    head = (
        f"companion identify: {log['path']} (vehicle {log['vehicle']}, {kind}, {prof}); "
        f"{fit.duration_s:.1f} s fitted on a {fit.dt * 1000:.0f} ms grid; odometry from {log['odometry']}"
    )
    lim = fit.limits
    rows = [
        ("speed delay", _fmt(fit.speed.delay_s, "s", 2), "pure delay, setpoint stamp -> response"),
        ("speed time constant", _fmt(fit.speed.tau_s, "s"), "first-order lag after the delay"),
        (
            "speed fit",
            _fmt(fit.speed.rms, "m/s"),
            f"RMS of the model's prediction; fit {fit.speed.fit_percent:.0f} %; "
            f"ideal unicycle {fit.speed.rms_ideal:.3f} m/s ({fit.speed.samples} samples)",
        ),
        ("yaw-rate delay", _fmt(fit.yaw.delay_s, "s", 2), "pure delay, setpoint stamp -> response"),
        ("yaw-rate time constant", _fmt(fit.yaw.tau_s, "s"), "first-order lag after the delay"),
        (
            "yaw-rate fit",
            _fmt(fit.yaw.rms, "rad/s"),
            f"RMS of the model's prediction; fit {fit.yaw.fit_percent:.0f} %; "
            f"ideal unicycle {fit.yaw.rms_ideal:.3f} rad/s ({fit.yaw.samples} samples)",
        ),
    ]
    for key, label, unit in (
        ("v_max", "speed limit", "m/s"),
        ("accel_max", "acceleration limit", "m/s^2"),
        ("decel_max", "deceleration limit", "m/s^2"),
        ("yaw_rate_max", "yaw-rate limit", "rad/s"),
        ("turn_radius_min", "minimum turn radius", "m"),
        ("lateral_accel_max", "lateral-acceleration limit", "m/s^2"),
        ("rest_speed", "speed read at rest", "m/s"),
    ):
        tag = "binding" if lim[key].binding else f"not seen binding ({_MAY[key]})" if key in _MAY else ""
        if key == "rest_speed":
            tag = f"{fit.rest_samples} samples"
        rows.append((label, _fmt(lim[key].value, unit), f"{lim[key].how}; {tag}"))
    if fit.turned_at_standstill is None:
        still = "no turn was commanded at standstill"
    elif fit.turned_at_standstill:
        still = f"yes: it turned on the spot, up to {fit.standstill_yaw_rate:.3f} rad/s"
    else:
        still = f"no: at most {fit.standstill_yaw_rate:.3f} rad/s (a car: it cannot turn on the spot)"
    rows.append(("turns at standstill", "", still))
    for lv in fit.turn_levels:
        pairs = ", ".join(f"{c:+.2f} -> {g:.2f}".replace("-0.00", "0.00") for c, g in zip(lv.commands, lv.reached))
        sat = f", saturates at {lv.saturation:.2f} rad/s" if math.isfinite(lv.saturation) else ""
        rows.append(
            (
                f"  turns at {lv.v_cmd:g} m/s",
                f"gain {lv.gain:.2f}".replace("-0.00", "0.00"),
                f"yaw rate commanded -> reached along it (rad/s): {pairs}{sat}",
            )
        )
    rows.append(
        (
            "heading lag in a turn",
            _fmt(fit.heading_lag_s, "s", 2),
            f"heading behind the integrated command after a 0 -> w step, in s of it "
            f"(the fitted model: {_fmt(fit.heading_lag_model_s, 's', 2)})",
        )
    )
    rows.append(("speed gain", _fmt(fit.speed_gain, "", 2), "median steady v / v_cmd going straight (1 = follows)"))
    if math.isfinite(fit.reverse_ratio):
        rows.append(("reverse", _fmt(fit.reverse_ratio, "", 2), "steady v / v_cmd under a negative command"))
    rows.append(("yaw rate read at rest", _fmt(fit.rest_yaw_rate, "rad/s", 4), "p95 of |w| at rest, not turning"))
    rows.append(
        (
            "speed across the heading",
            _fmt(fit.lateral_speed, "m/s"),
            f"p95 of |v_lat| (the unicycle's 0); at rest {_fmt(fit.rest_lateral_speed, 'm/s')}",
        )
    )
    rows.append(
        ("accelerations seen", f"{_fmt(fit.accel_seen, '', 2)} / {_fmt(fit.decel_seen, '', 2)}", "m/s^2, up / down")
    )
    width = max(len(r[0]) for r in rows)
    vwidth = max(len(r[1]) for r in rows)
    lines = [head, ""]
    lines += [f"  {a:<{width}}  {b:>{vwidth}}  {c}" for a, b, c in rows]
    params = meta.get("params") or {}
    if params:
        lines.append("")
        lines.append("autopilot parameters read by the response test:")
        items = [f"{k}={v:g}" for k, v in params.items()]
        for i in range(0, len(items), 6):
            lines.append("  " + "  ".join(items[i : i + 6]))
        if meta.get("params_missing"):
            lines.append(f"  (no answer for: {', '.join(meta['params_missing'])})")
    if log.get("undecodable"):
        lines.append(f"({log['undecodable']} messages could not be decoded and were skipped)")
    if fit.dropped:
        lines.append(f"({fit.dropped} samples were not finite or repeated a time and were left out)")
    return "\n".join(lines)


def fit_json(fit: Any, log: dict[str, Any]) -> dict[str, Any]:
    def clean(x: Any) -> Any:
        if isinstance(x, float):
            return x if math.isfinite(x) else None
        if isinstance(x, dict):
            return {k: clean(v) for k, v in x.items()}
        if isinstance(x, (list, tuple)):
            return [clean(v) for v in x]
        return x

    return clean(
        {
            "log": log["path"],
            "vehicle": log["vehicle"],
            "odometry": log["odometry"],
            "metadata": {k: v for k, v in log["metadata"].items() if k in ("kind", "profile", "params", "altitude_m")},
            "vehicle_section": fit.vehicle_section(),
            "speed": asdict(fit.speed),
            "yaw": asdict(fit.yaw),
            "limits": {k: asdict(v) for k, v in fit.limits.items()},
            "turned_at_standstill": fit.turned_at_standstill,
            "standstill_yaw_rate": fit.standstill_yaw_rate,
            "speed_gain": fit.speed_gain,
            "reverse_ratio": fit.reverse_ratio,
            "rest_yaw_rate": fit.rest_yaw_rate,
            "heading_lag_s": fit.heading_lag_s,
            "heading_lag_model_s": fit.heading_lag_model_s,
            "lateral_speed": fit.lateral_speed,
            "rest_lateral_speed": fit.rest_lateral_speed,
            "accel_seen": fit.accel_seen,
            "decel_seen": fit.decel_seen,
            "duration_s": fit.duration_s,
            "windows": [asdict(w) for w in fit.windows],
            "turn_levels": [asdict(lv) for lv in fit.turn_levels],
        }
    )


def plot(fit: Any, log: dict[str, Any], out: str | Path) -> None:
    """Speed and yaw rate against time (command, measured, model), and the steady turns' |yaw rate|
    against speed with the model's bound."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from companion.core.identify import model_yaw_bound, yaw_gain

    s = fit.series
    t = s["t"] - s["t"][0]
    fig = plt.figure(figsize=(13, 9))
    gs = fig.add_gridspec(2, 3)
    ax_v = fig.add_subplot(gs[0, :2])
    ax_w = fig.add_subplot(gs[1, :2], sharex=ax_v)
    ax_t = fig.add_subplot(gs[:, 2])
    for ax, u, y, m, unit, axis in (
        (ax_v, s["u_v"], s["y_v"], s["model_v"], "m/s", fit.speed),
        (ax_w, s["u_w"], s["y_w"], s["model_w"], "rad/s", fit.yaw),
    ):
        ax.plot(t, u, color="0.5", lw=1.0, drawstyle="steps-post", label="command")
        ax.plot(t, y, color="tab:blue", lw=1.0, label="measured")
        ax.plot(t, m, color="tab:orange", lw=1.0, ls="--", label="model")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        ax.set_title(
            f"delay {axis.delay_s:.2f} s, tau {axis.tau_s:.2f} s, RMS {axis.rms:.3f} {unit} "
            f"(ideal unicycle {axis.rms_ideal:.3f})",
            fontsize=9,
        )
    ax_w.set_xlabel("s since the first setpoint")
    ax_v.set_title("speed: " + ax_v.get_title(), fontsize=9)
    ax_w.set_title("yaw rate: " + ax_w.get_title(), fontsize=9)
    turning = [w for w in fit.windows if w.turning]
    if turning:
        vs = np.array([abs(w.v_mean) for w in turning])
        ws = np.array([abs(w.w_mean) for w in turning])
        cs = np.array([abs(w.w_cmd) for w in turning])
        ax_t.scatter(vs, cs, marker="_", s=200, color="0.5", label="commanded |w|")
        ax_t.scatter(vs, ws, color="tab:blue", s=20, label="steady |w| reached")
        grid_v = np.linspace(0, max(1.0, vs.max() * 1.2), 200)
        bound = model_yaw_bound(fit.limits, grid_v)
        gain = yaw_gain(fit.turn_levels, grid_v)
        top = 1.2 * max(cs.max(), ws.max())
        ax_t.plot(grid_v, np.minimum(bound, top), color="tab:orange", lw=0.8, ls=":", label="model bound (binding)")
        for c in sorted(set(np.round(cs, 3))):
            ax_t.plot(grid_v, np.minimum(gain * c, bound), color="tab:orange", lw=1.2)
        ax_t.plot([], [], color="tab:orange", lw=1.2, label="model steady |w| per command")
        ax_t.set_ylim(0.0, top)
        ax_t.set_xlabel("|v| m/s")
        ax_t.set_ylabel("|yaw rate| rad/s")
        ax_t.legend(fontsize=8)
        ax_t.grid(alpha=0.3)
    ax_t.set_title("steady turns", fontsize=9)
    meta = log["metadata"]
    fig.suptitle(f"{Path(log['path']).name}: {meta.get('profile') or meta.get('kind') or ''}", fontsize=10)
    fig.tight_layout()
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)


# --- flying ----------------------------------------------------------------------------------


def fly_response_test(
    url: str,
    log_dir: str | Path,
    name: str = "v1",
    *,
    sysid: int = 1,
    altitude_m: float = 3.0,
    reverse: float | None = None,
    odometry_hz: float = 50.0,
    extra_params: tuple[str, ...] = (),
    max_wall_s: float | None = None,
    recording_meta: dict[str, Any] | None = None,
    console: Any = print,
) -> tuple[Path, Any]:
    """Fly the response test (sim/response_test.py, :func:`default_sequence`) on the vehicle at
    ``url`` and record it in ``log_dir``; returns the recording's path and the driver
    (``outcome``, ``setpoints``, ``params``). ``recording_meta`` is added to the recording's
    metadata. Raises UsageError when nothing was flown."""
    from companion.cli import UsageError
    from companion.mavlink.link import LinkConfig
    from companion.mavlink.transport import Transport
    from companion.telemetry.recorder import Recorder, log_path
    from sim.response_test import ResponseTestConfig, default_sequence, run_response_test

    config = ResponseTestConfig(
        link=LinkConfig(target_system=sysid),
        sequence=default_sequence(reverse=reverse),
        odometry_hz=odometry_hz,
        altitude_m=altitude_m,
        extra_params=tuple(extra_params),
        vehicle=name,
    )
    path = log_path(log_dir, name, prefix="response")
    holder: dict[str, Any] = {}

    def open_recorder(meta: dict[str, Any]) -> Any:
        holder["rec"] = Recorder(path, name, {**meta, "connect": url, **(recording_meta or {})}).open()
        return holder["rec"]

    transport = Transport(url)
    try:
        rt = run_response_test(transport, config, open_recorder, console=console, max_wall_s=max_wall_s)
    finally:
        transport.close()
        rec = holder.get("rec")
        if rec is not None:
            rec.close(end={"closed_by": "service"})
    if console is not None:
        console(f"companion identify --fly: {rt.outcome}; {rt.setpoints} setpoints, {rt.poses} poses -> {path}")
    if "rec" not in holder or rt.setpoints == 0:
        raise UsageError(f"the response test did not fly ({rt.outcome})")
    return path, rt


def fly(args: argparse.Namespace) -> Path:
    """Fly the response test on ``args.fly`` and return the recording's path."""
    path, _ = fly_response_test(
        args.fly,
        args.log_dir,
        args.name,
        sysid=args.sysid,
        altitude_m=args.altitude,
        reverse=args.reverse,
        odometry_hz=args.odometry_hz,
        extra_params=tuple(args.param),
        max_wall_s=args.max_wall,
        recording_meta={"argv": sys.argv},
    )
    return path


def run(args: argparse.Namespace) -> int:
    from companion.cli import UsageError
    from companion.core.identify import IdentifyError, identify

    if args.fly is not None and args.log is not None:
        raise UsageError("give a LOG to fit or --fly URL, not both")
    if args.fly is None and args.log is None:
        raise UsageError("give a LOG.mcap to fit, or --fly URL to fly the response test first")
    if not (math.isfinite(args.dt) and 0 < args.dt <= 0.5):
        raise UsageError(f"--dt must be in (0, 0.5] s, got {args.dt}")
    if args.reverse is not None and not args.reverse < 0:
        raise UsageError(f"--reverse must be a negative speed, got {args.reverse}")
    path = fly(args) if args.fly is not None else Path(args.log)
    log = read_log(path, args.vehicle)
    t_cmd, v_cmd, w_cmd = log["t_cmd"], log["v_cmd"], log["w_cmd"]
    if args.start is not None or args.end is not None:
        t0 = t_cmd.min()
        lo = t0 + (args.start or 0.0)
        hi = t0 + (args.end if args.end is not None else math.inf)
        keep = (t_cmd >= lo) & (t_cmd <= hi)
        t_cmd, v_cmd, w_cmd = t_cmd[keep], v_cmd[keep], w_cmd[keep]
    try:
        fit = identify(
            t_cmd,
            v_cmd,
            w_cmd,
            log["t_odo"],
            log["v_odo"],
            log["w_odo"],
            dt=args.dt,
            max_delay_s=args.max_delay,
            v_lat_odo=log["lat_odo"],
        )
    except IdentifyError as exc:
        raise UsageError(f"{path}: {exc}") from None
    print(report(fit, log))
    toml = vehicle_toml(fit, Path(path).name)
    print()
    print(toml, end="")
    if args.toml:
        Path(args.toml).parent.mkdir(parents=True, exist_ok=True)
        Path(args.toml).write_text(toml, encoding="utf-8")
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(fit_json(fit, log), indent=1), encoding="utf-8")
    if args.plot:
        plot(fit, log, args.plot)
    return 0
