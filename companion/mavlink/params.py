"""What the autopilot says about the vehicle: its parameters, read over MAVLink's parameter protocol,
sans-IO (companion/DESIGN.md §6).

The service asks for the parameters that bound how the vehicle can move (:data:`WANTED`, per
autopilot and vehicle kind) by name with PARAM_REQUEST_READ (param_index -1) and collects the
PARAM_VALUE answers. A request without an answer is repeated after ``timeout_s``, up to ``retries``
times; a parameter still unanswered then is taken as absent (ArduPilot and PX4 do not answer a name
they do not have). The read never blocks the control loop: the frames go out with the loop's
other traffic, and the plan does not wait for it.

What it gives (:class:`VehicleFacts`): the limits in SI units, each with where it came from,
``autopilot NAME`` (read), ``config`` (an explicit ``[vehicle]`` value, which always wins) or
``assumed`` (neither: the built-in default, said as such). A parameter that reads 0 where the
autopilot means "no limit" (ArduRover ATC_ACCEL_MAX, ArduCopter ATC_RATE_Y_MAX) leaves the limit
unset rather than 0.

Values: ArduPilot sends every type cast to the float (MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST);
PX4 sends integer types byte-wise in the float's four bytes (..._ENCODE_BYTEWISE). Nothing here reads
a clock or a socket.
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass, field
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

C = mavlink2
G = 9.80665

# skid steering on ArduPilot: an output mapped to ThrottleLeft (73) or ThrottleRight (74)
SKID_FUNCTIONS = (73, 74)
SERVO_OUTPUTS = 8  # SERVO1..SERVO8_FUNCTION are read for them

# (fact, parameter, scale to SI; 0 reads as "no limit" where `zero_unlimited`)
_ARDUROVER: tuple[tuple[str, str, float, bool], ...] = (
    ("cruise_speed_mps", "CRUISE_SPEED", 1.0, False),
    ("speed_max_mps", "WP_SPEED", 1.0, True),  # 0: CRUISE_SPEED is used (ArduRover's rule)
    ("turn_radius_m", "TURN_RADIUS", 1.0, True),
    ("lat_accel_max_mps2", "ATC_TURN_MAX_G", G, True),
    ("accel_max_mps2", "ATC_ACCEL_MAX", 1.0, True),
    ("decel_max_mps2", "ATC_DECEL_MAX", 1.0, True),  # 0: ATC_ACCEL_MAX is used (ArduRover's rule)
    ("yaw_rate_max_rps", "ATC_STR_RAT_MAX", math.pi / 180.0, True),
    ("yaw_accel_max_rps2", "ATC_STR_ACC_MAX", math.pi / 180.0, True),
    ("stop_speed_mps", "ATC_STOP_SPEED", 1.0, False),
)
_ARDUCOPTER: tuple[tuple[str, str, float, bool], ...] = (
    ("speed_max_mps", "WPNAV_SPEED", 0.01, False),  # cm/s
    ("accel_max_mps2", "WPNAV_ACCEL", 0.01, True),  # cm/s/s, also the deceleration
    ("yaw_rate_max_rps", "ATC_RATE_Y_MAX", math.pi / 180.0, True),
    ("yaw_accel_max_rps2", "ATC_ACCEL_Y_MAX", math.pi / 18000.0, True),  # centidegrees/s/s
)
_PX4_ROVER: tuple[tuple[str, str, float, bool], ...] = (
    ("speed_max_mps", "RO_SPEED_LIM", 1.0, True),
    ("yaw_rate_max_rps", "RO_YAW_RATE_LIM", math.pi / 180.0, True),
    ("accel_max_mps2", "RO_ACCEL_LIM", 1.0, True),
    ("decel_max_mps2", "RO_DECEL_LIM", 1.0, True),
    ("wheel_base_m", "RA_WHEEL_BASE", 1.0, True),  # Ackermann: with RA_MAX_STR_ANG, the turn radius
    ("steer_angle_max_rad", "RA_MAX_STR_ANG", 1.0, True),
)
_PX4_COPTER: tuple[tuple[str, str, float, bool], ...] = (
    ("speed_max_mps", "MPC_XY_VEL_MAX", 1.0, False),
    ("accel_max_mps2", "MPC_ACC_HOR", 1.0, True),
    ("yaw_rate_max_rps", "MPC_YAWRAUTO_MAX", math.pi / 180.0, True),
)

# the limits the service reports (and the vehicle model takes), with their units
FACTS = (
    ("speed_max_mps", "m/s"),
    ("cruise_speed_mps", "m/s"),
    ("accel_max_mps2", "m/s/s"),
    ("decel_max_mps2", "m/s/s"),
    ("yaw_rate_max_rps", "rad/s"),
    ("yaw_accel_max_rps2", "rad/s/s"),
    ("turn_radius_m", "m"),
    ("lat_accel_max_mps2", "m/s/s"),
    ("stop_speed_mps", "m/s"),
    ("skid_steer", ""),
)


def wanted(autopilot: str, multicopter: bool) -> tuple[tuple[str, str, float, bool], ...]:
    """The parameters read for an autopilot ("ardupilot" | "px4") and vehicle kind."""
    if autopilot == "px4":
        return _PX4_COPTER if multicopter else _PX4_ROVER
    table = _ARDUCOPTER if multicopter else _ARDUROVER
    if multicopter:
        return table
    servos = tuple((f"servo{i}_function", f"SERVO{i}_FUNCTION", 1.0, False) for i in range(1, SERVO_OUTPUTS + 1))
    return table + servos


def decode_value(value: float, param_type: int, bytewise: bool) -> float:
    """A PARAM_VALUE's value as a number: byte-wise integers (PX4) are reinterpreted."""
    if not bytewise or param_type in (C.MAV_PARAM_TYPE_REAL32, C.MAV_PARAM_TYPE_REAL64):
        return float(value)
    raw = struct.pack("<f", float(value))
    fmt = {
        C.MAV_PARAM_TYPE_UINT8: "<B3x",
        C.MAV_PARAM_TYPE_INT8: "<b3x",
        C.MAV_PARAM_TYPE_UINT16: "<H2x",
        C.MAV_PARAM_TYPE_INT16: "<h2x",
        C.MAV_PARAM_TYPE_UINT32: "<I",
        C.MAV_PARAM_TYPE_INT32: "<i",
    }.get(int(param_type))
    return float(struct.unpack(fmt, raw)[0]) if fmt else float(value)


