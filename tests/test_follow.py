"""The follow's bookkeeping (companion.mavlink.follow): laps from the heading, completion, and the
stop at the fence."""

from __future__ import annotations

import math

from companion.mavlink.follow import FenceStop, Follow, LapCounter, NotFollowing


def test_one_turn_of_the_heading_is_one_lap_and_a_turn_back_cancels_it():
    c = LapCounter()
    c.start()
    for k in range(0, 361, 5):
        c.add(math.radians(k) - math.pi)  # wraps through +-pi on the way
    assert math.isclose(c.laps, 1.0, abs_tol=1e-9)
    for k in range(360, -1, -5):
        c.add(math.radians(k) - math.pi)
    assert math.isclose(c.laps, 0.0, abs_tol=1e-9)
    c.add(float("nan"))  # ignored
    assert math.isclose(c.laps, 0.0, abs_tol=1e-9)


def test_the_follow_completes_at_its_laps_and_a_gap_does_not_count_as_following():
    f = Follow(laps=1.0)
    f.start()
    t, done = 0.0, []
    for k in range(0, 400):
        t += 0.1
        rep = f.step(t, math.radians(k) - math.pi)
        if rep.complete:
            done.append((k, rep.complete, rep.lap_done))
    assert done and done[0][0] == 360 and done[0][1] == "1 lap"
    g = Follow(duration_s=5.0)
    g.start()
    g.step(0.0, 0.0)
    g.step(100.0, 0.0)  # a 100 s gap counts as at most 1 s
    assert g.following_s == 1.0 and not g.done


def _stand(fs: FenceStop, speeds: list[float], dt: float = 0.1, limited: bool = True) -> list[bool]:
    return [fs.step(k * dt, v, limited) for k, v in enumerate(speeds)]


def test_a_fence_stop_needs_the_vehicle_at_rest_at_every_step_for_stop_s():
    fs = FenceStop(stop_s=2.0, rest_mps=0.05)
    out = _stand(fs, [0.01] * 25)
    assert not any(out[:20]) and all(out[20:])


def test_rolling_on_after_a_moment_at_rest_starts_the_count_again():
    # 0.5 s at rest, then 2.5 s rolling at 0.3 m/s while the fence still limits the plan (the
    # ArduRover overshoot seen on ArduPilot's SITL), then at rest: the stop comes 2 s after the roll.
    fs = FenceStop(stop_s=2.0, rest_mps=0.05)
    speeds = [0.02] * 5 + [0.3] * 25 + [0.02] * 25
    out = _stand(fs, speeds)
    first = out.index(True)
    assert first == 30 + 20


def test_free_of_the_fence_or_an_unknown_speed_is_not_a_stop():
    fs = FenceStop(stop_s=1.0)
    assert not any(_stand(fs, [0.0] * 30, limited=False))
    fs = FenceStop(stop_s=1.0)
    assert not any(_stand(fs, [float("nan")] * 30))


def _drive(rw: NotFollowing, speeds: list[float], cmds: list[float], turn: float = 0.0, w_cmd: float = 0.0):
    """Straight east at ``speeds`` (heading turning at ``turn`` rad/s), 10 Hz, commanded ``cmds``."""
    x, th, out = 0.0, 0.0, []
    for k, (v, c) in enumerate(zip(speeds, cmds)):
        out.append(rw.step(k * 0.1, x, 0.0, th, c, w_cmd))
        x += v * 0.1
        th = (th + turn * 0.1 + math.pi) % (2 * math.pi) - math.pi
    return out


def test_a_vehicle_four_times_faster_than_commanded_is_not_following_once_the_window_is_ours():
    rw = NotFollowing(v_limit=0.8, hold_s=1.0, margin_mps=0.5)
    out = _drive(rw, [2.09] * 25, [0.52] * 25)  # ArduPilot's skid Rover without its output mapping
    assert out.index(True) == 20 and rw.what == "speed"  # 2 s: the window of commands is the engagement's
    assert math.isclose(rw.speed, 2.09) and rw.commanded == 0.52


def test_a_vehicle_spinning_in_place_against_a_gentle_turn_is_not_following():
    rw = NotFollowing(v_limit=0.8, hold_s=1.0, margin_rps=1.0)
    out = _drive(rw, [0.0] * 30, [0.04] * 30, turn=6.0, w_cmd=0.8)  # spins through +-pi many times
    assert out.index(True) == 20 and rw.what == "turn" and math.isclose(rw.turn_rate, 6.0, rel_tol=1e-6)


def test_lag_braking_a_pose_glitch_and_a_moment_of_overshoot_are_not_flagged():
    rw = NotFollowing(v_limit=0.8, hold_s=1.0, margin_mps=0.5)
    # commanded 0.8 then 0: the vehicle brakes over 1.5 s (the command is still in the 2 s window)
    meas = [max(0.8 - 0.05 * k, 0.0) for k in range(40)]
    assert not any(_drive(rw, meas, [0.8] + [0.0] * 39))
    rw.reset()
    # handed over at a mission's 1 m/s, commanded from rest: braking at 1 m/s/s takes the first second
    assert not any(_drive(rw, [max(1.0 - 0.1 * k, 0.0) for k in range(40)], [0.04] * 40))
    rw.reset()
    assert not any(_drive(rw, [0.3] * 20 + [1.5] * 4 + [0.3] * 30, [0.3] * 54))  # 0.4 s at 1.5 m/s: 0.48 m extra
    rw.reset()
    x, out = 0.0, []
    for k in range(40):  # a 0.4 m jump of the pose while driving as commanded
        out.append(rw.step(k * 0.1, x + (0.4 if k >= 20 else 0.0), 0.0, 0.0, 0.5, 0.0))
        x += 0.05
    assert not any(out)
    rw.reset()
    assert not any(rw.step(k * 0.1, float("nan"), 0.0, 0.0, 0.1, 0.0) for k in range(20))


def test_faster_than_the_planner_s_v_max_is_not_following_even_when_commanded():
    rw = NotFollowing(v_limit=0.8, hold_s=0.5, margin_mps=0.5)
    assert any(_drive(rw, [1.4] * 30, [1.2] * 30))  # 1.4 < 1.2 + 0.5, but > 0.8 + 0.5
