"""Parameters of the boundary follower: one frozen object, loaded once at the edge.

Defaults are the paper's Fig. 5 (Hoy & Ahmad, ICCA 2014) unless a comment says otherwise. Every
departure from the paper's literal algorithm is a named switch whose paper value is documented
next to it: ``Params.paper_literal()`` turns them all off, and :func:`departures` lists them,
with their paper and default values, for the results document and companion/DESIGN.md §4.

Frames and units: metres, seconds, radians; map frame x east, y north, heading counter-clockwise
from east (companion/DESIGN.md §2).

A TOML file mirrors the sections below::

    [vehicle]
    v_max = 0.8
    [estimator]
    n_particles = 2000
    [planner]
    j_max = 8

A bad value raises :class:`ConfigError` naming the field and the rule; the CLI turns it into one
line on stderr and exit code 2.
"""

from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from protocols.errors import FieldError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib


class ConfigError(FieldError):
    """A configuration value broke a rule. ``field`` is dotted (``planner.j_max``)."""


@dataclass(frozen=True)
class VehicleParams:
    """The vehicle: eq. (1)'s limits, the robot's size, and how it answers a command (the model
    of ``companion.core.vehicle``, which the planner and the built-in SITL share). Every field
    of the response defaults to the paper's ideal unicycle, which answers at once; these are the
    names ``companion identify`` writes (companion.core.identify.VEHICLE_KEYS)."""

    v_max: float = 0.8  # m/s, v_max (Fig. 5)
    accel_max: float = 0.4  # m/s^2, u_v,max (Fig. 5 gives u_v,nom = 0.4)
    yaw_rate_max: float = 0.8  # rad/s, u_theta,max (Fig. 5)
    d0: float = 0.3  # m, minimum distance to keep from any obstacle point (Fig. 5)
    # m/s^2, the deceleration limit; 0: accel_max (as ArduRover's ATC_DECEL_MAX 0)
    decel_max: float = 0.0
    yaw_delay_s: float = 0.0  # s, pure delay from the yaw-rate command to the response
    yaw_tau_s: float = 0.0  # s, first-order time constant of the yaw rate after the delay
    speed_delay_s: float = 0.0  # s, pure delay from the speed command to the response
    speed_tau_s: float = 0.0  # s, first-order time constant of the speed after the delay
    turn_radius_min: float = 0.0  # m, smallest turn radius; 0: turns on the spot
    lateral_accel_max: float = 0.0  # m/s^2, bound on |v * yaw rate|; 0: unlimited
    # m/s; 0: off. Below it the yaw rate reached is the command times v / yaw_gain_speed (an
    # Ackermann ArduRover under MOT_SPD_SCA_BASE: it steers like a curvature command and does
    # not turn at standstill); needs turn_radius_min (the steering lock)
    yaw_gain_speed: float = 0.0
    course_tau_s: float = 0.0  # s, the direction of motion follows the heading with this lag (copters); 0: none
    # m/s, the fastest it backs up; 0: it does not reverse (eq. 1: v >= 0). ArduRover takes a
    # negative speed in GUIDED and keeps the yaw rate's sign while backing up
    reverse_speed_max: float = 0.0
    # m/s: what the odometry reads at rest. A speed estimate below it after a stop command
    # counts as at rest: the planner then plans from rest (the turns in place, the escape,
    # recovery). A real autopilot's speed estimate is never exactly 0 (ArduPilot SITL, parked
    # and commanded 0: p95 0.03-0.04 m/s), and with the exact test alone a vehicle that braked
    # to rest near a wall never planned from rest again. 0: at rest only below 1 mm/s (the
    # paper's vehicle reads exactly 0).
    rest_speed: float = 0.0
    # m: how far the vehicle may come from the model's prediction over one backup (what the
    # model leaves out: wind, overshoots, the odometry's error). Every free disk is shrunk by
    # it (companion.core.planner, "Safety with a vehicle model"). 0: the model is exact.
    tracking_error_m: float = 0.0