def param_name(msg: Any) -> str:
    pid = msg.param_id
    if isinstance(pid, bytes):
        pid = pid.decode("ascii", "replace")
    return str(pid).rstrip("\x00")


@dataclass
class VehicleFacts:
    """The vehicle's limits (SI) and where each came from."""

    values: dict[str, float | bool] = field(default_factory=dict)
    source: dict[str, str] = field(default_factory=dict)  # fact -> "autopilot NAME" | "config" | "assumed"
    params: dict[str, float] = field(default_factory=dict)  # every parameter read, as the autopilot has it
    absent: list[str] = field(default_factory=list)  # asked for, never answered

    def get(self, fact: str, default: Any = None) -> Any:
        return self.values.get(fact, default)

    def describe(self) -> str:
        """One line: what was found, what was assumed."""
        found: list[str] = []
        assumed: list[str] = []
        for fact, unit in FACTS:
            if fact not in self.values:
                continue
            v = self.values[fact]
            txt = f"{fact} {v}" if isinstance(v, bool) else f"{fact} {v:.3g}{(' ' + unit) if unit else ''}"
            src = self.source.get(fact, "assumed")
            (assumed if src == "assumed" else found).append(f"{txt} ({src})")
        parts = []
        if found:
            parts.append("found " + ", ".join(found))
        if assumed:
            parts.append("assumed " + ", ".join(assumed))
        if self.absent:
            parts.append("no answer for " + " ".join(self.absent))
        return "; ".join(parts) if parts else "nothing read"

    def as_dict(self) -> dict:
        return {
            "values": dict(self.values),
            "source": dict(self.source),
            "params": dict(self.params),
            "absent": list(self.absent),
        }


