"""The geofence and the ground station's pause, against the built-in SITL over UDP: a fence that
cuts the boundary's path stops the vehicle inside it (reported as STATUSTEXT and on the status
topic), the fence moved clear lets the lap complete, and replay --verify reproduces the run with
the fences where they came; pause stops the vehicle within its braking distance and continue
resumes; every command addressed to the companion is answered."""

from __future__ import annotations

import math

from mission_support import D0, FENCE_CLEAR, FENCE_CUT, MissionRig, fence_zones, min_clearance_to, mission_items
from pymavlink.dialects.v20 import common as m2

from companion.telemetry import logreader
from protocols import mavlink_contract as mc
from protocols import mission as pm

MARGIN = 0.5


def test_a_fence_across_the_path_stops_the_vehicle_inside_it_and_moved_clear_the_lap_completes(tmp_path):
    with MissionRig(laps=1.0, on_complete="hold", fence_margin_m=MARGIN, log_dir=tmp_path) as rig:
        gs = rig.gs
        assert gs is not None
        origin = gs.request_origin()
        gs.upload(pm.MISSION_TYPE_MISSION, mission_items(origin))
        gs.upload(pm.MISSION_TYPE_FENCE, pm.fence_items(fence_zones(origin, FENCE_CUT)))
        rig.wait(lambda: rig.service.fence_state == "loaded", 30, "the fence read")
        v_cut = rig.service.fence_version
        assert gs.set_mode(mc.MODE_AUTO) == 0 and gs.arm() == 0
        rig.wait(lambda: rig.state == "commanding", 120, "the hand-over")
        rig.wait(lambda: rig.state == "holding" and rig.companion_said("fence stop"), 240, "the stop at the fence")
        st = rig.service._state()
        assert st["failsafe"] == "fence_stop" and st["fence"]["stopped"] and st["fence"]["state"] == "loaded"
        heard = rig.companion_said("fence stop")
        assert heard and heard[0].severity == m2.MAV_SEVERITY_WARNING
        stop = rig.sitl.truth()
        laps_at_stop = rig.service.follow.laps
        assert laps_at_stop < 0.6, laps_at_stop  # it did not get round
        # no position outside the fence, and none closer to it than the margin while following
        pts = [(p[1], p[2]) for p in rig.track]
        assert min_clearance_to(FENCE_CUT, pts) >= 0.0
        following = [(p[1], p[2]) for p in rig.track if p[4] == "commanding"]
        worst = min_clearance_to(FENCE_CUT, following)
        print(f"fence cut: stopped at ({stop.x:.2f}, {stop.y:.2f}), worst clearance while following {worst:.3f} m")
        assert worst >= MARGIN - 0.01
        # the ground station moves the fence clear: the service reads it and the follow resumes
        gs.upload(pm.MISSION_TYPE_FENCE, pm.fence_items(fence_zones(origin, FENCE_CLEAR)))
        rig.wait(lambda: rig.service.fence_version > v_cut, 30, "the new fence read")
        rig.wait(lambda: rig.companion_said("lap 1 of 1 done"), 240, "the lap")
        rig.wait(lambda: rig.state == "holding" and rig.service._hold_reason == "complete", 60, "done: holding")
        truth = rig.sitl.truth()
        assert truth.collisions == 0 and truth.min_clearance >= D0
        assert min(p[3] for p in rig.track if p[4] == "commanding") >= D0
        assert min_clearance_to(FENCE_CLEAR, [(p[1], p[2]) for p in rig.track]) >= 0.0
        assert rig.companion_said("resuming the follow")
    log = next(tmp_path.glob("*.mcap"))
    statuses = [m.decode() for m in logreader.iter_messages(log, ["status"])]
    import jsonschema

    from protocols import topics as T

    for topic, msgs in (("status", statuses[:: max(1, len(statuses) // 50)]), ("fence", None)):
        schema = T.schema_for(topic)
        for msg in msgs if msgs is not None else [m.decode() for m in logreader.iter_messages(log, [topic])]:
            jsonschema.validate(msg, schema)
    assert any(s.get("fence", {}).get("stopped") and s["failsafe"] == "fence_stop" for s in statuses)
    fences = [m.decode() for m in logreader.iter_messages(log, ["fence"])]
    versions = [f["version"] for f in fences]
    assert versions == sorted(set(versions)) and len(fences) >= 2
    cut, clear = fences[-2], fences[-1]
    assert [tuple(p) for p in cut["polygons"][0]["points"]] != [tuple(p) for p in clear["polygons"][0]["points"]]
    assert max(p[0] for p in cut["polygons"][0]["points"]) < 8.1 and cut["margin_m"] == MARGIN
    assert len(list(logreader.iter_messages(log, ["scene/fence"]))) == len(fences)
    # the recorded run reproduces bit for bit, the fences applied where they were recorded
    from companion.commands.replay.verify import verify

    rep = verify(log)
    assert rep["verified"] and rep["fences"] == len(fences), rep
    # and the PNG plot draws the fence
    from companion.commands.replay.plot import plot_log

    out = plot_log(log, tmp_path / "run.png")
    assert out["fence_zones"] == 1 and (tmp_path / "run.png").stat().st_size > 10_000


def _ack_from(gs, comp: int, command: int, since: int):
    return [r for _, s, c, cmd, r in gs.acks[since:] if c == comp and cmd == command]


def test_pause_stops_within_braking_distance_continue_resumes_and_the_log_shows_both(tmp_path):
    with MissionRig(engage=True, log_dir=tmp_path) as rig:
        gs = rig.gs
        assert gs is not None
        rig.wait(lambda: rig.state == "commanding" and rig.sitl.truth().v > 0.3, 120, "following at speed")
        before = rig.sitl.truth()
        assert gs.pause() == m2.MAV_RESULT_ACCEPTED
        at = rig.sitl.truth()  # the vehicle when the ACK came back
        rig.wait(lambda: rig.sitl.truth().v < 0.005, 60, "stopped")
        stopped = rig.sitl.truth()
        travelled = math.hypot(stopped.x - at.x, stopped.y - at.y)
        v0 = max(before.v, at.v)
        braking = v0**2 / (2 * 0.4) + 2 * 0.1 * v0  # at accel_max, after up to two control periods
        print(f"pause at {v0:.2f} m/s: stopped after {travelled:.3f} m (braking distance {braking:.3f} m)")
        assert travelled <= braking + 0.01
        assert rig.state == "paused" and rig.service._state()["paused"]
        heard = rig.companion_said("paused: holding in place")
        assert heard and heard[0].severity == m2.MAV_SEVERITY_NOTICE
        t0 = rig.sitl.time_s
        rig.wait(lambda: rig.sitl.time_s > t0 + 3.0, 60, "3 s paused")
        held = rig.sitl.truth()
        assert math.hypot(held.x - stopped.x, held.y - stopped.y) < 0.005  # held in place
        assert gs.pause() == m2.MAV_RESULT_ACCEPTED  # paused already: accepted again
        assert gs.resume() == m2.MAV_RESULT_ACCEPTED
        rig.wait(lambda: rig.state == "commanding", 30, "continuing")
        rig.wait(lambda: rig.sitl.truth().progress_m > held.progress_m + 1.0, 120, "moving on")
        assert rig.companion_said("continuing")
        truth = rig.sitl.truth()
        assert truth.collisions == 0 and truth.min_clearance >= D0
        assert rig.service.stats.controller_resets == 0  # the same estimator across the pause
        # every command addressed to the companion is answered: unsupported, a bad param1
        n = len(gs.acks)
        assert gs.command(m2.MAV_CMD_DO_SET_SERVO, 1, 1500, component=191) == m2.MAV_RESULT_UNSUPPORTED
        assert gs.command(m2.MAV_CMD_DO_PAUSE_CONTINUE, 5, component=191) == m2.MAV_RESULT_DENIED
        # ArduPilot Rover has no pause of its own: the autopilot answers UNSUPPORTED
        assert gs.command(m2.MAV_CMD_DO_PAUSE_CONTINUE, 0) == m2.MAV_RESULT_UNSUPPORTED
        assert rig.state == "commanding"
        # a broadcast the companion does not handle is left to the autopilot
        gs.send(gs.out.command_long(m2.MAV_CMD_DO_SET_SERVO, 1, 1500))  # (target component 1)
        from companion.mavlink.outgoing import OutgoingFrames

        everyone = OutgoingFrames(255, 190, 1, 0, None, gs.counters)
        gs.send(everyone.command_long(m2.MAV_CMD_DO_SET_SERVO, 2, 1500))
        rig.wait(lambda: len(_ack_from(gs, 1, m2.MAV_CMD_DO_SET_SERVO, n)) >= 2, 10, "the autopilot's answers")
        assert len(_ack_from(gs, 191, m2.MAV_CMD_DO_SET_SERVO, n)) == 1  # only the one addressed to it
        assert rig.service.stats.commands_answered >= 5
    log = next(tmp_path.glob("*.mcap"))
    paused = [m.decode()["paused"] for m in logreader.iter_messages(log, ["status"]) if "paused" in m.decode()]
    assert True in paused and paused[-1] is False
    first_pause = paused.index(True)
    assert False in paused[first_pause:]  # paused, then continued
    texts = [m.decode()["message"] for m in logreader.iter_messages(log, ["log"])]
    assert "Companion: paused: holding in place" in texts and "Companion: continuing" in texts
