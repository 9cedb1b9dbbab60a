"""Run outcome: report.json (the numbers), report.png (the time series), Euro NCAP points.

Where this sits: after a run (:mod:`hil.runner`) and in the sweep (:mod:`hil.sweep`). Everything
reported about the brake request comes from frames on the bus (the recorder), the ground truth
(gap, TTC, impact speed) from the world.

Euro NCAP points per test (our reading of AEB Car-to-Car v3.0.2 as summarised in
../shared/REFERENCE.md; each test point is worth 1.0, the sweep sums them):

    relative test speed  v_rel = v_ego - v_target at the start      (CCRs: v_ego; CCRm: v_ego - 20)
    no contact                                   -> 1.00
    CCRb with contact                            -> 0    (CCRb counts avoidance only)
    v_rel <= 20 km/h with contact                -> 0    (only full avoidance counts)
    otherwise, by the relative impact speed v_imp:
        v_imp <  5 km/h -> 1.00,  < 15 -> 0.75,  < 30 -> 0.50,  < 40 -> 0.25,  else 0

False-activation cases are not scored: they report ``false_activation`` (a PARTIAL or FULL
request on the bus) instead, and ``false_warning`` (any WARN or higher REQUEST_MODE frame: the
forward collision warning is on the bus as REQUEST_MODE >= WARN, sent at once on a change, and as
VCAS_HEARTBEAT FCW_ACTIVE every 100 ms).

Warning and brake against the physical limit (:func:`physical_limit`): ``physical_limit_t_s`` is
the latest time a full brake request still avoids contact with the bench's own actuator
(firmware_sim.HydraulicParams: dead time 30 ms, first-order lag 120 ms, 10 m/s^2) and the
scripted target, found by bisection on the unbraked approach; ``physical_limit_ttc_s`` the true
TTC then; ``brake_before_limit_s`` = physical_limit_t_s - first_brake_t_s (how much earlier than
the last possible moment the first PARTIAL/FULL frame was on the bus; negative = after it);
``warning_lead_s`` = first_brake_t_s - first_warning_t_s.

E2E fields: ``e2e_errors`` = CRC errors + REPEATED + WRONGSEQUENCE frames in the trace, over every
E2E-protected message, judged from the DBC alone as an AUTOSAR Profile 2 receiver would
(:class:`hil.trace.E2ETraceCheck`: the tolerance for a counter jump grows by one per CRC-invalid
frame and per cycle without a frame); ``e2e_trace`` has the same per message, with
``lost_tolerated`` = frames missing from the bus in tolerated jumps. A corrupted frame is one
error (the next valid frame is in sequence), a dropped one none. ``vcas trace inspect`` reports
the same CRC, repeated and lost counts for every bench fault (both tolerate a counter jump of 2,
as the brake ECU does: ``max_delta_counter`` 2). ``ecu_e2e`` is the ECU's own receiver (fixed ``max_delta_counter``, no growth), which also sees
WRONGSEQUENCE after two or more consecutive losses.
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

__all__ = ["ECU_STATE_NAMES", "ECU_STATUS_STALE_CYCLES", "POINT_BANDS", "build_report",
           "ecu_state_series", "euro_ncap_points", "outcome_line", "physical_limit", "write_plot"]

#: (relative impact speed below, km/h) -> fraction of the test's points
POINT_BANDS = ((5.0, 1.0), (15.0, 0.75), (30.0, 0.5), (40.0, 0.25))
ECU_STATE_NAMES = ("INIT", "STANDBY", "ACTIVE", "TIMEOUT", "OVERRIDE", "FAULT")
MODE_NAMES = ("NONE", "WARN", "PREFILL", "PARTIAL", "FULL")


def euro_ncap_points(family: str, rel_test_speed_kmh: float, collision: bool,
                     impact_speed_kmh: float) -> float | None:
    """Fraction (0..1) of one test's points; None for cases Euro NCAP does not score."""
    if family not in ("CCRs", "CCRm", "CCRb"):
        return None
    if not collision:
        return 1.0
    if family == "CCRb" or rel_test_speed_kmh <= 20.0 + 1e-9:
        return 0.0
    for below, pts in POINT_BANDS:
        if impact_speed_kmh < below:
            return pts
    return 0.0


