"""What a run saw, as it went: bus events (from the recorder) and the report.png series.

Where this sits: filled by the recorder's callbacks and the sampler node (:mod:`hil.nodes`),
read by :func:`hil.report.build_report` and :func:`hil.report.write_plot`.
"""
from __future__ import annotations

import math

import numpy as np

from actuation.command import RequestMode

__all__ = ["CHANGE_SIGNALS", "Events", "Timeline"]

#: signals whose every change Events keeps with its time (the report's ``state_changes``: when
#: the ECU and the gateway first said what, e.g. the fault suite's detection times), per message
CHANGE_SIGNALS = {
    "VCAS_BRAKE_REQUEST": ("REQUEST_MODE",),
    "BRAKE_ECU_STATUS": ("ECU_STATE", "REJECT_REASON", "DTC", "FOREIGN_SENDER"),
    "VCAS_HEARTBEAT": ("SYSTEM_STATE", "FAULT_CODE", "CAN_DEGRADED", "PWM_ACTIVE"),
}
MAX_CHANGES = 64  # per signal: a run's first changes, bounded (a churning REJECT_REASON)


class Events:
    """What the recorder saw on the bus, as the run goes."""

    def __init__(self) -> None:
        self.first_warning: tuple[float, float | None] | None = None  # (t, true TTC)
        self.first_brake: tuple[float, float | None] | None = None
        self.brake_frames = 0  # PARTIAL/FULL frames on the bus
        self.warn_frames = 0
        self.max_mode = 0
        self.req_mode = 0
        self.req_decel = 0.0
        self.ecu_state = None
        self.ecu_states: dict[int, int] = {}
        self.reject_reasons: dict[int, int] = {}
        self.hb_faults: dict[int, int] = {}
        self.hb_flags: dict[str, int] = {}
        self.hb_system: dict[int, int] = {}
        self.hb_cams_bad = 0
        self.last_hb = None
        self.changes: dict[str, list[tuple[float, int]]] = {}

    def _changes(self, t, sig, names) -> None:
        ch = self.changes
        for name in names:
            v = sig.get(name)
            if v is None:
                continue
            v = int(v)
            lst = ch.get(name)
            if lst is None:
                ch[name] = [(t, v)]
            elif lst[-1][1] != v and len(lst) < MAX_CHANGES:
                lst.append((t, v))

    def changes_named(self, db) -> dict[str, list[list]]:
        """``state_changes`` of the report: signal -> [[t_s, value name], ...] (DBC choices)."""
        out = {}
        for msg_name, names in CHANGE_SIGNALS.items():
            msg = db.get_message_by_name(msg_name)
            for name in names:
                if name not in self.changes:
                    continue
                choices = msg.get_signal_by_name(name).choices or {}
                out[name] = [[round(t, 4), str(choices.get(v, v))] for t, v in self.changes[name]]
        return out

    def on_request(self, t, sig, world) -> None:
        self._changes(t, sig, CHANGE_SIGNALS["VCAS_BRAKE_REQUEST"])
        mode = int(sig["REQUEST_MODE"])
        self.req_mode = mode
        self.req_decel = float(sig["TARGET_DECEL"])
        self.max_mode = max(self.max_mode, mode)
        if mode >= RequestMode.WARN:
            self.warn_frames += 1
            if self.first_warning is None:
                self.first_warning = (t, world.relative().ttc_s)
        if mode >= RequestMode.PARTIAL:
            self.brake_frames += 1
            if self.first_brake is None:
                self.first_brake = (t, world.relative().ttc_s)

    def on_status(self, t, sig) -> None:
        self._changes(t, sig, CHANGE_SIGNALS["BRAKE_ECU_STATUS"])
        st = int(sig["ECU_STATE"])
        self.ecu_state = st
        self.ecu_states[st] = self.ecu_states.get(st, 0) + 1
        rr = int(sig["REJECT_REASON"])
        self.reject_reasons[rr] = self.reject_reasons.get(rr, 0) + 1

    def on_heartbeat(self, t, sig) -> None:
        self._changes(t, sig, CHANGE_SIGNALS["VCAS_HEARTBEAT"])
        self.last_hb = sig
        fc = int(sig["FAULT_CODE"])
        self.hb_faults[fc] = self.hb_faults.get(fc, 0) + 1
        ss = int(sig["SYSTEM_STATE"])
        self.hb_system[ss] = self.hb_system.get(ss, 0) + 1
        for flag in ("PERCEPTION_STALE", "ECU_LOST", "CAN_DEGRADED", "PWM_ACTIVE", "FCW_ACTIVE"):
            if int(sig[flag]):
                self.hb_flags[flag] = self.hb_flags.get(flag, 0) + 1
        if not (int(sig["CAM_LEFT_OK"]) and int(sig["CAM_CENTER_OK"]) and int(sig["CAM_RIGHT_OK"])):
            self.hb_cams_bad += 1


class Timeline:
    """Samples for report.png (every sample_period_s)."""

    KEYS = ("t_s", "gap_m", "clearance_m", "ttc_true_s", "ttc_est_s", "confidence", "req_mode",
            "req_decel_mps2", "actual_decel_mps2", "ego_speed_kmh", "target_speed_kmh",
            "pwm_duty_pct", "ecu_state", "pwm_brake_decel_mps2", "applied_decel_mps2")

    def __init__(self) -> None:
        self.data = {k: [] for k in self.KEYS}

    def sample(self, t, world, risk, events, decel, duty, info, pwm_decel=0.0,
               applied=None) -> None:
        """``decel``: the CAN channel (ACTUAL_DECEL read from the bus); ``pwm_decel``: the PWM
        brake module; ``applied``: what the ego gets from both (default: ``decel``)."""
        rel = world.relative()
        d = self.data
        d["t_s"].append(t)
        d["gap_m"].append(rel.gap_m)
        d["clearance_m"].append(rel.clearance_m)
        d["ttc_true_s"].append(rel.ttc_s if rel.ttc_s is not None else math.nan)
        d["ttc_est_s"].append(risk.ttc_s if (risk is not None and risk.ttc_s is not None)
                              else math.nan)
        d["confidence"].append(risk.confidence if risk is not None else 0.0)
        d["req_mode"].append(events.req_mode)
        d["req_decel_mps2"].append(events.req_decel)
        d["actual_decel_mps2"].append(decel)
        d["ego_speed_kmh"].append(world.ego.speed_mps * 3.6)
        d["target_speed_kmh"].append(world.target.speed_mps * 3.6)
        d["pwm_duty_pct"].append(duty)
        d["ecu_state"].append(events.ecu_state if events.ecu_state is not None else -1)
        d["pwm_brake_decel_mps2"].append(pwm_decel)
        d["applied_decel_mps2"].append(decel if applied is None else applied)

    def sample_final(self, t, world, risk, events, decel, duty, info, pwm_decel=0.0,
                     applied=None) -> None:
        """The last sample, at the end of the recording (replaces one taken at the same time, so
        the series end with the frames recorded last)."""
        d = self.data
        while d["t_s"] and d["t_s"][-1] >= t - 1e-9:
            for v in d.values():
                v.pop()
        self.sample(t, world, risk, events, decel, duty, info, pwm_decel, applied)

    def arrays(self) -> dict[str, np.ndarray]:
        return {k: np.asarray(v, dtype=float) for k, v in self.data.items()}