@dataclass(frozen=True)
class EstimatorParams:
    """Particle filter of section III-A."""

    n_particles: int = 5000  # n_part (Fig. 5)
    delta_d_meas: float = 0.4  # m, Delta_d_meas: bound on the range error (Fig. 5)
    d_step: float = 0.2  # m, curvature sampling step along the boundary (Fig. 5)
    d_hor: float = 2.0  # m, half-length of each boundary hypothesis (Fig. 5)
    kappa_max: float = 5.0  # rad/m, bound on |curvature| (Fig. 5)
    # rad/m^2, std of d kappa / dr. Fig. 5: 5 (``Params.paper_literal()``, ``Params.unfiltered()``).
    # Default (a departure): 1.5, straighter boundary hypotheses, whose bearing estimate lags less
    # on straight walls (the results document measures both).
    kappa_sd: float = 1.5
    # Departure (not in the paper): resampled copies get fresh random boundary ahead of their
    # nearest point, so the copies of one survivor explore different futures. Without it the
    # population collapses onto a few hypotheses (on a straight wall at 1000 particles the truth
    # left the bearing spread in 14% of updates, with depletions). Paper: False.
    fresh_ahead: bool = True
    # Departure: per-update soft weighting inside the hard bound. 0 disables it (paper: 0).
    # With sigma > 0 survivors are resampled with weight exp(-(d_est - d_meas)^2 / (2 sigma^2)).
    # Moving along a wall, the hypotheses that bend away just behind the vehicle stay consistent
    # with the minimum distance for a while, so the estimate lags and reads too far (exact
    # readings, straight wall, 0.06 m per update: +0.074 m and 24 deg at sigma 0.2, +0.041 m
    # and 17 deg at 0.1); a weight closer to the sensor's noise pulls them in. 0.1 m =
    # Delta_d_meas / 4, 1.7 times the built-in sensor's noise std (uniform +-0.1 m: 0.058 m).
    likelihood_sigma: float = 0.1  # m


