"""Shared helpers for the SITL tests (no tests here): worlds, free ports, a pymavlink client."""

from __future__ import annotations

import time

from companion.core.config import VehicleParams
from sim.scenarios import get_scenario
from sim.sensor import SensorParams
from sim.world import World


def make_world(seed: int = 0, scenario: str = "simple", noise: float | None = None) -> World:
    sp = SensorParams() if noise is None else SensorParams(noise_bound=noise)
    return World(get_scenario(scenario), VehicleParams(), sp, seed)


def wait_for(pred, timeout: float = 5.0, step: float = 0.005) -> bool:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(step)
    return bool(pred())
