"""The forward collision warning on the bus: BrakeCommand.warning -> VCAS_HEARTBEAT FCW_ACTIVE
(and REQUEST_MODE WARN in VCAS_BRAKE_REQUEST), decoded by DBC signal name."""
from __future__ import annotations

from actuation.can_requester import BrakeRequester, HeartbeatState, decode_message, heartbeat_signals
from actuation.command import BrakeCommand, BrakeReason, RequestMode
from actuation.policy import BrakePolicy
from vcas.types import RiskAssessment, RiskReason

class Clock:
    def __init__(self, t=10.0):
        self.t = t

    def __call__(self):
        return self.t


def heartbeats(rx, db):
    hb_id = db.get_message_by_name("VCAS_HEARTBEAT").frame_id
    out = []
    while (m := rx.recv(0.0)) is not None:
        if m.arbitration_id == hb_id:
            out.append(decode_message(db, "VCAS_HEARTBEAT", m.data))
    return out


def test_dbc_declares_fcw_active_in_the_heartbeat(db):
    sig = db.get_message_by_name("VCAS_HEARTBEAT").get_signal_by_name("FCW_ACTIVE")
    assert sig.length == 1 and sig.choices[1] == "WARNING" and sig.comment
    assert heartbeat_signals(db, HeartbeatState(fcw_active=True))["FCW_ACTIVE"] == 1
    assert heartbeat_signals(db, HeartbeatState())["FCW_ACTIVE"] == 0


def test_heartbeat_carries_the_warning_of_the_command_in_force(db, virtual_bus_pair):
    tx, rx = virtual_bus_pair
    clock = Clock()
    req = BrakeRequester(tx, db=db, clock=clock, scheduling="manual")
    req.start()
    try:
        def run(seconds):
            for _ in range(int(round(seconds / 0.001))):
                req.tick(clock.t)
                clock.t += 0.001
            return heartbeats(rx, db)

        req.set_heartbeat(HeartbeatState(system_state="OK", cameras_ok=(True, True, True)))
        assert {h["FCW_ACTIVE"] for h in run(0.3)} == {"OFF"}
        warn = BrakeCommand(RequestMode.WARN, 0.0, 0.0, 0.45, 2.0, BrakeReason.TTC, clock.t,
                            warning=True)
        req.set_command(warn)
        hbs = run(0.3)
        assert hbs and {h["FCW_ACTIVE"] for h in hbs} == {"WARNING"}
        # a new heartbeat from the supervisor keeps the warning of the command in force
        req.set_heartbeat(HeartbeatState(system_state="DEGRADED"))
        hbs = run(0.2)
        assert {h["FCW_ACTIVE"] for h in hbs} == {"WARNING"}
        assert {h["SYSTEM_STATE"] for h in hbs} == {"DEGRADED"}
        req.set_command(BrakeCommand.release(BrakeReason.NONE, clock.t))
        assert {h["FCW_ACTIVE"] for h in run(0.2)} == {"OFF"}
    finally:
        req.stop()


def test_policy_to_bus_warning_then_brake(db, virtual_bus_pair):
    """A warning-only assessment gives REQUEST_MODE WARN and FCW_ACTIVE on the bus; stale input
    takes both back (the request at once, the 100 ms heartbeat at its next frame)."""
    tx, rx = virtual_bus_pair
    clock = Clock(0.0)
    req = BrakeRequester(tx, db=db, clock=clock, scheduling="manual")
    policy = BrakePolicy()
    req.start()
    req_id = db.get_message_by_name("VCAS_BRAKE_REQUEST").frame_id
    try:
        modes, fcw = [], []
        for k in range(600):
            t = clock.t
            if k % 33 == 0:
                fresh = k < 300
                a = RiskAssessment(0.1, 2.5, 1, RiskReason.TTC, True, t if fresh else t - 1.0,
                                   warning=True)
                req.set_command(policy.update(a, t))
            req.tick(t)
            while (m := rx.recv(0.0)) is not None:
                name = "VCAS_BRAKE_REQUEST" if m.arbitration_id == req_id else None
                if name:
                    modes.append((t, decode_message(db, name, m.data)["REQUEST_MODE"]))
                elif m.arbitration_id == db.get_message_by_name("VCAS_HEARTBEAT").frame_id:
                    fcw.append((t, decode_message(db, "VCAS_HEARTBEAT", m.data)["FCW_ACTIVE"]))
            clock.t += 0.001
        assert {m for t, m in modes if t < 0.29} == {"WARN"}
        assert {m for t, m in modes if t > 0.335} == {"NONE"}
        assert {f for t, f in fcw if 0.0 < t < 0.29} == {"WARNING"}
        assert {f for t, f in fcw if t > 0.335 + 0.1} == {"OFF"}
    finally:
        req.stop()


def test_overlay_shows_the_forward_collision_warning():
    import numpy as np

    from vcas.overlay import banner_for, draw_overlay
    from vcas.ingest import stitch

    calm = RiskAssessment(0.1, 2.6, 1, RiskReason.TTC, True, 0.0)
    warn = RiskAssessment(0.1, 2.6, 1, RiskReason.TTC, True, 0.0, warning=True)
    brake = RiskAssessment(0.7, 1.0, 1, RiskReason.TTC, True, 0.0, warning=True)
    assert banner_for(calm) is None
    assert banner_for(warn)[0] == "FORWARD COLLISION WARNING  TTC 2.6 s"
    assert banner_for(brake)[0].startswith("BRAKE")  # braking outranks the warning
    assert banner_for(RiskAssessment.invalid(0.0))[0].startswith("PERCEPTION INVALID")
    frame = stitch([np.zeros((90, 160, 3), np.uint8)] * 3, (160, 90), 0.0, 0)
    img_warn = draw_overlay(frame, risk=warn)
    img_calm = draw_overlay(frame, risk=calm)
    assert (img_warn != img_calm).any()  # the banner is drawn