@dataclass(frozen=True)
class PlannerParams:
    """Receding-horizon planner of sections III-B to III-D."""

    dt_plan: float = 1.0  # s, planning step Delta_t (Fig. 5)
    control_period: float = 0.1  # s, re-planning period (section V)
    j_max: int = 7  # planning steps; Assumption 3.1: j_max > pi / (u_theta,max dt) + 2
    u_sp: float = 0.4  # m/s^2, planned deceleration u_sp (Fig. 5 u_v,nom)
    lambdas: tuple[float, ...] = (-2.5, -2.0, -1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5)  # Fig. 5
    d_des: float = 1.4  # m, desired distance (Fig. 5)
    d_max: float = 10.0  # m, maximum distance from the estimated nearest point (Fig. 5)
    gamma1: float = 100.0  # distance weight (Fig. 5)
    gamma2: float = 200.0  # speed weight (Fig. 5)
    d_dec: float = 0.1  # m, strip removed along the convergence line; Assumption 3.1: < u_v,max dt^2
    # Departures from the paper (companion/DESIGN.md §4; why each keeps Prop. 4.1: §5):
    # extra first-step speed changes in m/s over the first planning step, on top of eq. (7)'s two.
    # Paper: ().
    extra_first_dv: tuple[float, ...] = (0.2, 0.0, -0.2)
    # "paper": -gamma1 * min(c, d_des) (rewards distance up to d_des only);
    # "symmetric": +gamma1 * |c - d_des| (penalises being too far as well as too near).
    distance_cost: str = "symmetric"
    # Quantile over particles of the distance to the boundary used in the distance term.
    # None uses the mean over particles as eq. (4) does (paper).
    distance_quantile: float | None = 0.1
    # At rest with no feasible candidate, a recovery move straight away from the estimated nearest
    # point inside the safe disk. Paper: False.
    recovery: bool = True
    # At rest, besides the paper's forward perturbation (u_sp for one step, then -u_sp), also offer
    # half of it and one sized to fit the safe disk, so the vehicle can still move near a wall.
    # Paper: False.
    fit_perturbation: bool = True
    # Short commitment: a candidate is certified safe by its backup, the first control period of
    # its controls followed at once by braking at u_sp (same yaw profile), instead of by the
    # candidate itself, whose first planning step is held for dt_plan before it brakes. The
    # candidate (the nominal plan) is still what eq. (4), the convergence and the
    # maximum-distance constraints judge; the backup alone must stay in the safe disk, so keeping
    # speed v needs h v + v^2 / (2 u_sp) <= R instead of dt_plan v + v^2 / (2 u_sp) <= R. The
    # fallback executes the previous backup. Paper: False.
    short_commit: bool = True
    # Time constant (s) at v_max of a first-order filter on the yaw-rate command: every moving
    # candidate's first control period turns at last + (its own rate - last) * h / tau, tau
    # scaled by v / v_max, so what the cost, the constraints and the backup see is what is
    # flown. 0 disables it. Paper: 0. Default: 2.5 s, with the next four switches (alone it
    # stalled on `complex`); ``Params.unfiltered()`` turns the five off.
    yaw_smoothing_s: float = 2.5
    # With yaw_smoothing_s: the filter runs along each moving candidate's whole yaw-rate
    # profile, starting from the last command, not only over its first control period, so the
    # plan eq. (4) scores is the one the filter flies if the same candidate is chosen again
    # every period (a first-period-only filter scores plans whose later turns never happen, and
    # the choice swings to the extremes). Paper: False. Default: True.
    yaw_smoothing_profile: bool = True
    # With yaw_smoothing_s: eq. (8)'s unfiltered turns are candidates as well, chosen only when
    # no filtered candidate is feasible, so a concave corner that the filtered turns cannot take
    # at speed is turned at once instead of braked for; both sets are certified by their
    # backups alike. Paper: False. Default: True.
    yaw_smoothing_fallback: bool = True
    # The turn is chosen among the feasible candidates that hold their speed (first-step change
    # 0), by eq. (4); the first-step change is then the best feasible one with that turn (eq. 8's
    # Lambda fixed). Why: the first-step changes that the safe disk allows follow the noisy
    # reading, and each one prefers its own turn (the braking ones turn away, the accelerating
    # ones in), so the joint choice swung the turn with the noise. When no candidate that holds
    # its speed is feasible, the joint choice of eq. (4) is kept. extra_first_dv must hold 0.
    # Paper: False. Default: True.
    steer_at_hold: bool = True
    # With yaw_smoothing_s: the filter's time constant is scaled by min(R / room, 1) as well,
    # R the current reading's safe radius, so near a wall (a concave corner) the turn is hardly
    # delayed. 0 disables it. Paper: 0. Default: 1.0 m.
    yaw_smoothing_room_m: float = 1.0
    # With short_commit (without it, ignored): when the travel direction reverses while moving
    # (the reading's side flips between two walls about equally near, e.g. at the mouth of a
    # notch about 2 d_des wide), no candidate that brakes after its first planning step can
    # satisfy the convergence half-disk, so the paper's planner falls back, brakes to rest and
    # turns in place. Then the same candidates are judged as holding their speed after the
    # first step, so the vehicle turns around in motion; the backups, which alone certify
    # safety, are unchanged. Paper: False.
    reverse_in_motion: bool = True
    # Free space certified by past readings, with short_commit (without it, ignored): each
    # reading of the last memory_m metres of path proves its own disk of radius
    # d_meas - delta_d_meas - d0 around the pose it was taken at, shrunk by memory_drift per
    # metre travelled since (the odometry's error); a backup may use any of these disks. Near a
    # wall the vehicle can then still move back through the space it came from. 0 disables it.
    # Paper: 0.
    memory_m: float = 3.0
    memory_drift: float = 0.05  # m of odometry error per m travelled, used only with memory_m
    # With memory_m: backups must end this far inside the disks (all of them, the current one
    # too), so a vehicle at rest always has room to move in the disk that certified its stop,
    # whatever the next reading says. Safety does not need it; liveness near walls does.
    memory_margin_m: float = 0.05
    # With memory_m: a backup that lies in one of the disks without the margin and ends no
    # farther from that disk's centre than it starts is certified too (a union of free disks is
    # free; the margin was only for liveness). A vehicle stopped at a disk's edge, where the
    # current reading proves nothing, can then still turn in place and move back into the
    # space it came from instead of waiting for a lucky reading (companion demo --seed 4 sat
    # 17 s 0.67 m from the notch's wall). At rest a backup then follows its candidate's turn in
    # place through the first moving period (a backup that only turned would certify a plan
    # that cannot go on). Paper: False.
    memory_inward: bool = True
    # A car-like vehicle that reverses (vehicle.turn_radius_min or yaw_gain_speed > 0, and
    # vehicle.reverse_speed_max > 0) cannot turn in place: at rest it gets reverse arcs as well
    # as forward ones, and while backing up eq. (7)'s candidates mirrored (a faster reverse
    # counts as a speed loss in eq. 4) with the recovery moves allowed, so a car stopped facing
    # a wall backs away and turns in several moves. Inert for any other vehicle. Paper: False.
    reverse_moves: bool = True
    # With reverse_moves: backing up is a recovery move, how a car gets room to turn, not a way
    # to travel. The candidates that back up earn none of eq. (4)'s progress, and need not
    # converge (safety and d_max still hold), so braking out of a reverse is always a choice
    # and the car drives on nose first as soon as a forward move is feasible. Without it the
    # built-in rover backed 20 m around `complex` at 0.12 m/s (a 261 s lap): backing along the
    # boundary earned as much progress as driving it, and only a reverse that went on
    # converged. Inert where reverse_moves is. Paper: False.
    reverse_recovers: bool = True