def derive(
    autopilot: str,
    multicopter: bool,
    params: dict[str, float],
    config: dict[str, float | bool] | None = None,
    assumed: dict[str, float | bool] | None = None,
) -> VehicleFacts:
    """The limits from the parameters read (``params``: name -> value), an explicit ``config``
    (always wins) and the ``assumed`` defaults (only where neither says)."""
    facts = VehicleFacts(params=dict(params))
    for fact, name, scale, zero_unlimited in wanted(autopilot, multicopter):
        if name not in params or fact.startswith("servo"):
            continue
        v = float(params[name])
        if not math.isfinite(v) or (zero_unlimited and v == 0.0) or v < 0.0:
            continue
        facts.values[fact] = v * scale
        facts.source[fact] = f"autopilot {name}"
    vals, src = facts.values, facts.source
    if autopilot == "ardupilot" and not multicopter:
        if "speed_max_mps" not in vals and "cruise_speed_mps" in vals:  # WP_SPEED 0: CRUISE_SPEED
            vals["speed_max_mps"], src["speed_max_mps"] = vals["cruise_speed_mps"], "autopilot CRUISE_SPEED"
        if "decel_max_mps2" not in vals and "accel_max_mps2" in vals:  # ATC_DECEL_MAX 0: ATC_ACCEL_MAX
            vals["decel_max_mps2"], src["decel_max_mps2"] = vals["accel_max_mps2"], "autopilot ATC_ACCEL_MAX"
        funcs = [params.get(f"SERVO{i}_FUNCTION") for i in range(1, SERVO_OUTPUTS + 1)]
        if any(f is not None for f in funcs):
            vals["skid_steer"] = any(f is not None and int(f) in SKID_FUNCTIONS for f in funcs)
            src["skid_steer"] = "autopilot SERVOn_FUNCTION"
            if vals["skid_steer"]:  # a skid-steered rover turns on the spot: TURN_RADIUS is its pivot rule
                vals.pop("turn_radius_m", None)
                src.pop("turn_radius_m", None)
    if multicopter:
        if "decel_max_mps2" not in vals and "accel_max_mps2" in vals:
            vals["decel_max_mps2"], src["decel_max_mps2"] = vals["accel_max_mps2"], src["accel_max_mps2"]
        vals["skid_steer"], src["skid_steer"] = False, "a multicopter turns on the spot"
    if autopilot == "px4" and not multicopter:
        wb, ang = vals.pop("wheel_base_m", None), vals.pop("steer_angle_max_rad", None)
        src.pop("wheel_base_m", None), src.pop("steer_angle_max_rad", None)
        if isinstance(wb, float) and isinstance(ang, float) and 0.0 < ang < math.pi / 2:
            vals["turn_radius_m"] = wb / math.tan(ang)
            src["turn_radius_m"] = "autopilot RA_WHEEL_BASE / tan(RA_MAX_STR_ANG)"
            vals["skid_steer"], src["skid_steer"] = False, "autopilot RA_WHEEL_BASE (Ackermann)"
    for k, v in (assumed or {}).items():
        if k not in vals:
            vals[k], src[k] = v, "assumed"
    for k, v in (config or {}).items():
        vals[k], src[k] = v, "config"
    return facts


class ParamRead:
    """Read ``names`` from the vehicle. ``packer`` has ``param_request_read(name) -> bytes``.
    :meth:`start`, then :meth:`on_message` for every PARAM_VALUE and :meth:`tick` every loop; ``done``
    once every name is answered or given up."""

    def __init__(
        self, packer: Any, names: list[str], *, bytewise: bool = False, timeout_s: float = 1.0, retries: int = 3
    ):
        self.packer = packer
        self.names = list(dict.fromkeys(names))
        self.bytewise = bool(bytewise)
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self.values: dict[str, float] = {}
        self.absent: list[str] = []
        self.tries = 0
        self.deadline = math.inf
        self.requests = 0
        self.started = False

    @property
    def done(self) -> bool:
        return self.started and len(self.values) + len(self.absent) == len(self.names)

    def _missing(self) -> list[str]:
        return [n for n in self.names if n not in self.values and n not in self.absent]

    def _ask(self, names: list[str], now: float) -> bytes:
        self.tries += 1
        self.deadline = now + self.timeout_s
        self.requests += len(names)
        return b"".join(self.packer.param_request_read(n) for n in names)

    def start(self, now: float) -> bytes:
        self.started = True
        return self._ask(self._missing(), now) if self.names else b""

    def on_message(self, msg: Any, now: float) -> bytes:
        if msg.get_type() != "PARAM_VALUE":
            return b""
        name = param_name(msg)
        if name in self.names and name not in self.values:
            v = decode_value(float(msg.param_value), int(msg.param_type), self.bytewise)
            if math.isfinite(v):
                self.values[name] = v
                if name in self.absent:
                    self.absent.remove(name)
        return b""

    def tick(self, now: float) -> bytes:
        if not self.started or self.done or now < self.deadline:
            return b""
        missing = self._missing()
        if self.tries >= self.retries:
            self.absent.extend(missing)
            self.deadline = math.inf
            return b""
        return self._ask(missing, now)