def _contact_if_braked_at(scn, script, t_req_s: float, dead_s: float, tau_s: float,
                          a_max: float, dt_s: float) -> bool:
    """Whether the ego of ``scn`` touches the target (``script``: its hil.world.TargetScript)
    when full braking is requested at ``t_req_s``."""
    target = script.longitudinal
    v = scn.ego_speed_mps
    x = v * t_req_s  # unbraked until the request
    t, a = t_req_s, 0.0
    t_end = t_req_s + 30.0
    t_acts = t_req_s + dead_s
    rise = 1.0 - math.exp(-dt_s / tau_s)
    while t < t_end:
        tgt_x, tgt_v, tgt_a = target(t)
        if tgt_x - x <= 0.0:
            return True
        if v <= 0.0 or (v <= tgt_v and tgt_a >= 0.0):
            return False  # stopped, or no longer closing on a target that does not slow down
        if t >= t_acts:
            a += (a_max - a) * rise
        v_new = max(0.0, v - a * dt_s)
        x += (v + v_new) / 2 * dt_s
        v = v_new
        t += dt_s
    return False


def physical_limit(scn, dead_s: float | None = None, tau_s: float | None = None,
                   a_max: float | None = None, dt_s: float = 0.001) -> tuple[float, float | None] | None:
    """(latest request time, true TTC then) that still avoids contact for an in-path scenario
    with the bench's actuator (defaults: firmware_sim.HydraulicParams); None when braking at
    t = 0 does not avoid it, or when not braking at all does (no limit)."""
    from firmware_sim.limits import HydraulicParams

    hp = HydraulicParams()
    dead_s = hp.dead_time_s if dead_s is None else dead_s
    tau_s = hp.tau_s if tau_s is None else tau_s
    a_max = hp.max_decel_mps2 if a_max is None else a_max
    if scn.lane_offset_m or scn.lane_change_m:
        return None
    from hil.world import TargetScript

    script = TargetScript(scn)  # the target's constants once, not per instant searched

    def contact(t_req_s: float) -> bool:
        return _contact_if_braked_at(scn, script, t_req_s, dead_s, tau_s, a_max, dt_s)

    hi = scn.duration_s
    if contact(0.0):
        return None
    if not contact(hi):
        return None
    lo = 0.0
    while hi - lo > 0.002:
        mid = (lo + hi) / 2
        lo, hi = (lo, mid) if contact(mid) else (mid, hi)
    tgt = script.at(lo)
    closing = scn.ego_speed_mps - tgt.speed_mps
    gap = tgt.x_m - scn.ego_speed_mps * lo
    return lo, (gap / closing if closing > 1e-6 else None)


def _r(x, nd=3):
    if x is None:
        return None
    x = float(x)
    return round(x, nd) if math.isfinite(x) else None


def _names(counts: dict[int, int], names) -> dict[str, int]:
    return {(names[k] if 0 <= k < len(names) else str(k)): v for k, v in sorted(counts.items())}


def build_report(*, scenario, opts, world, events, timeline, recorder, taps, requester, supervisor,
                 pwm, ecu, ecu_node, db, t_end_s, frames_processed, wall_s, loop_wall_s,
                 channel, sent, camera, loop_cpu_s=None, decided=True) -> dict:
    scn = scenario
    # what report.png draws beyond the report (the threshold of the confidence axis); kept off
    # report.json, whose fields stay those of the runs recorded before
    timeline.plot_brake_confidence = _brake_confidence(opts)
    gw = taps.get("gateway")
    rep = {
        **_run_fields(scn, opts, channel),
        **_outcome_fields(scn, world, events, decided),
        **_brake_fields(events, world, timeline, pwm),
        **_ecu_fields(events, ecu, db),
        "gateway_final_fault_code": supervisor.status.fault_code,
        "gateway_stats": requester.stats,
        **_bus_fields(recorder, sent, gw),
        "perception_frames": frames_processed,
        "sensor_detections": camera.sensor.detected,
        "sensor_dropouts": camera.sensor.dropped,
        "sim_time_s": _r(t_end_s),
        "wall_time_s": _r(wall_s),
        # simulated seconds per second of the closed loop (set-up and report excluded); the CPU
        # figure is what the loop costs when the machine is shared
        "realtime_factor": _r(t_end_s / loop_wall_s if loop_wall_s > 0 else None, 2),
        "realtime_factor_cpu": _r(t_end_s / loop_cpu_s if loop_cpu_s else None, 2),
        "trace": str(recorder.path),
        "trace_offset_s": _r(recorder.time_offset_s, 6),  # trace time of the run's t = 0
        "plot": None,
    }
    return rep


