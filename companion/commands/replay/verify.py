"""``replay --verify``: re-run the recorded controller on the recorded inputs and check that every
recorded setpoint comes out bit-identical, and the recorded estimate and plan messages
byte-identical (see :func:`verify` for the pairing and reset rules)."""

from __future__ import annotations

import json
import math
import time
from collections.abc import Mapping
from dataclasses import replace
from pathlib import Path
from typing import Any

from companion.commands.replay.recording import count_messages, file_state, progress_bar, run_metadata
from companion.telemetry import logreader
from protocols import topics as T
from protocols.errors import FieldError

#: Inputs that ``--verify`` needs from the recording (``fence``: the geofence the planner held to,
#: applied where it was recorded, between the steps it came between).
VERIFY_TOPICS = ("sensor", "pose", "estimate", "plan", "setpoint", "fence")


def _recorded_run(path: Path, vehicle: str | None) -> tuple[dict[str, Any], str]:
    """(decoded "run" metadata, vehicle). Raises FieldError when the log cannot be re-run."""
    rec = logreader.Recovered(str(path))
    # Metadata sits right after the header; stop reading at the first message.
    for _ in logreader.iter_messages(path, (), rec):
        break
    if rec.error and "magic" in rec.error:
        raise FieldError(str(path), rec.error)
    meta = run_metadata(rec.metadata)
    if not meta:
        raise FieldError(f"{path}: metadata", 'no "run" record (not a companion recording, or cut off before it)')
    for key in ("config", "seed"):
        if key not in meta:
            raise FieldError(f"{path}: metadata.run.{key}", "missing; needed to re-run the controller")
    return meta, vehicle or str(meta.get("vehicle") or "v1")


def controller_from_metadata(meta: Mapping[str, Any]):
    """(controller, params, notes): the recorded controller, rebuilt from the recorded
    configuration, seed and controller name with ``closed_loop.make_controller``."""
    from companion.commands.closed_loop import make_controller
    from companion.core import config as config_mod

    cfg = meta["config"]
    if not isinstance(cfg, Mapping):
        raise FieldError("metadata.run.config", "must be a JSON object (Params.to_dict())")
    # a field the recording lacks did not exist when it was made, and every departure from the
    # paper came in as a new field: such a run flew the paper's value, not today's default; a
    # field that was removed since is dropped if it held its inert value (config.RETIRED)
    params = config_mod.from_dict(config_mod.without_retired(cfg), config_mod.Params.paper_literal())
    notes: list[str] = []
    # closed_loop.run_episode flies the obstacle's travel direction whatever the parameters say
    # (replace(params, direction=spec.direction)), and the session log records the parameters
    # before that: follow the obstacle, as the run did.
    obstacle = meta.get("obstacle")
    if (
        isinstance(obstacle, Mapping)
        and obstacle.get("direction") in ("ccw", "cw")
        and obstacle["direction"] != params.direction
    ):
        notes.append(
            f"direction {params.direction} in the config, {obstacle['direction']} from the obstacle: using "
            "the obstacle's (as run_episode does)"
        )
        params = replace(params, direction=obstacle["direction"])
    seed = meta["seed"]
    if isinstance(seed, bool) or not isinstance(seed, int):
        raise FieldError("metadata.run.seed", f"must be an integer, got {seed!r}")
    name = str(meta.get("controller") or "pf")
    try:
        ctrl = make_controller(name, params, seed)
    except ImportError as exc:
        raise FieldError("metadata.run.controller", f"controller {name!r} is not available here: {exc}") from None
    return ctrl, params, notes


def _measurement(msg: Mapping[str, Any]):
    from companion.core.types import Measurement

    d = msg.get("d")
    return Measurement(float(msg["t"]), math.nan if d is None else float(d), int(msg["side"]), bool(msg["valid"]))


def _pose(msg: Mapping[str, Any]):
    from companion.core.types import Pose

    return Pose(float(msg["t"]), float(msg["x"]), float(msg["y"]), float(msg["theta"]), float(msg["v"]))


