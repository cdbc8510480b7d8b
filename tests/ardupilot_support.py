"""Shared pieces of the opt-in ArduPilot SITL tests (no tests here): the autopilot's setup from the
environment, or a skip with the reason."""

from __future__ import annotations

import pytest

from sim import ardupilot


def setup_or_skip(vehicle: str) -> ardupilot.Setup:
    """The :class:`sim.ardupilot.Setup` of ``vehicle`` ("rover" or "copter") from the environment;
    the test is skipped with the reason when the binary is not given or no instance's ports are free."""
    return _or_skip(ardupilot.setup_from_env(vehicle))


def model_setup_or_skip(model: str) -> ardupilot.Setup:
    """The setup flying ArduPilot's SITL model of the built-in ``model``
    (:func:`sim.ardupilot.response_setup`), or a skip as :func:`setup_or_skip`."""
    return _or_skip(ardupilot.response_setup(model))


def _or_skip(setup: ardupilot.Setup | str) -> ardupilot.Setup:
    if isinstance(setup, str):
        pytest.skip(setup)
    if ardupilot.free_instance() is None:
        pytest.skip("no free ArduPilot instance ports on loopback")
    return setup