def _run_fields(scn, opts, channel) -> dict:
    return {
        "scenario": scn.name,
        "family": scn.family,
        "description": scn.description,
        "params": {**scn.parameters(), "start_gap_m": round(scn.start_gap_m, 3),
                   "target_start_y_m": round(scn.target_start_y_m, 3)},
        "scorer": opts.scorer,
        "sensor": opts.sensor,
        "bus": opts.bus.label if opts.bus.channel else f"virtual:{channel}",
        "faults": opts.faults.specs,
    }


def _outcome_fields(scn, world, events, decided: bool) -> dict:
    """Outcome, contact, first warning/brake and the Euro NCAP points."""
    rel_speed_kmh = scn.ego_speed_kmh - scn.target_speed_kmh
    impact = (world.impact_speed_mps or 0.0) * 3.6 if world.collision else 0.0
    brake_requested = events.brake_frames > 0
    false_activation = None if scn.expect_brake else brake_requested
    points = euro_ncap_points(scn.family, rel_speed_kmh, world.collision, impact)
    if scn.expect_brake:
        outcome = "collision" if world.collision else ("avoided" if decided else "undecided")
        if outcome == "undecided":
            points = 0.0  # still closing when the run was cut: no avoidance proven
    else:
        outcome = "false activation" if brake_requested else (
            "collision" if world.collision else "no brake request")
    fw = events.first_warning
    fb = events.first_brake
    limit = physical_limit(scn) if scn.expect_brake else None
    return {
        "outcome": outcome,
        "collision": bool(world.collision),
        "impact_speed_kmh": _r(impact, 2),
        "collision_t_s": _r(world.collision_t_s),
        # False: the ego was still closing on the target when the run was cut (overrun_max_s)
        "decided": bool(decided),
        "min_gap_m": _r(world.min_clearance_m),
        "first_warning_ttc_s": _r(fw[1]) if fw else None,
        "first_warning_t_s": _r(fw[0]) if fw else None,
        "first_brake_ttc_s": _r(fb[1]) if fb else None,
        "first_brake_t_s": _r(fb[0]) if fb else None,
        "brake_requested": brake_requested,
        "false_activation": false_activation,
        # the forward collision warning (REQUEST_MODE >= WARN on the bus, FCW_ACTIVE in the
        # heartbeat) against the first brake request and the physical limit (module docstring)
        "false_warning": None if scn.expect_brake else fw is not None,
        "warning_lead_s": _r(fb[0] - fw[0]) if (fw and fb) else None,
        "physical_limit_t_s": _r(limit[0]) if limit else None,
        "physical_limit_ttc_s": _r(limit[1]) if limit else None,
        "brake_before_limit_s": _r(limit[0] - fb[0]) if (limit and fb) else None,
        "euro_ncap_points": points,
        "euro_ncap_max_points": 1.0 if points is not None else None,
    }


def _brake_fields(events, world, timeline, pwm) -> dict:
    return {
        "max_request_mode": MODE_NAMES[events.max_mode],
        "brake_request_frames": events.brake_frames,
        "warning_frames": events.warn_frames,
        "ego_final_speed_kmh": _r(world.ego.speed_mps * 3.6, 2),
        "max_actual_decel_mps2": _r(float(np.max(timeline.arrays()["actual_decel_mps2"]))
                                    if timeline.data["t_s"] else 0.0),
        "max_pwm_duty_pct": _r(max((d for _, d in pwm.trace), default=0.0)),
    }


def _ecu_fields(events, ecu, db) -> dict:
    """What the ECU said on the bus (and, in-process, its own counters), and the heartbeats."""
    fault_codes = [str(c) for c in (db.get_message_by_name("VCAS_HEARTBEAT")
                                    .get_signal_by_name("FAULT_CODE").choices or {}).values()]
    system_states = ("INIT", "OK", "DEGRADED", "FAULT", "SHUTDOWN")
    return {
        "ecu_final_state": (ECU_STATE_NAMES[events.ecu_state]
                            if events.ecu_state is not None else None),
        "ecu_internal_final_state": ecu.state if ecu is not None else None,
        "ecu_states_seen": _names(events.ecu_states, ECU_STATE_NAMES),
        "ecu_reject_reasons_seen": _names(
            events.reject_reasons,
            [str(v) for v in db.get_message_by_name("BRAKE_ECU_STATUS")
             .get_signal_by_name("REJECT_REASON").choices.values()]),
        "ecu_counters": ecu.counters if ecu is not None else None,
        "ecu_e2e": ecu.e2e_counts if ecu is not None else None,
        "heartbeat_fault_codes_seen": _names(events.hb_faults, fault_codes),
        "heartbeat_system_states_seen": _names(events.hb_system, system_states),
        "heartbeat_flags_seen": dict(sorted(events.hb_flags.items())),
        "heartbeat_cameras_not_ok": events.hb_cams_bad,
    }