def verify(
    path: str | Path,
    *,
    vehicle: str | None = None,
    keep_going: bool = False,
    limit: int | None = None,
    progress: bool = False,
) -> dict[str, Any]:
    """Re-run the recorded controller on the recorded inputs; compare its outputs exactly.

    Inputs: the vehicle's ``sensor`` and ``pose`` messages, paired with each ``setpoint`` by
    ``t_ns`` (the latest sensor and pose recorded at the setpoint's ``t_ns``; each control step
    records sensor, pose, ..., estimate, plan, setpoint in that order). The controller is
    rebuilt from the "run" metadata (config, seed, controller name) and reset before every
    recorded setpoint whose ``step`` is 1, except the first (a reset in the run, e.g. after a
    link loss, re-seeds it).

    Compared per step: the setpoint's ``v`` and ``yaw_rate`` with ``==``, and, where the step's
    ``estimate`` and ``plan`` were recorded, their bytes against the same builder's bytes
    (``telemetry.messages_from_step`` + ``topics.encode``; JSON floats round-trip exactly). A
    changed reading moves the filter at once but often not the setpoint (saturated speed ramp
    or turn rate), so the estimate pins a divergence to the step that caused it.

    Returns ``{"verified", "setpoints" (steps compared), "first_divergence" (None or {index, t,
    t_ns, topics (which outputs differ), fields, recorded, reproduced, input, reason}),
    "first_setpoint_divergence" (index), "mismatches", "compared" (per topic), "complete",
    "error", "resets", "unpaired", "setpoints_per_s", "wall_s", ...}``. Without ``keep_going``
    it stops at the first divergence. ``verified`` needs at least one step compared.
    """
    from companion.telemetry.messages import messages_from_step

    path = Path(path)
    meta, vehicle = _recorded_run(path, vehicle)
    ctrl, params, notes = controller_from_metadata(meta)
    total = None
    if progress:
        total = count_messages(path, ["setpoint"], vehicle)
        if limit is not None:
            total = min(total, limit)
    bar = progress_bar(total, progress, "verify", "setpoint")
    rec = logreader.Recovered(str(path))
    # latest recorded message of each kind per t_ns, until its step's setpoint arrives
    pending: dict[str, dict[int, Any]] = {t: {} for t in ("sensor", "pose", "estimate", "plan")}
    n = 0
    mismatches = 0
    resets = 0
    unpaired = 0
    compared = {"setpoint": 0, "estimate": 0, "plan": 0}
    first: dict[str, Any] | None = None
    first_sp: int | None = None
    fences = 0
    wall0 = time.perf_counter()
    try:
        for m in logreader.iter_messages(path, VERIFY_TOPICS, rec):
            if m.vehicle != vehicle:
                continue
            if m.topic == "fence":
                from companion.telemetry.messages import fence_from_message

                zones, margin = fence_from_message(T.decode(m.data))
                set_fence = getattr(ctrl, "set_fence", None)
                if set_fence is not None:
                    set_fence(zones, margin)
                fences += 1
                continue
            if m.topic != "setpoint":
                pending[m.topic][int(T.decode(m.data)["t_ns"])] = m
                continue
            if limit is not None and n >= limit:
                break
            sp = m.decode()
            t_ns = int(sp["t_ns"])
            got = {t: d.pop(t_ns, None) for t, d in pending.items()}
            for d in pending.values():  # inputs of steps whose setpoint was not recorded
                for k in [k for k in d if k < t_ns]:
                    del d[k]
            s_m, p_m = got["sensor"], got["pose"]
            s_msg = s_m.decode() if s_m is not None else None
            p_msg = p_m.decode() if p_m is not None else None
            div = None
            if s_msg is None or p_msg is None:
                unpaired += 1
                div = {
                    "reason": "no sensor and pose recorded at this setpoint's t_ns",
                    "topics": ["setpoint"],
                    "fields": {},
                    "recorded": _sp_view(sp),
                    "reproduced": None,
                }
            else:
                if sp.get("step") == 1 and n > 0:
                    ctrl.reset()
                    resets += 1
                meas, pose = _measurement(s_msg), _pose(p_msg)
                planner = getattr(ctrl, "planner", None)
                if planner is not None:
                    # a live run's planner shrank its disks by the measured delay: plan with the same
                    planner.latency_s = float(got["plan"].decode().get("latency_s", 0.0)) if got["plan"] else 0.0
                res = ctrl.step(meas, pose)
                mine = {
                    "v": res.setpoint.v,
                    "yaw_rate": res.setpoint.yaw_rate,
                    "status": res.status,
                    "step": (res.extra or {}).get("step"),
                }
                diff_topics: list[str] = []
                fields: dict[str, list[str]] = {}
                compared["setpoint"] += 1
                if not (res.setpoint.v == sp["v"] and res.setpoint.yaw_rate == sp["yaw_rate"]):
                    diff_topics.append("setpoint")
                    fields["setpoint"] = [k for k in ("v", "yaw_rate") if mine[k] != sp[k]]
                    if first_sp is None:
                        first_sp = n
                if got["estimate"] is not None or got["plan"] is not None:
                    # only estimate and plan are compared: the visual topics are not built
                    built = dict(messages_from_step(vehicle, t_ns, meas, pose, res, visual=False))
                    for topic in ("estimate", "plan"):
                        recorded = got[topic]
                        if recorded is None:
                            continue
                        compared[topic] += 1
                        produced = T.encode(topic, built[topic]) if topic in built else None
                        if produced != recorded.data:
                            diff_topics.append(topic)
                            want = recorded.decode()
                            have = built.get(topic) or {}
                            fields[topic] = sorted(k for k in set(want) | set(have) if want.get(k) != have.get(k))
                if diff_topics:
                    div = {
                        "reason": f"{', '.join(diff_topics)} differ{'s' if len(diff_topics) == 1 else ''}",
                        "topics": diff_topics,
                        "fields": fields,
                        "recorded": _sp_view(sp),
                        "reproduced": mine,
                    }
            if div is not None:
                mismatches += 1
                if first is None:
                    first = {
                        "index": n,
                        "t_ns": t_ns,
                        "t": float(s_msg["t"]) if s_msg else t_ns / 1e9,
                        **div,
                        "input": {
                            "sensor": s_msg,
                            "pose": p_msg,
                            "sensor_sequence": s_m.sequence if s_m is not None else None,
                        },
                    }
            n += 1
            if bar is not None:
                bar.update(1)
            if first is not None and not keep_going:
                break
    finally:
        if bar is not None:
            bar.close()
    wall = time.perf_counter() - wall0
    if rec.error and "magic" in rec.error:
        raise FieldError(str(path), rec.error)
    complete, error = file_state(path) if (first is not None or limit is not None) else (rec.complete, rec.error)
    return {
        "verified": first is None and n > 0,
        "setpoints": n,
        "first_divergence": first,
        "first_setpoint_divergence": first_sp,
        "mismatches": mismatches if (keep_going or first is None) else None,
        "compared": compared,
        "resets": resets,
        "fences": fences,
        "unpaired": unpaired,
        "complete": complete,
        "error": error,
        "path": str(path),
        "vehicle": vehicle,
        "controller": str(meta.get("controller") or "pf"),
        "seed": meta["seed"],
        "particles": params.estimator.n_particles,
        "notes": notes,
        "wall_s": wall,
        "setpoints_per_s": n / wall if wall > 0 else None,
    }


