"""companion identify: the response fit (companion/core/identify.py) recovers known models, the
compiled RMS kernels agree with the plain simulation, and the command reads recordings (a
synthetic one made with the recorder, and a response test flown against the built-in SITL)."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

try:
    import tomllib
except ImportError:  # Python 3.10
    import tomli as tomllib

from companion.cli import main
from companion.core import identify as I
from protocols import topics as T
from sim.response_test import command_at, default_sequence, sequence_duration


def _commands(sequence, rate_hz: float = 10.0):
    t = np.arange(0.0, sequence_duration(sequence), 1.0 / rate_hz)
    segs = [command_at(sequence, x) for x in t]
    return t, np.array([s.v for s in segs]), np.array([s.yaw_rate for s in segs])


def _synthetic(
    *,
    speed=(0.2, 0.3, 1.0, 1.5),
    yaw=(0.12, 0.25),
    yaw_rate_max=math.inf,
    lateral=math.inf,
    r_min=0.9,
    yaw_gain=1.0,
    noise=0.01,
    seed=1,
    odo_hz=25.0,
    sequence=None,
):
    """Commands of the response test and the odometry of a known model, sampled at odo_hz with
    Gaussian noise: (t_cmd, v_cmd, w_cmd, t_odo, v_odo, w_odo)."""
    seq = sequence or default_sequence()
    t_cmd, v_cmd, w_cmd = _commands(seq)
    dt = 0.001
    g = I.make_grid(t_cmd, v_cmd, w_cmd, t_cmd, v_cmd, w_cmd, dt=dt)
    v_true = I.simulate_speed(g.u_v, dt, *speed)[0]
    bound = I.yaw_limit(v_true, yaw_rate_max, lateral, r_min)
    w_true = I.simulate_yaw(g.u_w, dt, yaw[0], yaw[1], bound, 0.0, np.full(g.n, yaw_gain))[0]
    rng = np.random.default_rng(seed)
    t_odo = np.arange(0.013, g.t[-1], 1.0 / odo_hz)
    v_odo = np.interp(t_odo, g.t, v_true) + rng.normal(0.0, noise, len(t_odo))
    w_odo = np.interp(t_odo, g.t, w_true) + rng.normal(0.0, noise, len(t_odo))
    return t_cmd, v_cmd, w_cmd, t_odo, v_odo, w_odo


def test_a_car_with_delay_lag_and_rate_limits_is_recovered():
    fit = I.identify(*_synthetic())
    assert fit.speed.delay_s == pytest.approx(0.2, abs=0.04)
    assert fit.speed.tau_s == pytest.approx(0.3, rel=0.15)
    assert fit.yaw.delay_s == pytest.approx(0.12, abs=0.04)
    assert fit.yaw.tau_s == pytest.approx(0.25, rel=0.15)
    lim = fit.limits
    assert lim["accel_max"].binding and lim["accel_max"].value == pytest.approx(1.0, rel=0.2)
    assert lim["decel_max"].binding and lim["decel_max"].value == pytest.approx(1.5, rel=0.2)
    # a car: no turn at standstill, and the 0.8 rad/s command at 0.3 m/s saturates at v / r_min
    assert fit.turned_at_standstill is False
    assert lim["turn_radius_min"].binding and lim["turn_radius_min"].value == pytest.approx(0.9, rel=0.05)
    slow = next(lv for lv in fit.turn_levels if lv.v_cmd == 0.3)
    assert slow.saturation == pytest.approx(0.3 / 0.9, rel=0.05)
    assert lim["v_max"].value == pytest.approx(0.8, abs=0.01) and not lim["v_max"].binding
    # the model predicts the log to its noise (0.01), far better than the ideal unicycle
    assert fit.speed.rms < 0.012 and fit.yaw.rms < 0.012
    assert fit.speed.rms_ideal > 5 * fit.speed.rms and fit.yaw.rms_ideal > 5 * fit.yaw.rms
    assert lim["rest_speed"].value < 0.03
    section = fit.vehicle_section()
    assert list(section) == list(I.VEHICLE_KEYS) and all(v is not None for v in section.values())


def test_a_skid_steer_that_turns_on_the_spot_with_a_rate_limit():
    fit = I.identify(*_synthetic(speed=(0.1, 0.2, math.inf, math.inf), yaw=(0.06, 0.1), yaw_rate_max=0.6, r_min=0.0))
    lim = fit.limits
    assert fit.turned_at_standstill is True
    assert lim["turn_radius_min"].value == 0.0
    assert lim["yaw_rate_max"].binding and lim["yaw_rate_max"].value == pytest.approx(0.6, rel=0.05)
    assert not lim["accel_max"].binding  # no rate limit in this model: the largest acceleration seen
    assert fit.speed.delay_s == pytest.approx(0.1, abs=0.04) and fit.speed.tau_s == pytest.approx(0.2, rel=0.15)
    assert fit.yaw.delay_s == pytest.approx(0.06, abs=0.04)
    assert fit.yaw.rms < 0.012
    # a first-order rate lag leaves the heading delay + tau behind the integrated command
    assert fit.heading_lag_s == pytest.approx(0.16, abs=0.03)
    assert fit.heading_lag_model_s == pytest.approx(fit.heading_lag_s, abs=0.02)


def test_a_yaw_rate_that_falls_short_is_a_gain_not_a_limit():
    fit = I.identify(*_synthetic(yaw_gain=0.5, r_min=0.0))
    moving = [lv for lv in fit.turn_levels if lv.v_cmd > 0]
    assert moving and all(lv.gain == pytest.approx(0.5, abs=0.03) for lv in moving)
    assert all(not math.isfinite(lv.saturation) for lv in moving)
    assert not fit.limits["yaw_rate_max"].binding
    assert fit.yaw.rms < 0.012  # the gain is in the model


def test_the_ideal_unicycle_is_recovered_as_instant():
    # the planner's assumption: no delay, no lag, no limits (noise-free)
    fit = I.identify(*_synthetic(speed=(0.0, 0.0, math.inf, math.inf), yaw=(0.0, 0.0), r_min=0.0, noise=0.0))
    assert fit.speed.delay_s <= 0.02 and fit.speed.tau_s <= 0.02
    assert fit.yaw.delay_s <= 0.02 and fit.yaw.tau_s <= 0.02
    assert fit.turned_at_standstill is True
    assert fit.limits["rest_speed"].value == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_compiled_rms_kernels_equal_the_plain_simulation(seed):
    rng = np.random.default_rng(seed)
    t_cmd, v_cmd, w_cmd, t_odo, v_odo, w_odo = _synthetic(seed=seed, sequence=default_sequence()[:12])
    g = I.make_grid(t_cmd, v_cmd, w_cmd, t_odo, v_odo, w_odo, dt=0.02)
    mask = g.valid & (rng.random(g.n) < 0.9)
    k = 7
    d = rng.uniform(0, 0.5, k)
    tau = np.concatenate([[0.0], rng.uniform(0.01, 1.0, k - 1)])
    acc = np.concatenate([[math.inf], rng.uniform(0.1, 3.0, k - 1)])
    dec = rng.uniform(0.1, 3.0, k)
    sim = I.simulate_speed(g.u_v, g.dt, d, tau, acc, dec, 0.7, float(g.y_v[0]))
    naive = np.sqrt(((sim - g.y_v) ** 2 * mask).sum(axis=1) / mask.sum())
    np.testing.assert_allclose(I.speed_rms(g, mask, d, tau, acc, dec, 0.7), naive, rtol=1e-9, atol=1e-12)
    bound = I.yaw_limit(g.y_v, 0.6, 1.0, 0.5)
    gain = rng.uniform(0.3, 1.0, g.n)
    simw = I.simulate_yaw(g.u_w, g.dt, d, tau, bound, float(g.y_w[0]), gain)
    naive_w = np.sqrt(((simw - g.y_w) ** 2 * mask).sum(axis=1) / mask.sum())
    np.testing.assert_allclose(I.yaw_rms(g, mask, d, tau, bound, gain), naive_w, rtol=1e-9, atol=1e-12)


def test_the_grid_holds_commands_times_them_out_and_marks_gaps():
    t_cmd = np.array([0.0, 0.1, 0.2, 5.0, 5.1])
    v_cmd = np.array([0.5, 0.5, 0.5, 0.2, 0.2])
    t_odo = np.concatenate([np.arange(0.0, 2.0, 0.04), np.arange(3.0, 6.0, 0.04)])
    g = I.make_grid(t_cmd, v_cmd, np.zeros(5), t_odo, np.zeros(len(t_odo)), np.zeros(len(t_odo)), dt=0.02)
    at = {round(x, 2): i for i, x in enumerate(g.t)}
    assert g.u_v[at[1.0]] == 0.5  # held
    assert g.u_v[at[4.0]] == 0.0  # 3 s after the last setpoint: ArduPilot's GUIDED timeout
    assert g.u_v[at[5.5]] == 0.2
    assert not g.valid[at[2.5]]  # an odometry gap of 1 s
    assert not g.valid[at[1.5]]  # the command is older than 1 s
    assert g.valid[at[0.5]] and g.valid[at[5.5]]
    # a setpoint between grid points enters as the interval's mean (exact for the first-order lag)
    g2 = I.make_grid([0.0, 0.05], [0.0, 1.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0], dt=0.04)
    assert g2.u_v[1] == pytest.approx(0.0) and g2.u_v[2] == pytest.approx(0.75) and g2.u_v[3] == 1.0


def test_bad_series_give_clear_errors_and_bad_rows_are_counted():
    with pytest.raises(I.IdentifyError, match="setpoints"):
        I.identify([0.0], [0.1], [0.0], [0.0, 1.0], [0.0, 0.0], [0.0, 0.0])
    with pytest.raises(I.IdentifyError, match="odometry"):
        I.identify([0.0, 1.0], [0.1, 0.2], [0.0, 0.0], [0.0], [0.0], [0.0])
    t = np.arange(0, 20, 0.1)
    with pytest.raises(I.IdentifyError, match="never change"):
        I.identify(t, np.full(len(t), 0.3), np.zeros(len(t)), t, np.full(len(t), 0.3), np.zeros(len(t)))
    with pytest.raises(I.IdentifyError, match="different lengths"):
        I.identify(t, t[:-1], t, t, t, t)
    t_cmd, v_cmd, w_cmd, t_odo, v_odo, w_odo = _synthetic(sequence=default_sequence()[:8])
    v_odo = v_odo.copy()
    v_odo[[5, 50, 500]] = [np.nan, np.inf, -np.inf]
    fit = I.identify(t_cmd, v_cmd, w_cmd, t_odo, v_odo, w_odo)
    assert fit.dropped == 3 and math.isfinite(fit.speed.rms)


# --- the command ------------------------------------------------------------------------------


def _write_log(path, with_setpoints: bool = True) -> None:
    """A recording as ``companion run`` writes it (setpoint and pose topics), from a known model."""
    from companion.telemetry.recorder import Recorder

    t_cmd, v_cmd, w_cmd, t_odo, v_odo, w_odo = _synthetic(sequence=default_sequence()[:14], noise=0.002)
    theta = np.concatenate([[0.0], np.cumsum(0.5 * (w_odo[1:] + w_odo[:-1]) * np.diff(t_odo))])
    theta = (theta + math.pi) % (2 * math.pi) - math.pi
    rec = Recorder(path, "v1", {"kind": "synthetic"}).open()
    msgs = []
    if with_setpoints:
        for t, v, w in zip(t_cmd, v_cmd, w_cmd):
            msgs.append(("setpoint", {"t_ns": int(round(t * 1e9)), "v": v, "yaw_rate": w, "status": "ok"}))
    for t, v, th in zip(t_odo, v_odo, theta):
        msgs.append(
            (
                "pose",
                {"t_ns": int(round(t * 1e9)), "t": float(t), "x": 0.0, "y": 0.0, "theta": float(th), "v": float(v)},
            )
        )
    msgs.sort(key=lambda m: m[1]["t_ns"])
    for topic, m in msgs:
        T.validate(topic, m)
        rec.write(topic, m["t_ns"], m)
    rec.close(end={"closed_by": "service"})


def test_identify_fits_a_recording_and_writes_toml_json_and_plot(tmp_path, capsys):
    log = tmp_path / "run.mcap"
    _write_log(log)
    out = tmp_path / "out"
    rc = main(
        [
            "identify",
            str(log),
            "--toml",
            str(out / "v.toml"),
            "--json",
            str(out / "fit.json"),
            "--plot",
            str(out / "fit.png"),
        ]
    )
    assert rc == 0
    text = capsys.readouterr().out
    assert "pose topic" in text and "[vehicle]" in text
    section = tomllib.loads((out / "v.toml").read_text())["vehicle"]
    assert set(section) <= set(I.VEHICLE_KEYS) and {"speed_delay_s", "yaw_tau_s", "accel_max"} <= set(section)
    assert section["speed_delay_s"] == pytest.approx(0.2, abs=0.05)
    data = json.loads((out / "fit.json").read_text())
    assert data["vehicle_section"]["speed_delay_s"] == section["speed_delay_s"]
    assert data["lateral_speed"] == pytest.approx(0.0, abs=1e-9)  # the poses never leave the origin
    assert (out / "fit.png").stat().st_size > 10_000


def test_identify_without_setpoints_is_an_error_with_exit_2(tmp_path, capsys):
    log = tmp_path / "no-setpoints.mcap"
    _write_log(log, with_setpoints=False)
    assert main(["identify", str(log)]) == 2
    err = capsys.readouterr().err
    assert "no setpoint messages" in err and "companion identify: error:" in err
    assert main(["identify", str(tmp_path / "missing.mcap")]) == 2
    assert main(["identify"]) == 2
    assert main(["identify", str(log), "--fly", "udpout:127.0.0.1:9"]) == 2
    (tmp_path / "garbage.mcap").write_bytes(b"not an mcap at all")
    assert main(["identify", str(tmp_path / "garbage.mcap")]) == 2


def test_the_response_sequence_steps_speed_and_yaw_rate_and_ends():
    seq = default_sequence()
    assert [s.v for s in seq[:6]] == [0.0, 0.3, 0.6, 0.8, 0.2, 0.0]
    for v in (0.3, 0.6, 0.8, 0.0):
        rates = [s.yaw_rate for s in seq if s.v == v and "yaw rate" in s.name]
        assert rates == [0.4, -0.4, 0.8, 0.0]
    assert 120 <= sequence_duration(seq) <= 180
    assert command_at(seq, 0.0) is seq[0] and command_at(seq, sequence_duration(seq)) is None
    rev = default_sequence(reverse=-0.3)
    assert rev[-2].v == -0.3 and rev[-1].v == 0.0
    with pytest.raises(ValueError):
        default_sequence(reverse=0.3)


# --- the response test against the built-in SITL ------------------------------------------------


def test_the_response_test_flies_the_builtin_sitl_and_identify_reads_its_recording(tmp_path, capsys):
    from test_sitl_support import make_world

    from companion.commands.identify import read_log
    from companion.mavlink.transport import Transport
    from companion.telemetry import logreader
    from companion.telemetry.recorder import Recorder
    from sim.response_test import ResponseTestConfig, Segment, run_response_test
    from sim.sitl import SitlVehicle

    seq = (
        Segment("rest", 1.0, 0.0, 0.0),
        Segment("speed 0.4", 3.0, 0.4, 0.0),
        Segment("speed 0", 3.0, 0.0, 0.0),
        Segment("turn at standstill", 3.0, 0.0, 0.5),
        Segment("still", 2.0, 0.0, 0.0),
    )
    path = tmp_path / "response.mcap"
    holder = {}

    def open_recorder(meta):
        holder["rec"] = Recorder(path, "v1", meta).open()
        return holder["rec"]

    with SitlVehicle(world=make_world(seed=1), listen="udpin:127.0.0.1:0", speedup=4.0) as sitl:
        transport = Transport(f"udpout:127.0.0.1:{sitl.port}")
        try:
            rt = run_response_test(
                transport, ResponseTestConfig(sequence=seq, settle_s=0.5), open_recorder, console=None, max_wall_s=60
            )
        finally:
            transport.close()
            holder["rec"].close(end={"closed_by": "service"})
    assert rt.outcome == "completed", rt.statustext
    assert rt.params["ATC_ACCEL_MAX"] == pytest.approx(0.4)  # the built-in answers PARAM_REQUEST_READ
    assert "TURN_RADIUS" in rt.params_missing  # ... for the parameters it has only
    rec = logreader.read_messages(path)
    assert rec.complete
    by_topic: dict[str, list] = {}
    for m in rec.messages:
        by_topic.setdefault(m.topic, []).append(m.decode())
    assert len(by_topic["setpoint"]) >= 100 and len(by_topic["pose"]) >= 100
    for topic in ("setpoint", "pose", "log", "mavlink/in", "mavlink/out"):
        for msg in by_topic[topic][:50]:
            T.validate(topic, msg)
    statuses = {m["status"] for m in by_topic["setpoint"]}
    assert {"speed 0.4", "turn at standstill", "settle"} <= statuses
    meta = json.loads(rec.metadata["run"]["sequence"])
    assert [s["name"] for s in meta] == [s.name for s in seq]
    log = read_log(path)
    assert log["odometry"].startswith("ATTITUDE")
    fit = I.identify(
        log["t_cmd"], log["v_cmd"], log["w_cmd"], log["t_odo"], log["v_odo"], log["w_odo"], v_lat_odo=log["lat_odo"]
    )
    assert fit.lateral_speed < 0.01  # the built-in unicycle never slips
    # the built-in vehicle: the unicycle with VehicleParams' 0.4 m/s^2 and a turn on the spot
    assert fit.limits["accel_max"].value == pytest.approx(0.4, rel=0.1)
    assert fit.turned_at_standstill is True
    assert fit.standstill_yaw_rate == pytest.approx(0.5, rel=0.05)
    assert main(["identify", str(path)]) == 0
    assert "ATC_ACCEL_MAX=0.4" in capsys.readouterr().out


def test_identify_fly_runs_the_whole_sequence_then_fits_it(tmp_path, capsys):
    from test_sitl_support import make_world

    from sim.sitl import SitlVehicle

    with SitlVehicle(world=make_world(seed=2), listen="udpin:127.0.0.1:0", speedup=20.0) as sitl:
        rc = main(
            [
                "identify",
                "--fly",
                f"udpout:127.0.0.1:{sitl.port}",
                "--log-dir",
                str(tmp_path),
                "--toml",
                str(tmp_path / "v.toml"),
                "--max-wall",
                "120",
            ]
        )
    out = capsys.readouterr().out
    assert rc == 0, out[-3000:]
    assert len(list(tmp_path.glob("response-v1-*.mcap"))) == 1
    assert "completed" in out and "yes: it turned on the spot" in out
    section = tomllib.loads((tmp_path / "v.toml").read_text())["vehicle"]
    assert section["turn_radius_min"] == 0.0
    assert section["accel_max"] == pytest.approx(0.4, rel=0.1)  # VehicleParams.accel_max of the built-in