def _bus_fields(recorder, sent, gw) -> dict:
    """E2E verdicts of the trace, frames recorded vs sent per sender, the gateway tap's faults."""
    # every frame on the bus came from one of the senders we count
    recorded = {f"0x{k:03X}": v for k, v in sorted(recorder.counts.items())}
    sent_total: dict[int, int] = {}
    for per_id in sent.values():
        for aid, n in per_id.items():
            sent_total[aid] = sent_total.get(aid, 0) + n
    return {
        "e2e_errors": recorder.e2e.total_errors,
        "e2e_trace": recorder.e2e.summary(),
        "frames_recorded": recorded,
        "frames_sent": {f"0x{k:03X}": v for k, v in sorted(sent_total.items())},
        "frames_sent_by_node": {n: {f"0x{k:03X}": v for k, v in sorted(d.items())}
                                for n, d in sent.items()},
        "fault_stats": gw.fault_counts() if gw else {},
        "frames_held_at_end": gw.held if gw else 0,
        # when the gateway first *sent* PARTIAL/FULL (the moment "@brake" faults start); with a
        # fault that drops it, the first such frame on the bus comes later
        "gateway_first_brake_t_s": _r(gw.first_brake_s) if gw else None,
    }


def _brake_confidence(opts) -> float:
    policy = getattr(getattr(opts, "app_config", None), "policy", None)
    if policy is None:
        from actuation.policy import PolicyConfig

        policy = PolicyConfig()
    return float(policy.brake_confidence)


def outcome_line(rep: dict) -> str:
    """The one-paragraph outcome ``vcas hil run`` prints."""
    def first(what, label):
        # the true TTC when the frame was on the bus; one sent while not closing has none
        ttc, t = rep.get(f"first_{what}_ttc_s"), rep.get(f"first_{what}_t_s")
        if ttc is not None:
            return f"first {label} at TTC {ttc:.2f} s"
        if t is not None:
            return f"first {label} at t={t:.2f} s (no TTC)"
        return f"no {label}"

    ecu = rep["ecu_final_state"]
    ecu_text = f"ECU final state {ecu}" if ecu is not None else \
        "ECU never heard (no BRAKE_ECU_STATUS on the bus)"

    head = f"{rep['scenario']} ({rep['family']}, ego {rep['params']['ego_speed_kmh']:g} km/h, " \
           f"target {rep['params']['target_speed_kmh']:g} km/h, overlap " \
           f"{rep['params']['overlap_pct']:g} %, scorer {rep['scorer']}, sensor {rep['sensor']}" \
           + (f", faults {' '.join(rep['faults'])}" if rep["faults"] else "") + "): "
    if rep["family"] == "false-activation":
        what = ("FALSE ACTIVATION: a brake request was sent" if rep["false_activation"]
                else "no brake request (correct)") + \
               (f"; {rep['warning_frames']} warning frames" if rep["warning_frames"] else "")
    elif rep["collision"]:
        what = f"COLLISION at {rep['impact_speed_kmh']:.1f} km/h relative impact speed"
    elif not rep.get("decided", True):
        what = (f"UNDECIDED: the ego was still closing on the target ({rep['min_gap_m']:.2f} m) "
                f"when the run was cut at {rep['sim_time_s']:.1f} s")
    else:
        what = f"collision AVOIDED, ego stopped or slowed {rep['min_gap_m']:.2f} m short"
    pts = rep["euro_ncap_points"]
    not_fired = rep.get("faults_not_fired") or []
    tail = (f"; min gap {rep['min_gap_m']:.2f} m; {first('warning', 'warning')}, "
            f"{first('brake', 'brake request')}"
            + (f"; Euro NCAP points {pts:.2f}/1" if pts is not None else "")
            + f"; {ecu_text}, E2E errors in trace {rep['e2e_errors']}"
            + (f"; fault {' '.join(not_fired)} never fired (the run ended at "
               f"{rep['sim_time_s']:.2f} s)" if not_fired else "")
            + f"; {rep['sim_time_s']:.2f} s simulated in {rep['wall_time_s']:.2f} s. "
            + f"Trace: {rep['trace']}" + (f"  Plot: {rep['plot']}" if rep.get("plot") else ""))
    return head + what + tail


