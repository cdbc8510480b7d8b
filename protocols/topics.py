"""Telemetry topics: one list, one JSON schema per message, one encoding, two transports.

Every message the service emits is a JSON object described by a schema in
``protocols/schemas/telemetry/<schema name>.json``. The same bytes (``encode``) are published on
Zenoh under ``companion/<vehicle>/<topic>`` (``zenoh_key``) and recorded in MCAP on channel
``/<vehicle>/<topic>`` (``mcap_topic``) with schema encoding ``jsonschema`` and message encoding
``json``, so a log replays onto Zenoh exactly as it was published live (companion/DESIGN.md §7).

Topics (name -> schema):

==================  ========================  ===================================================
``sensor``          companion.Sensor          d_meas, side, validity, time (every reading)
``pose``            companion.Pose            odometry pose and speed (every update)
``estimate``        companion.Estimate        mean/spread of alpha, d, kappa; valid count; depletions
``particles``       companion.Particles       bounded sample of boundary hypotheses (K, M, 2)
``plan``            companion.Plan            chosen trajectory, candidates' costs and feasibility
``setpoint``        companion.Setpoint        commanded v and yaw rate
``status``          companion.Status          mode, armed, link/sensor health, failsafe
``truth``           companion.Truth           SITL ground truth (only when a SITL is present)
``config``          companion.Config          configuration and seed (once at start)
``scene``           foxglove.SceneUpdate      safe disk, convergence half-disk, hypotheses, plan
``scene/obstacle``  foxglove.SceneUpdate      the obstacle polyline (SITL truth; at start, then
                                              now and then so a viewer that seeks still sees it)
``fence``           companion.Fence           the geofence the planner holds to (map frame), at
                                              each change and now and then; replay applies it
``scene/fence``     foxglove.SceneUpdate      the fence's zones (inclusion green, exclusion red)
``tf``              foxglove.FrameTransform   ``map`` -> ``<vehicle>/base_link``
``log``             foxglove.Log              events: depletion, fallback, mode changes, logging stopped
``mavlink/in``      companion.MavlinkFrame    raw MAVLink frames received (base64 in JSON)
``mavlink/out``     companion.MavlinkFrame    raw MAVLink frames sent
==================  ========================  ===================================================

Raw MAVLink frames are JSON objects with the frame's bytes in base64 plus the decoded header
(msgid, name, sysid, compid). A schema-less binary channel would be smaller, but neither
Foxglove nor ``mcap cat --json`` can show it, and a JSON channel lets the same schema check every
message on both transports. The overhead is about 1.4x on ~40-byte frames before compression.

Conventions: timestamps are integer nanoseconds (``t_ns``) on the injected clock; Foxglove
messages carry ``{sec, nsec}``; positions are metres in the map frame (x east, y north), angles
radians CCW from east. Floats that are not finite are sent as ``null`` (JSON has no NaN).
``sensor`` and ``pose`` also carry ``t`` in seconds exactly as the core saw it, so replaying a log
through the core reproduces every setpoint bit for bit.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass
from functools import cache
from pathlib import Path
from typing import Any

import orjson

SCHEMA_DIR = Path(__file__).resolve().parent / "schemas" / "telemetry"

#: MCAP schema encoding and message encoding of every telemetry channel.
SCHEMA_ENCODING = "jsonschema"
MESSAGE_ENCODING = "json"

#: Zenoh key prefix; a service's keys are ``companion/<vehicle>/...``.
KEY_PREFIX = "companion"
#: Liveliness token of a running service: ``companion/<vehicle>/alive``.
ALIVE = "alive"
#: Queryables answering the latest status and the configuration (JSON).
QUERY_STATUS = "status"
QUERY_CONFIG = "config"

_VEHICLE_RE = re.compile(r"^[A-Za-z0-9_\-]+$")


@dataclass(frozen=True)
class Topic:
    """One telemetry topic: its name under the vehicle, its schema and what it carries."""

    name: str
    schema: str
    description: str


TOPICS: dict[str, Topic] = {
    t.name: t
    for t in (
        Topic("sensor", "companion.Sensor", "rangefinder reading"),
        Topic("pose", "companion.Pose", "odometry pose and speed"),
        Topic("estimate", "companion.Estimate", "particle filter summary"),
        Topic("particles", "companion.Particles", "sample of boundary hypotheses"),
        Topic("plan", "companion.Plan", "planner candidates and choice"),
        Topic("setpoint", "companion.Setpoint", "commanded speed and yaw rate"),
        Topic("status", "companion.Status", "service and vehicle state"),
        Topic("truth", "companion.Truth", "SITL ground truth"),
        Topic("config", "companion.Config", "configuration and seed"),
        Topic("scene", "foxglove.SceneUpdate", "safe disk, half-disk, hypotheses, plan"),
        Topic("scene/obstacle", "foxglove.SceneUpdate", "obstacle polyline"),
        Topic("fence", "companion.Fence", "the geofence in the map frame"),
        Topic("scene/fence", "foxglove.SceneUpdate", "the geofence's zones"),
        Topic("tf", "foxglove.FrameTransform", "map -> vehicle base_link"),
        Topic("log", "foxglove.Log", "events"),
        Topic("mavlink/in", "companion.MavlinkFrame", "raw MAVLink frames received"),
        Topic("mavlink/out", "companion.MavlinkFrame", "raw MAVLink frames sent"),
    )
}

MAVLINK_TOPICS = ("mavlink/in", "mavlink/out")


class UnknownTopic(KeyError):
    """A topic name that is not in :data:`TOPICS`."""


def check_vehicle(vehicle: str) -> str:
    """Vehicle names become one Zenoh key chunk and one MCAP path segment: [A-Za-z0-9_-]+."""
    if not isinstance(vehicle, str) or not _VEHICLE_RE.match(vehicle):
        raise ValueError(f"vehicle name {vehicle!r} must match [A-Za-z0-9_-]+")
    return vehicle


def topic(name: str) -> Topic:
    try:
        return TOPICS[name]
    except KeyError:
        raise UnknownTopic(f"unknown telemetry topic {name!r}; known: {', '.join(TOPICS)}") from None


def zenoh_key(vehicle: str, topic_name: str) -> str:
    """``companion/<vehicle>/<topic>``; ``topic_name`` may also be ``alive``/``status``/``config``."""
    return f"{KEY_PREFIX}/{check_vehicle(vehicle)}/{topic_name}"


def mcap_topic(vehicle: str, topic_name: str) -> str:
    """``/<vehicle>/<topic>``: the MCAP channel topic (ROS-like, as Foxglove users expect)."""
    return f"/{check_vehicle(vehicle)}/{topic_name}"


def split_zenoh_key(key: str) -> tuple[str, str] | None:
    """``companion/v1/mavlink/in`` -> ``("v1", "mavlink/in")``; None for foreign keys."""
    parts = str(key).split("/", 2)
    if len(parts) < 3 or parts[0] != KEY_PREFIX:
        return None
    return parts[1], parts[2]


def split_mcap_topic(name: str) -> tuple[str, str] | None:
    """``/v1/scene/obstacle`` -> ``("v1", "scene/obstacle")``; None for foreign topics."""
    if not name.startswith("/"):
        return None
    parts = name[1:].split("/", 1)
    return (parts[0], parts[1]) if len(parts) == 2 else None


@cache
def load_schema(schema_name: str) -> dict:
    """The JSON schema named ``schema_name`` (e.g. ``foxglove.SceneUpdate``), from SCHEMA_DIR."""
    path = SCHEMA_DIR / f"{schema_name}.json"
    return json.loads(path.read_text(encoding="utf-8"))


@cache
def schema_bytes(schema_name: str) -> bytes:
    """Compact schema text for MCAP Schema records (what Foxglove reads)."""
    return json.dumps(load_schema(schema_name), separators=(",", ":"), sort_keys=True).encode()


def schema_for(topic_name: str) -> dict:
    """The JSON schema of a topic's messages."""
    return load_schema(topic(topic_name).schema)


