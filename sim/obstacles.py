"""Obstacle files: the JSON that describes an obstacle, its start pose and travel direction
(schema ``protocols/schemas/obstacle.schema.json``, companion/DESIGN.md §8), parsed and validated into
an :class:`ObstacleSpec` (:func:`load_obstacle`, :func:`parse_obstacle`). The shape is one of
:mod:`sim.shapes`; the start heading is a compass heading in degrees (0 = north, 90 = east).

Bad input raises :class:`~sim.shapes.ObstacleError` (``field``, ``rule``): an unreadable file, not
JSON (NaN and Infinity included), the schema's rules (checked first), then the geometric ones (a
self-intersecting polygon, a corner radius too large for its edges, a start inside the obstacle).
"""

from __future__ import annotations

import functools
import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from protocols.frames import compass_deg_to_heading, heading_to_compass_deg, wrap_pi
from sim.shapes import Circle, ClosedSpline, Obstacle, ObstacleError, RoundedPolygon

SCHEMA_PATH = Path(__file__).resolve().parent.parent / "protocols" / "schemas" / "obstacle.schema.json"


@dataclass(frozen=True)
class StartPose:
    """Vehicle start pose, map frame."""

    x: float  # m, east
    y: float  # m, north
    theta: float  # rad, CCW from east


@dataclass(frozen=True)
class ObstacleSpec:
    """One obstacle file: the shape, an optional start pose and the travel direction."""

    name: str
    obstacle: Obstacle
    start: StartPose | None
    direction: str = "ccw"  # "ccw" | "cw", seen from above

    def to_dict(self) -> dict[str, Any]:
        """The obstacle-file JSON object (start heading as a compass heading in degrees)."""
        out: dict[str, Any] = {"name": self.name, "shape": self.obstacle.to_dict()}
        if self.start is not None:
            out["start"] = {
                "x": self.start.x,
                "y": self.start.y,
                "heading_deg": heading_to_compass_deg(self.start.theta),
            }
        out["direction"] = self.direction
        return out


@functools.lru_cache(maxsize=1)
def _validator():
    import jsonschema

    schema = json.loads(SCHEMA_PATH.read_text(encoding="utf-8"))
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def _schema_error(err) -> ObstacleError:
    path = ".".join(str(p) for p in err.absolute_path)
    v, inst = err.validator, err.instance
    if v == "additionalProperties":
        known = sorted(err.schema.get("properties", {}))
        extra = sorted(set(inst) - set(known)) if isinstance(inst, dict) else []
        key = extra[0] if extra else "?"
        return ObstacleError(f"{path}.{key}" if path else key, f"unknown key (known: {', '.join(known)})")
    if v == "required":
        missing = [k for k in err.validator_value if isinstance(inst, dict) and k not in inst]
        key = missing[0] if missing else "?"
        return ObstacleError(f"{path}.{key}" if path else key, "is required")
    if v == "exclusiveMinimum":
        return ObstacleError(path, f"must be > {err.validator_value}, got {inst}")
    if v == "minItems":
        return ObstacleError(path, f"needs at least {err.validator_value} items, got {len(inst)}")
    if v == "maxItems":
        return ObstacleError(path, f"takes at most {err.validator_value} items, got {len(inst)}")
    if v == "enum":
        return ObstacleError(
            path or "(root)", f"must be one of {', '.join(map(str, err.validator_value))}, got {inst!r}"
        )
    if v == "const" and path == "shape.closed":
        return ObstacleError(path, "open shapes are not supported: the boundary must be a closed curve")
    return ObstacleError(path or "(root)", err.message)


def _finite(data: Any, path: str) -> None:
    if isinstance(data, dict):
        for k, v in data.items():
            _finite(v, f"{path}.{k}" if path else str(k))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            _finite(v, f"{path}.{i}")
    elif isinstance(data, float) and not math.isfinite(data):
        raise ObstacleError(path, "must be a finite number")


def make_shape(shape: dict[str, Any]) -> Obstacle:
    """Build an obstacle from a schema-valid ``shape`` object."""
    kind = shape["type"]
    if kind == "circle":
        return Circle(shape["center"], shape["radius"])
    if kind == "polygon":
        return RoundedPolygon(shape["vertices"], shape["corner_radius"])
    return ClosedSpline(shape["points"])


def parse_obstacle(data: dict, source: str = "<dict>") -> ObstacleSpec:
    """Validate an obstacle-file object (schema, then geometry) and build its ObstacleSpec."""
    from jsonschema.exceptions import best_match

    err = best_match(_validator().iter_errors(data))
    if err is not None:
        raise _schema_error(err)
    _finite(data, "")
    obstacle = make_shape(data["shape"])
    start = None
    if "start" in data:
        st = data["start"]
        start = StartPose(float(st["x"]), float(st["y"]), compass_deg_to_heading(float(st["heading_deg"])))
        _, _, d, _ = obstacle.nearest(start.x, start.y)
        if obstacle.contains(start.x, start.y) or d <= 0.0:
            raise ObstacleError(
                "start",
                f"must be outside the obstacle, but ({start.x}, {start.y}) is "
                f"{'inside it' if d > 0 else 'on its boundary'}",
            )
    name = data.get("name") or (Path(source).stem if source != "<dict>" else obstacle.kind)
    return ObstacleSpec(name=name, obstacle=obstacle, start=start, direction=data.get("direction", "ccw"))


def _reject_constant(token: str):
    raise ValueError(f"{token} is not a JSON number")


def load_obstacle(path) -> ObstacleSpec:
    """Load an obstacle JSON file; any problem (unreadable, not JSON, invalid) is an ObstacleError."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise ObstacleError(str(path), f"cannot read obstacle file: {getattr(exc, 'strerror', None) or exc}") from None
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ObstacleError(str(path), f"not valid JSON: {exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except ValueError as exc:
        raise ObstacleError(str(path), f"not valid JSON: {exc}") from None
    try:
        return parse_obstacle(data, source=str(path))
    except ObstacleError as exc:
        raise ObstacleError(exc.field, f"{exc.rule} (in {path})") from None


def default_start(spec: ObstacleSpec, distance: float = 1.2) -> StartPose:
    """At arc 0, ``distance`` (m) out along the outward normal, heading along the tangent in the
    travel direction."""
    ob = spec.obstacle
    qx, qy = ob.point_at(0.0)
    tx, ty = ob.tangent_at(0.0)
    nx, ny = ty, -tx  # outward normal: right of the CCW tangent
    if spec.direction == "cw":
        tx, ty = -tx, -ty
    return StartPose(qx + distance * nx, qy + distance * ny, wrap_pi(math.atan2(ty, tx)))