#: report.png draws ECU_STATE as unknown once no BRAKE_ECU_STATUS came for this many cycles
ECU_STATUS_STALE_CYCLES = 3


def ecu_state_series(t_s, sampled_state, status_t_s, stale_s: float):
    """ECU_STATE per sample time as a receiver knows it: the sampled state while a status frame
    came within ``stale_s`` before the sample, else -1 (unknown: no status yet, or none since
    ``stale_s``). ``status_t_s``: times of the status frames on the bus (sorted)."""
    t = np.asarray(t_s, dtype=float)
    out = np.asarray(sampled_state, dtype=float).copy()
    st = np.asarray(status_t_s, dtype=float)
    k = np.searchsorted(st, t + 1e-9, side="right") - 1  # last status at or before each sample
    last = np.where(k >= 0, st[np.clip(k, 0, None)] if len(st) else 0.0, -np.inf)
    out[(k < 0) | (t - last > stale_s + 1e-9)] = -1
    return out


def _status_times(rep: dict, db=None) -> list[float] | None:
    """Run times of every BRAKE_ECU_STATUS frame in the run's trace; None if it cannot be read."""
    try:
        from dbc import load_database
        from hil.trace import read_trace

        db = db or load_database()
        sid = db.get_message_by_name("BRAKE_ECU_STATUS").frame_id
        off = rep.get("trace_offset_s") or 0.0
        return sorted(m.timestamp - off for m in read_trace(rep["trace"])
                      if m.arbitration_id == sid and not m.is_error_frame)
    except Exception:  # noqa: BLE001 - the plot then shows the sampled state as it is
        return None


def _fault_starts(rep: dict) -> list[tuple[str, float]]:
    """(spec, start time) of each fault that started; @brake faults at the gateway's first brake."""
    from hil.faults import parse_faults

    try:
        plan = parse_faults(rep.get("faults") or [])
    except Exception:  # noqa: BLE001 - a report from an older run: no markers
        return []
    out = []
    for f in plan.faults:
        at = f.at_s if f.at_s is not None else rep.get("gateway_first_brake_t_s")
        if at is not None and f.spec not in (rep.get("faults_not_fired") or []):
            out.append((f.spec, float(at)))
    return out


def _legend(ax) -> None:
    # outside the axes, to the right: a legend never covers a curve
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8, borderaxespad=0.0)