@cache
def _validator(schema_name: str):
    import jsonschema  # imported lazily: validation is for tests and tools, not the hot path

    schema = load_schema(schema_name)
    cls = jsonschema.validators.validator_for(schema)
    cls.check_schema(schema)
    return cls(schema)


def validate(topic_name: str, message: Mapping[str, Any]) -> None:
    """Raise ``jsonschema.ValidationError`` if ``message`` breaks its topic's schema."""
    _validator(topic(topic_name).schema).validate(message)


def encode(topic_name: str, message: Mapping[str, Any]) -> bytes:
    """Compact JSON, keys sorted, no NaN: the exact bytes sent on Zenoh and written to MCAP.

    ``topic_name`` is checked to be known; the message is not validated here (that is the tests'
    job, and too slow for the control loop).
    """
    topic(topic_name)
    # orjson writes the same compact, key-sorted JSON as json.dumps(separators=(",", ":"),
    # sort_keys=True) about 20x faster (a scene of 50 KB: 0.2 ms instead of 3 ms); the builders in
    # companion.telemetry.messages and .scene turn non-finite floats into null before this
    return orjson.dumps(message, option=orjson.OPT_SORT_KEYS | orjson.OPT_SERIALIZE_NUMPY)


def decode(data: bytes | bytearray | memoryview) -> dict:
    """Inverse of :func:`encode`."""
    return json.loads(bytes(data))


def foxglove_time(t_ns: int) -> dict[str, int]:
    """Integer nanoseconds -> Foxglove ``{sec, nsec}`` (t_ns >= 0)."""
    t_ns = int(t_ns)
    if t_ns < 0:
        raise ValueError(f"Foxglove times must be >= 0 ns, got {t_ns}")
    return {"sec": t_ns // 1_000_000_000, "nsec": t_ns % 1_000_000_000}


def t_ns_from_seconds(t: float) -> int:
    """Seconds (the core's clock) -> integer nanoseconds, rounded to nearest."""
    return int(round(float(t) * 1e9))