def mismatches(facts: VehicleFacts, vehicle: Any, accel: float) -> list[tuple[str, str]]:
    """Where the planner's vehicle (``vehicle``: companion.core.config.VehicleParams, its limits
    and model) and its braking ``accel`` (m/s/s) ask more than the autopilot allows: (short,
    long) for each; the short one fits a STATUSTEXT beside the "Companion: " prefix."""
    out = []
    vals = facts.values
    v_max, w_max = float(vehicle.v_max), float(vehicle.yaw_rate_max)
    vmax = vals.get("speed_max_mps")
    if isinstance(vmax, float) and v_max > vmax + 1e-9:
        out.append(
            (
                f"v_max {v_max:g} > autopilot's {vmax:.3g} m/s",
                f"the planner's v_max {v_max:g} m/s is above the autopilot's {vmax:.3g} m/s",
            )
        )
    wmax = vals.get("yaw_rate_max_rps")
    if isinstance(wmax, float) and w_max > wmax + 1e-9:
        out.append(
            (
                f"yaw rate {w_max:g} > autopilot's {wmax:.2g} rad/s",
                f"the planner's yaw rate {w_max:g} rad/s is above the autopilot's {wmax:.3g} rad/s",
            )
        )
    r = vals.get("turn_radius_m")
    r_model = float(getattr(vehicle, "turn_radius_min", 0.0))
    if isinstance(r, float) and r > 0.0 and w_max > 0.0 and r_model < r - 1e-6:
        # the planner's model turns at up to yaw_rate_max, limited only by its own turn_radius_min
        out.append(
            (
                f"turn radius {r:.2g} m: plans turn tighter",
                f"this vehicle turns no tighter than {r:.3g} m, the planner's model "
                + (f"{r_model:.3g} m" if r_model > 0 else "on the spot")
                + f" (its {w_max:g} rad/s is tighter than {r:.3g} m below {w_max * r:.2f} m/s): the vehicle turns "
                "wider than planned (give the model: [vehicle] turn_radius_min in --config)",
            )
        )
    lat = vals.get("lat_accel_max_mps2")
    lat_model = float(getattr(vehicle, "lateral_accel_max", 0.0)) or v_max * w_max
    if isinstance(lat, float) and min(lat_model, v_max * w_max) > lat + 1e-9:
        worst = min(lat_model, v_max * w_max)
        out.append(
            (
                f"turns {worst:.2f} m/s/s > autopilot's {lat:.2g}",
                f"the planner turns at up to {worst:.2f} m/s/s sideways, above the autopilot's {lat:.3g}: "
                "the vehicle turns wider than planned",
            )
        )
    dec = vals.get("decel_max_mps2")
    if isinstance(dec, float) and accel > dec + 1e-9:
        out.append(
            (
                f"brakes {accel:g} > autopilot's {dec:.2g} m/s/s",
                f"the planner brakes at {accel:g} m/s/s, the autopilot at most {dec:.3g}: it stops later than planned",
            )
        )
    return out


class VehicleParamWatch:
    """The service's read of the vehicle's parameters: started once the vehicle's profile is known,
    then fed every PARAM_VALUE and ticked; ``facts`` once done."""

    def __init__(self, packer: Any, config: dict[str, float | bool] | None = None, *, timeout_s: float = 1.0):
        self.packer = packer
        self.config = dict(config or {})
        self.timeout_s = timeout_s
        self.read: ParamRead | None = None
        self.facts: VehicleFacts | None = None
        self._kind: tuple[str, bool] = ("ardupilot", False)

    @property
    def done(self) -> bool:
        return self.facts is not None

    def start(self, autopilot: str, multicopter: bool, now: float) -> bytes:
        self._kind = (autopilot, multicopter)
        names = [name for _, name, _, _ in wanted(autopilot, multicopter)]
        self.read = ParamRead(self.packer, names, bytewise=autopilot == "px4", timeout_s=self.timeout_s)
        return self.read.start(now)

    def on_message(self, msg: Any, now: float) -> bytes:
        return self.read.on_message(msg, now) if self.read is not None else b""

    def tick(self, now: float, assumed: dict[str, float | bool] | None = None) -> bytes:
        """Frames to send; sets ``facts`` (with ``assumed`` where nothing else says) when the read ends."""
        if self.read is None or self.facts is not None:
            return b""
        out = self.read.tick(now)
        if self.read.done:
            self.facts = derive(*self._kind, self.read.values, self.config, assumed)
            self.facts.absent = list(self.read.absent)
        return out
