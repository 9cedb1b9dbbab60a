"""The simulated world: ego and target kinematics, contact detection, and the vehicle's CAN node.

Where this sits: ground truth of the closed loop. :class:`World` integrates the ego vehicle at a
fixed step (1 ms by default) and evaluates the target's scripted motion analytically; the sensor
models (:mod:`hil.sensors`) observe it, and the ego's deceleration is whatever the brake ECU
reports on the bus (or, when larger, what the PWM line's brake module gives: the runner combines
the two channels with :func:`hil.pwm_brake.combine` before :meth:`World.step`). :class:`VehicleNode` is the vehicle gateway on the CAN bus: it publishes
``VEHICLE_DYNAMICS`` every 10 ms (E2E Profile 2, packed by DBC signal name) and reads
``BRAKE_ECU_STATUS`` from its own bus object, so the loop is closed through CAN frames, not a
function call.

Road frame: x along the road, y to the left, metres; the ego's front bumper starts at x = 0, the
ego drives along y = 0. The vehicle frame of :mod:`vcas.geometry` is the road frame shifted by the
ego's position (no yaw: both cars drive parallel to the road).

Ego, per step dt with deceleration a_b >= 0 (as received, zero-order hold between frames):

    v' = max(0, v - a_b dt),   x' = x + (v + v') / 2 * dt   (exact for constant a_b, stops at 0)

Target, analytic in t (so any capture time can be evaluated exactly, latency included):

    v(t) = v0 + a * clip(t - t_a, 0, T),  T = (v_final - v0) / a
    y(t) = y0 + L * (1 - cos(pi u)) / 2,  u = clip((t - t_lc) / D, 0, 1)   (smooth lane change)

Contact: the two footprints (axis-aligned rectangles) overlap. The relative impact speed is
v_ego - v_target at the first step of contact.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import can

from dbc.e2e import E2EConfig, E2EReceiver, E2EStatus, protect
from hil.scenarios import EGO_WIDTH_M, TARGET_WIDTH_M, Scenario

__all__ = [
    "Body",
    "EgoState",
    "Relative",
    "TargetScript",
    "TargetState",
    "VehicleNode",
    "World",
    "relative",
    "target_state",
]

BRAKE_LAMP_DECEL_MPS2 = 0.3  # brake lamps light when the target decelerates harder than this
INDICATOR_HZ = 1.5  # turn indicators flash at 1-2 Hz (UN R48: 90 +- 30 flashes a minute)
INDICATOR_LEAD_S = 1.0  # a driver indicates this long before the lane change starts


@dataclass(frozen=True, slots=True)
class Body:
    """Box of a vehicle: length, width, height in metres."""

    length_m: float = 4.5
    width_m: float = 1.8
    height_m: float = 1.5


EGO_BODY = Body(width_m=EGO_WIDTH_M)
TARGET_BODY = Body(width_m=TARGET_WIDTH_M)


@dataclass(frozen=True, slots=True)
class TargetState:
    t_s: float
    x_m: float  # rear bumper, road frame
    y_m: float  # centre line, road frame
    speed_mps: float
    accel_mps2: float
    brake_lamps: bool
    # the turn indicator lamp lit at this instant: "left" (+y side), "right" or "" (blinking:
    # lit half of each 1 / INDICATOR_HZ period, from INDICATOR_LEAD_S before a lane change
    # until it ends)
    indicator: str = ""
    # the side whose indicator blinks (lit or not at this instant), "" when none does: red
    # indicators (Scenario.red_indicators) share the tail lamp, which then flashes on that side
    indicating: str = ""


@dataclass(slots=True)
class EgoState:
    x_m: float  # front bumper, road frame
    speed_mps: float
    accel_mps2: float = 0.0


@dataclass(frozen=True, slots=True)
class Relative:
    """Ground truth between ego and target at one instant."""

    gap_m: float  # target rear bumper - ego front bumper (longitudinal)
    lateral_m: float  # target centre - ego centre (+left)
    clearance_m: float  # distance between the two footprints, 0 in contact
    in_path: bool  # the footprints overlap laterally
    closing_speed_mps: float  # v_ego - v_target
    ttc_s: float | None  # gap / closing speed for an in-path target ahead that is closing


def _smooth_step(u: float) -> float:
    if u <= 0.0:
        return 0.0
    if u >= 1.0:
        return 1.0
    return 0.5 * (1.0 - math.cos(math.pi * u))


class TargetScript:
    """The scripted target of one scenario, its constants worked out once (the world asks for
    it every step): ``at(t_s)`` is :func:`target_state`."""

    __slots__ = ("v0", "a", "x0", "t_a", "v_final", "ramp", "y0", "lc_at", "lc_m", "lc_dur")

    def __init__(self, scn: Scenario) -> None:
        self.v0 = scn.target_speed_mps
        self.a = a = scn.target_accel_mps2
        self.x0 = scn.start_gap_m
        self.t_a = scn.target_accel_at_s
        self.v_final = self.ramp = 0.0
        if a != 0.0:
            if a < 0:
                v_final = max(scn.target_final_speed_kmh / 3.6, 0.0)
            else:
                v_final = scn.target_final_speed_kmh / 3.6 if scn.target_final_speed_kmh >= 0 \
                    else math.inf
            ramp = (v_final - self.v0) / a if math.isfinite(v_final) else math.inf
            self.v_final, self.ramp = v_final, max(ramp, 0.0)
        self.y0 = scn.target_start_y_m
        self.lc_at, self.lc_m = scn.lane_change_at_s, scn.lane_change_m
        self.lc_dur = scn.lane_change_duration_s

    def longitudinal(self, t_s: float) -> tuple[float, float, float]:
        """``(x_m, speed_mps, accel_mps2)`` at ``t_s``: the part of :meth:`at` a search over
        many instants needs (``hil.report.physical_limit``), without building a state."""
        v0, a, x0, t_a = self.v0, self.a, self.x0, self.t_a
        if a == 0.0 or t_s <= t_a:
            return x0 + v0 * t_s, v0, (a if a != 0.0 and t_s == t_a else 0.0)
        v_final, ramp = self.v_final, self.ramp
        tau = t_s - t_a
        x_a = x0 + v0 * t_a
        if tau < ramp:
            return x_a + v0 * tau + 0.5 * a * tau * tau, v0 + a * tau, a
        return x_a + v0 * ramp + 0.5 * a * ramp * ramp + v_final * (tau - ramp), v_final, 0.0

    def at(self, t_s: float) -> TargetState:
        x, v, acc = self.longitudinal(t_s)
        a = self.a
        if a == 0.0 or t_s <= self.t_a:
            lamps = False
        else:
            # a braked car keeps its brake lamps lit at standstill (the driver holds the brake)
            lamps = a < -BRAKE_LAMP_DECEL_MPS2 and (t_s - self.t_a < self.ramp
                                                    or self.v_final <= 0.0)
        y = self.y0
        if self.lc_at >= 0:
            y += self.lc_m * _smooth_step((t_s - self.lc_at) / self.lc_dur)
            since = t_s - (self.lc_at - INDICATOR_LEAD_S)
            if 0.0 <= since <= INDICATOR_LEAD_S + self.lc_dur:
                side = "left" if self.lc_m > 0 else "right"
                lit = side if (since * INDICATOR_HZ) % 1.0 < 0.5 else ""
                return TargetState(t_s, x, y, v, acc, lamps, lit, side)
        return TargetState(t_s, x, y, v, acc, lamps)


def target_state(scn: Scenario, t_s: float) -> TargetState:
    """The scripted target at time ``t_s`` (pure, exact)."""
    return TargetScript(scn).at(t_s)


def relative(ego: EgoState, tgt: TargetState, ego_body: Body = EGO_BODY,
             target_body: Body = TARGET_BODY) -> Relative:
    """Ground-truth geometry between the two footprints."""
    gap = tgt.x_m - ego.x_m
    dx = max(0.0, gap, (ego.x_m - ego_body.length_m) - (tgt.x_m + target_body.length_m))
    lat = tgt.y_m
    dy = max(0.0, abs(lat) - (ego_body.width_m + target_body.width_m) / 2)
    closing = ego.speed_mps - tgt.speed_mps
    in_path = dy == 0.0
    ttc = gap / closing if (in_path and gap > 0 and closing > 1e-6) else None
    return Relative(gap, lat, math.hypot(dx, dy), in_path, closing, ttc)


class World:
    """Fixed-step ground truth. ``step(dt_s, decel_mps2)`` advances the ego; the target is exact."""

    def __init__(self, scenario: Scenario, ego_body: Body = EGO_BODY,
                 target_body: Body = TARGET_BODY) -> None:
        self.scenario = scenario
        self.ego_body = ego_body
        self.target_body = target_body
        self.t_s = 0.0
        self.ego = EgoState(0.0, scenario.ego_speed_mps)
        self._script = TargetScript(scenario)
        self.target = self._script.at(0.0)
        self.collision = False
        self.collision_t_s: float | None = None
        self.impact_speed_mps: float | None = None  # relative, at first contact
        self.min_clearance_m = math.inf
        self._step_index = 0

    def relative(self) -> Relative:
        return relative(self.ego, self.target, self.ego_body, self.target_body)

    def step(self, dt_s: float, decel_mps2: float) -> float:
        """Advance by ``dt_s`` with the ego braking at ``decel_mps2`` (>= 0); return the footprint
        clearance (m, 0 in contact)."""
        ego = self.ego
        a = max(0.0, float(decel_mps2)) if ego.speed_mps > 0 else 0.0
        if a > 0 and not self.collision:
            v_new = ego.speed_mps - a * dt_s
            if v_new <= 0.0:  # stops inside the step: integrate to standstill exactly
                ego.x_m += ego.speed_mps * ego.speed_mps / (2 * a)
                v_new = 0.0
            else:
                ego.x_m += (ego.speed_mps + v_new) / 2 * dt_s
            ego.accel_mps2 = -a if v_new > 0 else 0.0
            ego.speed_mps = v_new
        elif self.collision:
            # after contact the test is over; freeze the ego against the target
            ego.speed_mps = min(ego.speed_mps, self.target.speed_mps)
            ego.x_m = min(ego.x_m + ego.speed_mps * dt_s, self.target.x_m)
            ego.accel_mps2 = 0.0
        else:
            ego.x_m += ego.speed_mps * dt_s
            ego.accel_mps2 = 0.0
        self._step_index += 1
        self.t_s = self._step_index * dt_s
        tgt = self.target = self._script.at(self.t_s)
        # footprint clearance inline (this runs every millisecond)
        eb, tb = self.ego_body, self.target_body
        dx = max(0.0, tgt.x_m - ego.x_m, (ego.x_m - eb.length_m) - (tgt.x_m + tb.length_m))
        dy = max(0.0, abs(tgt.y_m) - (eb.width_m + tb.width_m) / 2)
        clearance = math.hypot(dx, dy) if dy else dx
        if clearance < self.min_clearance_m:
            self.min_clearance_m = clearance
        if not self.collision and clearance <= 0.0:
            self.collision = True
            self.collision_t_s = self.t_s
            self.impact_speed_mps = max(0.0, ego.speed_mps - tgt.speed_mps)
        return clearance


class VehicleNode:
    """The vehicle gateway on CAN: publishes VEHICLE_DYNAMICS, reads BRAKE_ECU_STATUS.

    ``actual_decel_mps2`` is the last ACTUAL_DECEL received in a status frame whose CRC checks
    (the deceleration the brake produces, as reported on the bus). When no such frame arrives for
    ``hold_s`` the plant assumes the brake released (the worst case for avoidance).
    """

    def __init__(self, bus: can.BusABC, db, *, hold_s: float = 0.1, secoc=None) -> None:
        self.bus = bus
        # dbc.secoc_link.SecOCTransmitter (--bench secoc=true): each VEHICLE_DYNAMICS frame is
        # followed by its authenticator (and the sync pair at start and every second)
        self.secoc = secoc
        self.db = db
        self._dyn = db.get_message_by_name("VEHICLE_DYNAMICS")
        self._status = db.get_message_by_name("BRAKE_ECU_STATUS")
        self._status_id = self._status.frame_id
        self.receiver = E2EReceiver(self._status, E2EConfig(timeout_s=hold_s))
        self.hold_s = hold_s
        self._counter = 0
        self.sent = 0
        self.received_status = 0
        self.actual_decel_mps2 = 0.0
        self.ecu_state: str | None = None
        self._last_ok_s: float | None = None
        self._decoded: dict = {}
        self._frames: dict = {}

    def publish(self, now_s: float, speed_mps: float, accel_mps2: float, *,
                brake_pedal_pct: float = 0.0, accel_pedal_pct: float = 0.0) -> can.Message:
        values = (max(0.0, speed_mps * 3.6), max(-20.0, min(20.0, accel_mps2)),
                  brake_pedal_pct, accel_pedal_pct)
        # at a steady speed the same signals repeat every cycle: encode and protect them once
        # per counter value (bounded), the frames are the same bytes
        key = (values, self._counter)
        data = self._frames.get(key)
        if data is None:
            payload = self._dyn.encode({
                "CRC": 0, "COUNTER": 0, "EGO_SPEED": values[0], "EGO_ACCEL": values[1],
                "BRAKE_PEDAL": brake_pedal_pct, "ACCEL_PEDAL": accel_pedal_pct,
            }, strict=False)
            data = protect(self._dyn, payload, self._counter)
            if len(self._frames) > 4096:
                self._frames.clear()
            self._frames[key] = data
        self._counter = (self._counter + 1) % 16
        msg = can.Message(arbitration_id=self._dyn.frame_id, data=data, is_extended_id=False,
                          timestamp=now_s)
        if self.secoc is None:
            self.bus.send(msg)
        else:
            for fid, payload in self.secoc.frames(self._dyn.name, data, now_s):
                self.bus.send(msg if fid == msg.arbitration_id else can.Message(
                    arbitration_id=fid, data=payload, is_extended_id=False, timestamp=now_s))
        self.sent += 1
        return msg

    def poll(self, now_s: float) -> float:
        """Drain this node's bus; return the deceleration the plant applies now."""
        while True:
            msg = self.bus.recv(0)
            if msg is None:
                break
            if msg.arbitration_id != self._status_id or msg.is_extended_id:
                continue
            self.received_status += 1
            status = self.receiver.receive(bytes(msg.data), now_s)
            if status is E2EStatus.ERROR:
                continue
            data = bytes(msg.data)
            # frames that differ only in CRC/COUNTER carry the same signals: decode once
            key = (data[1] & 0xF0, data[2:])
            got = self._decoded.get(key)
            if got is None:
                sig = self._status.decode(data, decode_choices=False)
                state = self._status.get_signal_by_name("ECU_STATE").choices.get(
                    int(sig["ECU_STATE"]), sig["ECU_STATE"])
                got = (float(sig["ACTUAL_DECEL"]), str(state))
                if len(self._decoded) > 4096:
                    self._decoded.clear()
                self._decoded[key] = got
            self.actual_decel_mps2, self.ecu_state = got
            self._last_ok_s = now_s
        self.receiver.poll(now_s)
        if self._last_ok_s is None or now_s - self._last_ok_s > self.hold_s:
            self.actual_decel_mps2 = 0.0
        return self.actual_decel_mps2