def _sp_view(sp: Mapping[str, Any]) -> dict[str, Any]:
    return {"v": sp.get("v"), "yaw_rate": sp.get("yaw_rate"), "status": sp.get("status"), "step": sp.get("step")}


def format_verify(r: Mapping[str, Any]) -> str:
    lines = []
    for note in r["notes"]:
        lines.append(f"note: {note}")
    if not r["complete"]:
        lines.append(f"file is unfinished ({r['error']}): verifying the {r['setpoints']} setpoints it holds")
    head = (
        f"{r['controller']} seed {r['seed']} particles {r['particles']}, {r['setpoints']} setpoints in "
        f"{r['wall_s']:.1f} s"
    )
    if r["setpoints_per_s"]:
        head += f" ({r['setpoints_per_s']:.1f}/s)"
    if r["resets"]:
        head += f", {r['resets']} controller resets"
    d = r["first_divergence"]
    if r["verified"]:
        c = r["compared"]
        lines.append(
            f"verified: all {r['setpoints']} setpoints bit-identical, and {c['estimate']} estimates and "
            f"{c['plan']} plans byte-identical ({head})"
        )
    elif d is None:
        lines.append(f"NOT verified: nothing to compare ({head})")
    else:
        lines.append(
            f"DIVERGED at setpoint {d['index']} (t = {d['t']:.3f} s, t_ns {d['t_ns']}): {d['reason']} ({head})"
        )
        for topic, names in d.get("fields", {}).items():
            lines.append(f"  {topic} fields that differ: {', '.join(names) or '(presence)'}")
        rec, rep = d["recorded"], d["reproduced"]
        lines.append(
            f"  recorded   v {rec['v']!r}  yaw_rate {rec['yaw_rate']!r}  status {rec['status']}  step {rec['step']}"
        )
        if rep is not None:
            lines.append(
                f"  reproduced v {rep['v']!r}  yaw_rate {rep['yaw_rate']!r}  status {rep['status']}  step {rep['step']}"
            )
        lines.append(f"  input sensor {json.dumps(d['input'].get('sensor'))}")
        lines.append(f"  input pose   {json.dumps(d['input'].get('pose'))}")
        if r["mismatches"] is not None:
            lines.append(
                f"  {r['mismatches']} of {r['setpoints']} steps differ; first setpoint divergence at "
                f"{r['first_setpoint_divergence']}"
            )
    return "\n".join(lines)