def write_plot(path: str | Path, timeline, rep: dict) -> None:
    """report.png: gap, TTC, confidence with the brake threshold, REQUEST_MODE, ECU_STATE (unknown
    while no status comes), requested decel vs both brake channels (CAN's ACTUAL_DECEL, the PWM
    brake module) and what the ego got, speeds; fault starts and contact marked."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    d = timeline.arrays()
    t = d["t_s"]
    fig, axes = plt.subplots(7, 1, figsize=(11, 13.5), sharex=True,
                             gridspec_kw={"height_ratios": [1, 1, 1, 0.8, 0.8, 1, 1]})
    ax = axes[0]
    ax.plot(t, d["gap_m"], label="gap (longitudinal)")
    ax.plot(t, d["clearance_m"], "--", label="clearance (footprints)")
    ax.set_ylabel("m")
    ax = axes[1]
    ax.plot(t, d["ttc_true_s"], label="true TTC")
    ax.plot(t, d["ttc_est_s"], ".", ms=2, label="perceived TTC")
    ax.set_ylim(0, 8)
    ax.set_ylabel("s")
    ax = axes[2]
    ax.plot(t, d["confidence"], label="collision confidence")
    ax.plot(t, d["pwm_duty_pct"] / 100.0, "--", label="PWM duty / 100")
    thr = getattr(timeline, "plot_brake_confidence", None) or _brake_confidence(None)
    ax.axhline(thr, color="k", ls=":", lw=1, label=f"brake threshold {thr:.0%} (PARTIAL)")
    ax.set_ylim(-0.05, 1.05)
    ax = axes[3]
    ax.step(t, d["req_mode"], where="post", color="C0", label="REQUEST_MODE on the bus")
    ax.set_yticks(range(len(MODE_NAMES)), MODE_NAMES, fontsize=7)
    ax.set_ylim(-0.5, len(MODE_NAMES) - 0.5)
    _ecu_axis(axes[4], t, d, rep)
    ax = axes[5]
    ax.step(t, d["req_decel_mps2"], where="post", label="requested TARGET_DECEL")
    ch = rep.get("brake_channels") or {}
    mode = ch.get("pwm_brake", "none")
    ax.plot(t, d["actual_decel_mps2"], label="CAN channel: ACTUAL_DECEL (bus)")
    if mode != "none":
        ax.plot(t, d["pwm_brake_decel_mps2"], "--", color="C2",
                label=f"PWM channel: brake module ({mode})")
        ax.plot(t, d["applied_decel_mps2"], ":", color="k", lw=1.5,
                label="applied to the ego (max, tyre-capped)")
        armed = ch.get("pwm", {}).get("first_armed_t_s")
        if armed is not None and mode == "backup":
            ax.axvline(armed, color="C2", ls="-.", lw=1,
                       label=f"PWM module armed (CAN degraded) at {armed:.2f} s")
    ax.set_ylabel("m/s^2")
    ax = axes[6]
    ax.plot(t, d["ego_speed_kmh"], label="ego")
    ax.plot(t, d["target_speed_kmh"], label="target")
    ax.set_ylabel("km/h")
    ax.set_xlabel("simulated time (s)")
    _markers(axes, rep)
    for a in axes:
        a.grid(alpha=0.3)
        _legend(a)
    title = f"{rep['scenario']}: {rep['outcome']}"
    if rep["collision"]:
        title += f" at {rep['impact_speed_kmh']:.1f} km/h"
    fig.suptitle(f"{title}  (scorer {rep['scorer']}, sensor {rep['sensor']}"
                 + (f", faults {' '.join(rep['faults'])}" if rep["faults"] else "") + ")")
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def _ecu_axis(ax, t, d, rep: dict) -> None:
    """ECU_STATE on its own axis, with "unknown" below INIT while no status frame comes."""
    from dbc import load_database

    db = load_database()
    cycle_s = (db.get_message_by_name("BRAKE_ECU_STATUS").cycle_time or 10) / 1000.0
    times = _status_times(rep, db)
    state = d["ecu_state"] if times is None else \
        ecu_state_series(t, d["ecu_state"], times, ECU_STATUS_STALE_CYCLES * cycle_s)
    state = np.asarray(state, dtype=float)
    ax.step(t, np.where(state < 0, np.nan, state), where="post", color="C3",
            label="ECU_STATE on the bus")
    unknown = np.where(state < 0, -1.0, np.nan)
    ax.step(t, unknown, where="post", color="0.4", lw=3,
            label=f"unknown (no status for > {ECU_STATUS_STALE_CYCLES} cycles)")
    ax.set_yticks(range(-1, len(ECU_STATE_NAMES)), ["unknown", *ECU_STATE_NAMES], fontsize=7)
    ax.set_ylim(-1.5, len(ECU_STATE_NAMES) - 0.5)


def _markers(axes, rep: dict) -> None:
    """Fault starts (purple, dashed) and the contact (red), on every axis, labelled once."""
    for k, (spec, at) in enumerate(_fault_starts(rep)):
        for i, a in enumerate(axes):
            a.axvline(at, color="tab:purple", ls="--", lw=1.2,
                      label=f"fault {spec} from {at:.2f} s" if i == 0 else None)
    if rep.get("collision_t_s") is not None:
        for i, a in enumerate(axes):
            a.axvline(rep["collision_t_s"], color="r", alpha=0.6,
                      label=(f"contact at {rep['collision_t_s']:.2f} s, "
                             f"{rep['impact_speed_kmh']:.1f} km/h") if i == 0 else None)
    # warning, first brake request and the physical limit on the one time axis of every panel
    marks = [(rep.get("first_warning_t_s"), "orange", "--", "first warning (bus)"),
             (rep.get("first_brake_t_s"), "C3", "-", "first brake request (bus)"),
             (rep.get("physical_limit_t_s"), "k", ":", "physical limit (latest request)")]
    for tm, col, ls, lab in marks:
        if tm is not None:
            for i, a in enumerate(axes):
                a.axvline(tm, color=col, ls=ls, lw=1.2, alpha=0.9,
                          label=f"{lab} at {tm:.2f} s" if i == 0 else None)