FIG5_KAPPA_SD = 5.0  # rad/m^2, Fig. 5's estimator.kappa_sd (Params.paper_literal(), Params.unfiltered())


@dataclass(frozen=True)
class Params:
    """Everything the boundary follower needs, validated."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    estimator: EstimatorParams = field(default_factory=EstimatorParams)
    planner: PlannerParams = field(default_factory=PlannerParams)
    direction: str = "ccw"  # desired travel direction Gamma_trans: "ccw" (+1) or "cw" (-1), seen from above

    def __post_init__(self) -> None:
        validate(self)

    @property
    def gamma_trans(self) -> int:
        """+1 counter-clockwise, -1 clockwise (paper's Gamma_trans)."""
        return 1 if self.direction == "ccw" else -1

    @staticmethod
    def unfiltered(**overrides: Any) -> Params:
        """The defaults without the filtered turns (``--unfiltered``, an ablation): eq. (8)'s
        turns chosen jointly with the first-step change, as the paper does, and Fig. 5's
        kappa_sd. Fast, but the yaw-rate command chatters."""
        p = Params()
        p = replace(
            p,
            planner=replace(
                p.planner,
                yaw_smoothing_s=0.0,
                yaw_smoothing_profile=False,
                yaw_smoothing_fallback=False,
                steer_at_hold=False,
                yaw_smoothing_room_m=0.0,
            ),
            estimator=replace(p.estimator, kappa_sd=FIG5_KAPPA_SD),
        )
        return with_overrides(p, overrides) if overrides else p

    @staticmethod
    def paper_literal(**overrides: Any) -> Params:
        """The paper's algorithm read literally: every departure switched off."""
        p = Params()
        p = replace(
            p,
            estimator=replace(p.estimator, fresh_ahead=False, likelihood_sigma=0.0, kappa_sd=FIG5_KAPPA_SD),
            planner=replace(
                p.planner,
                extra_first_dv=(),
                distance_cost="paper",
                distance_quantile=None,
                recovery=False,
                fit_perturbation=False,
                short_commit=False,
                yaw_smoothing_s=0.0,
                yaw_smoothing_profile=False,
                yaw_smoothing_fallback=False,
                steer_at_hold=False,
                yaw_smoothing_room_m=0.0,
                memory_m=0.0,
                memory_inward=False,
                reverse_in_motion=False,
                reverse_moves=False,
                reverse_recovers=False,
            ),
        )
        return with_overrides(p, overrides) if overrides else p

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


# ---------------------------------------------------------------------------------------------
# the departures from the paper, machine-readable


@dataclass(frozen=True)
class Departure:
    """One switch that departs from the paper.

    ``field`` is dotted (``planner.short_commit``); ``paper`` is its value in
    ``Params.paper_literal()``, ``default`` its value in ``Params()``. ``kind`` is "default" when
    the default departs from the paper, "ablation" when the default is the paper's value and the
    switch is an option that the results document measures. ``why`` is one sentence.
    """

    field: str
    paper: Any
    default: Any
    kind: str
    why: str


_DEPARTURES = (
    Departure(
        "estimator.kappa_sd",
        FIG5_KAPPA_SD,
        1.5,
        "default",
        "Straighter boundary hypotheses: the bearing estimate lags less on straight walls.",
    ),
    Departure(
        "estimator.fresh_ahead",
        False,
        True,
        "default",
        "Resampled copies get fresh boundary ahead, so the population does not collapse onto a few hypotheses.",
    ),
    Departure(
        "estimator.likelihood_sigma",
        0.0,
        0.1,
        "default",
        "A soft Gaussian weight inside the hard bound pulls the estimate toward the reading instead of lagging.",
    ),
    Departure(
        "planner.extra_first_dv",
        (),
        (0.2, 0.0, -0.2),
        "default",
        "More first-step speed changes than eq. (7)'s two, so some candidate fits a small safe disk.",
    ),
    Departure(
        "planner.distance_cost",
        "paper",
        "symmetric",
        "default",
        "Eq. (4)'s distance term penalises being too far as well as too near, so the vehicle does not drift out.",
    ),
    Departure(
        "planner.distance_quantile",
        None,
        0.1,
        "default",
        "A low quantile of the particles' distances instead of their mean, which hypotheses curving away inflate.",
    ),
    Departure(
        "planner.recovery",
        False,
        True,
        "default",
        "At rest with nothing convergent feasible, a safe move away from the wall instead of waiting.",
    ),
    Departure(
        "planner.fit_perturbation",
        False,
        True,
        "default",
        "At rest, smaller forward perturbations sized to the safe disk, so the vehicle can move near a wall.",
    ),
    Departure(
        "planner.short_commit",
        False,
        True,
        "default",
        "Each candidate is certified by its backup (one control period, then braking), not by its whole first step.",
    ),
    Departure(
        "planner.yaw_smoothing_s",
        0.0,
        2.5,
        "default",
        "A first-order filter on the moving candidates' yaw rates, so the command does not chatter.",
    ),
    Departure(
        "planner.yaw_smoothing_profile",
        False,
        True,
        "default",
        "The yaw filter runs along each whole profile, so eq. (4) scores the plan the filter flies.",
    ),
    Departure(
        "planner.yaw_smoothing_fallback",
        False,
        True,
        "default",
        "Eq. (8)'s unfiltered turns stay candidates for when no filtered one is feasible (a concave corner).",
    ),
    Departure(
        "planner.steer_at_hold",
        False,
        True,
        "default",
        "The turn is chosen among the candidates that hold their speed, so the noisy disk does not swing it.",
    ),
    Departure(
        "planner.yaw_smoothing_room_m",
        0.0,
        1.0,
        "default",
        "The yaw filter opens in a small safe disk, where a delayed turn costs room.",
    ),
    Departure(
        "planner.reverse_in_motion",
        False,
        True,
        "default",
        "When a side flip reverses the travel direction at speed, the vehicle turns around without stopping.",
    ),
    Departure(
        "planner.memory_m",
        0.0,
        3.0,
        "default",
        "Backups may use the free disks that the readings of the last metres of path proved.",
    ),
    Departure(
        "planner.memory_inward",
        False,
        True,
        "default",
        "A backup inside one past disk that ends no farther from its centre is certified without the margin.",
    ),
    Departure(
        "planner.reverse_moves",
        False,
        True,
        "default",
        "A car-like vehicle that reverses backs away at rest and turns in several moves (it cannot turn in place).",
    ),
    Departure(
        "planner.reverse_recovers",
        False,
        True,
        "default",
        "Backing up is a recovery move (no progress earned, no convergence needed): a car backs away, then drives on.",
    ),
    Departure(
        "vehicle.rest_speed",
        0.0,
        0.0,
        "ablation",
        "A speed estimate this low after a stop command counts as at rest (an autopilot never reads exactly 0).",
    ),
)


def departures() -> list[Departure]:
    """Every switch that departs from the paper, in the order of the parameters."""
    return list(_DEPARTURES)


# ---------------------------------------------------------------------------------------------
# fields that earlier versions had and this one removed

# The value of each with which it changed nothing (None: inert whatever its value). A recorded run
# (its ``Params.to_dict()``) that holds that value flew what this version flies, so replay drops
# the field; with any other value the behaviour is gone and replay refuses it.
RETIRED: dict[str, Any] = {
    "planner.samples_per_step": None,  # never read
    "planner.arc_yaw_rates": (),
    "planner.gamma_yaw": 0.0,
    "planner.gamma_heading": 0.0,
    "planner.lateral_jerk_max": 0.0,
    "planner.heading_targets": (),
    "planner.heading_gain": None,  # read only with heading_targets
    "planner.heading_ff_s": 0.0,
    "planner.hold_speed": False,
    "planner.cost_spacing_m": 0.0,
}


# Fields that moved to another section: a recorded run's value is carried to the new place.
MOVED: dict[str, str] = {
    "planner.rest_speed": "vehicle.rest_speed",  # the odometry at rest is the vehicle's
}


def without_retired(data: Mapping[str, Any]) -> dict[str, Any]:
    """A copy of a recorded configuration (shaped like the TOML file) without the retired fields
    that hold their inert value, and with the moved ones (:data:`MOVED`) in their new place. A
    retired field with another value raises ConfigError: the run used a behaviour that this
    version no longer has."""
    if not isinstance(data, Mapping):
        raise ConfigError("config", "must be a table")
    out: dict[str, Any] = dict(data)
    for old, new in MOVED.items():
        section, name = old.split(".", 1)
        table = out.get(section)
        if not isinstance(table, Mapping) or name not in table:
            continue
        new_section, new_name = new.split(".", 1)
        target = out.get(new_section, {})
        if not isinstance(target, Mapping):
            raise ConfigError(new_section, "must be a table")
        if new_name not in target:
            out[new_section] = {**target, new_name: table[name]}
        out[section] = {k: v for k, v in table.items() if k != name}
    for dotted, inert in RETIRED.items():
        section, name = dotted.split(".", 1)
        table = out.get(section)
        if not isinstance(table, Mapping) or name not in table:
            continue
        value = table[name]
        if isinstance(value, list):
            value = tuple(value)
        if inert is not None and value != inert:
            raise ConfigError(dotted, f"was removed; the run used {value!r}, which this version cannot reproduce")
        out[section] = {k: v for k, v in table.items() if k != name}
    return out


# ---------------------------------------------------------------------------------------------
# validation


def _check_number(name: str, value: Any, *, integer: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ConfigError(name, f"must be a number, got {type(value).__name__}")
    if integer and not isinstance(value, int):
        raise ConfigError(name, f"must be an integer, got {value!r}")
    if not math.isfinite(value):
        raise ConfigError(name, "must be finite")


def _positive(name: str, value: Any, *, integer: bool = False) -> None:
    _check_number(name, value, integer=integer)
    if value <= 0:
        raise ConfigError(name, f"must be > 0, got {value}")


def validate(p: Params) -> None:
    """Raise ConfigError for the first rule ``p`` breaks."""
    _validate_vehicle(p.vehicle)
    _validate_estimator(p.estimator)
    _validate_planner_numbers(p.planner, p.vehicle)
    _validate_planner_lists(p.planner, p.vehicle)
    _validate_planner_switches(p.planner)
    if p.direction not in ("ccw", "cw"):
        raise ConfigError("direction", f"must be 'ccw' or 'cw', got {p.direction!r}")
    if p.planner.d_des <= p.vehicle.d0:
        raise ConfigError("planner.d_des", f"must be > vehicle.d0 ({p.vehicle.d0})")


_VEHICLE_POSITIVE = ("v_max", "accel_max", "yaw_rate_max", "d0")
_MAX_DELAY_S = 1.0  # s: longer delays are refused (the commands in flight are kept per fine step)
_MAX_TAU_S = 5.0


def _validate_vehicle(v: VehicleParams) -> None:
    for f in fields(v):
        name = f"vehicle.{f.name}"
        value = getattr(v, f.name)
        if f.name in _VEHICLE_POSITIVE:
            _positive(name, value)
            continue
        _check_number(name, value)
        if value < 0:
            raise ConfigError(name, f"must be >= 0, got {value}")
    for name in ("yaw_delay_s", "speed_delay_s"):
        if getattr(v, name) > _MAX_DELAY_S:
            raise ConfigError(f"vehicle.{name}", f"must be <= {_MAX_DELAY_S} s, got {getattr(v, name)}")
    for name in ("yaw_tau_s", "speed_tau_s", "course_tau_s"):
        if getattr(v, name) > _MAX_TAU_S:
            raise ConfigError(f"vehicle.{name}", f"must be <= {_MAX_TAU_S} s, got {getattr(v, name)}")
    if v.yaw_gain_speed > 0 and not v.turn_radius_min > 0:
        raise ConfigError(
            "vehicle.yaw_gain_speed",
            "needs vehicle.turn_radius_min > 0 (a yaw rate that scales with the speed comes with a steering lock)",
        )
    if v.reverse_speed_max > v.v_max:
        raise ConfigError(
            "vehicle.reverse_speed_max", f"must be <= vehicle.v_max ({v.v_max}), got {v.reverse_speed_max}"
        )
    if v.rest_speed >= v.v_max:
        raise ConfigError("vehicle.rest_speed", f"must be < vehicle.v_max ({v.v_max}), got {v.rest_speed}")


def _validate_estimator(e: EstimatorParams) -> None:
    _positive("estimator.n_particles", e.n_particles, integer=True)
    if e.n_particles > 2_000_000:
        raise ConfigError("estimator.n_particles", f"must be <= 2000000, got {e.n_particles}")
    for name in ("delta_d_meas", "d_step", "d_hor", "kappa_max"):
        _positive(f"estimator.{name}", getattr(e, name))
    _check_number("estimator.kappa_sd", e.kappa_sd)
    if e.kappa_sd < 0:
        raise ConfigError("estimator.kappa_sd", f"must be >= 0, got {e.kappa_sd}")
    if e.d_hor < 2 * e.d_step:
        raise ConfigError("estimator.d_hor", f"must be >= 2 * d_step ({2 * e.d_step}), got {e.d_hor}")
    if round(e.d_hor / e.d_step) > 200:
        raise ConfigError("estimator.d_hor", "d_hor / d_step must be <= 200 points per side")
    if not isinstance(e.fresh_ahead, bool):
        raise ConfigError("estimator.fresh_ahead", "must be true or false")
    _check_number("estimator.likelihood_sigma", e.likelihood_sigma)
    if e.likelihood_sigma < 0:
        raise ConfigError("estimator.likelihood_sigma", "must be >= 0 (0 disables it)")


_NON_NEGATIVE = (
    "gamma1",
    "gamma2",
    "yaw_smoothing_s",
    "memory_m",
    "memory_drift",
    "memory_margin_m",
    "yaw_smoothing_room_m",
)


def _validate_planner_numbers(pl: PlannerParams, v: VehicleParams) -> None:
    for name in ("dt_plan", "control_period", "u_sp", "d_des", "d_max", "d_dec"):
        _positive(f"planner.{name}", getattr(pl, name))
    for name in _NON_NEGATIVE:
        _check_number(f"planner.{name}", getattr(pl, name))
        if getattr(pl, name) < 0:
            raise ConfigError(f"planner.{name}", "must be >= 0")
    _positive("planner.j_max", pl.j_max, integer=True)
    if pl.control_period > pl.dt_plan:
        raise ConfigError("planner.control_period", "must be <= planner.dt_plan")
    ratio = pl.dt_plan / pl.control_period
    if abs(ratio - round(ratio)) > 1e-9:
        raise ConfigError("planner.control_period", "planner.dt_plan must be a whole multiple of it")
    if pl.u_sp > v.accel_max + 1e-12:
        raise ConfigError("planner.u_sp", f"must be <= vehicle.accel_max ({v.accel_max})")
    if v.decel_max > 0 and pl.u_sp > v.decel_max + 1e-12:
        raise ConfigError("planner.u_sp", f"must be <= vehicle.decel_max ({v.decel_max})")
    # Assumption 3.1, eq. (5) and (6)
    j_min = math.pi / (v.yaw_rate_max * pl.dt_plan) + 2
    if not pl.j_max > j_min:
        raise ConfigError(
            "planner.j_max",
            f"Assumption 3.1 (eq. 5) needs j_max > pi / (u_theta,max * dt_plan) + 2 = {j_min:.3f}, got {pl.j_max}",
        )
    if not pl.d_dec < v.accel_max * pl.dt_plan**2:
        raise ConfigError(
            "planner.d_dec",
            "Assumption 3.1 (eq. 6) needs d_dec < u_v,max * dt_plan^2 = "
            f"{v.accel_max * pl.dt_plan**2:.3f}, got {pl.d_dec}",
        )
    if pl.memory_drift >= 0.5:
        raise ConfigError("planner.memory_drift", f"must be < 0.5 m per m travelled, got {pl.memory_drift}")


def _validate_planner_lists(pl: PlannerParams, v: VehicleParams) -> None:
    if not isinstance(pl.lambdas, tuple) or len(pl.lambdas) == 0:
        raise ConfigError("planner.lambdas", "must be a non-empty list of numbers")
    for lam in pl.lambdas:
        _check_number("planner.lambdas", lam)
    if not isinstance(pl.extra_first_dv, tuple):
        raise ConfigError("planner.extra_first_dv", "must be a list of numbers")
    for dv in pl.extra_first_dv:
        _check_number("planner.extra_first_dv", dv)
        if abs(dv) > v.accel_max * pl.dt_plan + 1e-12:
            raise ConfigError("planner.extra_first_dv", f"|dv| must be <= accel_max * dt_plan, got {dv}")
    if pl.distance_cost not in ("paper", "symmetric"):
        raise ConfigError("planner.distance_cost", f"must be 'paper' or 'symmetric', got {pl.distance_cost!r}")
    if pl.distance_quantile is not None:
        _check_number("planner.distance_quantile", pl.distance_quantile)
        if not 0 < pl.distance_quantile <= 1:
            raise ConfigError("planner.distance_quantile", "must be in (0, 1] or absent")


_SWITCHES = (
    "recovery",
    "fit_perturbation",
    "short_commit",
    "memory_inward",
    "reverse_in_motion",
    "reverse_moves",
    "reverse_recovers",
    "yaw_smoothing_profile",
    "yaw_smoothing_fallback",
    "steer_at_hold",
)


def _validate_planner_switches(pl: PlannerParams) -> None:
    for name in _SWITCHES:
        if not isinstance(getattr(pl, name), bool):
            raise ConfigError(f"planner.{name}", "must be true or false")
    if pl.steer_at_hold and all(abs(dv) > 1e-12 for dv in pl.extra_first_dv):
        raise ConfigError(
            "planner.steer_at_hold", "needs 0 in planner.extra_first_dv (the candidates that hold their speed)"
        )


# ---------------------------------------------------------------------------------------------
# loading

_SECTIONS = {"vehicle": VehicleParams, "estimator": EstimatorParams, "planner": PlannerParams}
_TUPLE_FIELDS = {"lambdas", "extra_first_dv"}


def _coerce(section: str, cls: type, values: Mapping[str, Any]) -> dict[str, Any]:
    if not isinstance(values, Mapping):
        raise ConfigError(section, "must be a table")
    known = {f.name: f for f in fields(cls)}
    out: dict[str, Any] = {}
    for key, val in values.items():
        if key not in known and f"{section}.{key}" in MOVED:
            raise ConfigError(f"{section}.{key}", f"moved to {MOVED[f'{section}.{key}']}")
        if key not in known:
            raise ConfigError(f"{section}.{key}", f"unknown field (known: {', '.join(sorted(known))})")
        if key in _TUPLE_FIELDS:
            if not isinstance(val, (list, tuple)):
                raise ConfigError(f"{section}.{key}", "must be a list of numbers")
            val = tuple(val)
        elif key == "distance_quantile" and val in ("none", "mean"):
            val = None
        elif isinstance(getattr(cls(), key), float) and isinstance(val, int) and not isinstance(val, bool):
            val = float(val)
        out[key] = val
    return out


def from_dict(data: Mapping[str, Any], base: Params | None = None) -> Params:
    """Build Params from a mapping shaped like the TOML file (sections and ``direction``)."""
    base = base or Params()
    if not isinstance(data, Mapping):
        raise ConfigError("config", "must be a table")
    kwargs: dict[str, Any] = {}
    for key, val in data.items():
        if key in _SECTIONS:
            sub = getattr(base, key)
            try:
                kwargs[key] = replace(sub, **_coerce(key, _SECTIONS[key], val))
            except TypeError as exc:  # pragma: no cover - guarded by _coerce
                raise ConfigError(key, str(exc)) from None
        elif key == "direction":
            kwargs["direction"] = val
        else:
            raise ConfigError(key, f"unknown section (known: {', '.join([*_SECTIONS, 'direction'])})")
    return replace(base, **kwargs)


def read_toml(path: str | Path) -> dict[str, Any]:
    """A whole TOML file as a dict (ConfigError naming the file when unreadable or not TOML)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError(str(path), f"cannot read file: {exc.strerror or exc}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(str(path), f"not valid TOML: {exc}") from None


def load(path: str | Path, base: Params | None = None) -> Params:
    """Load a TOML parameters file on top of ``base`` (defaults: Fig. 5)."""
    return from_dict(read_toml(path), base)


def with_overrides(p: Params, overrides: Mapping[str, Any]) -> Params:
    """Apply dotted overrides such as ``{"estimator.n_particles": 1000}``."""
    nested: dict[str, dict[str, Any]] = {}
    top: dict[str, Any] = {}
    for key, val in overrides.items():
        if "." in key:
            sec, name = key.split(".", 1)
            nested.setdefault(sec, {})[name] = val
        else:
            top[key] = val
    return from_dict({**nested, **top}, p)
