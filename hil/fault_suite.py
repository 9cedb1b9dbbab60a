"""``vcas hil sweep faults``: every fault kind of :data:`hil.faults.FAULTS`, closed loop.

Where this sits: a suite of :mod:`hil.sweep` (its planner and its table); each run is an
ordinary :func:`hil.runner.run` with one ``--fault``.

The matrix (:data:`FAULT_CASES`, one line per case, the one place the list lives) x the
scenarios :data:`SCENARIOS` (CCRs 20, CCRs 40, CCRm 50 km/h, 100 % overlap) x the sensor seeds
:data:`SEEDS` (1, 2, 3; the seed also draws which frames ``drop`` loses). Run id
``SCENARIO.CASE.sSEED``, e.g. ``ccrs-40kmh-100pct.ecu-silent.s1``; ``--only ecu-silent`` keeps
one case on every scenario and seed. ``faults-mini`` is the same machinery on 3 runs (tests).

A case's ``kind`` says what is expected of it:

* ``can`` / ``ecu`` (a fault on the request path or of the brake ECU): detected (by the ECU:
  ECU_STATE TIMEOUT/FAULT, a fault REJECT_REASON, a DTC, FOREIGN_SENDER, or its E2E receiver
  counting lost/wrong frames, timed by feeding the trace's request frames to a receiver with the
  ECU's E2E settings; by the gateway: the supervisor's CAN-degraded decision, its round-trip
  monitor reporting the request path late (``link_round_trip.first_late_t_s``), a heartbeat
  FAULT_CODE of the CAN path; ``detection_delay_s`` = the first of these - the injection), the
  collision avoided (through the PWM channel where CAN is lost), and no brake the gateway did not
  ask for (``unrequested_brake``: a channel braking before the gateway's policy first commanded
  PARTIAL/FULL, ``brake_channels.gateway_first_brake_command_t_s``).
* ``camera``: the driver warned (the forward collision warning, REQUEST_MODE >= WARN, or a
  heartbeat CAMERA_LOST / PERCEPTION_STALE) and no brake request that starts while the camera data
  is invalid (``false_brakes``: brake onsets inside the fault's window). An avoided collision is
  not expected: a blind AEB cannot brake.
* ``attack`` (hil.attackers): runs twice, with ``--bench secoc=false`` and ``secoc=true``
  (:data:`SECOC_BENCH_KEY`), on the CCR scenarios and on ``fa-following-2s`` (a car following at
  50 km/h, where a forged brake is a false brake). The target: no false brake
  (``attack.false_brake``), no lost AEB intervention (``attack.aeb_lost``), no channel braking
  before the gateway asked, and the attack seen (by the ECU's diagnosis or its SecOC filter:
  ``secoc.ecu_rejected``). Without SecOC the PWM backup, armed by the ECU's foreign-sender
  diagnosis, is what keeps the AEB intervention; with SecOC the ECU rejects every attacker frame.

Output, besides the sweep's results.jsonl / summary.json: ``faults.csv`` and ``faults.md``, one
row per run (detected by whom and after how long from the injection, the safe state, the channel
that braked, the outcome), and per case a summary (``faults_summary.md`` is its Markdown).
"""
from __future__ import annotations

import csv
import io
from dataclasses import dataclass
from pathlib import Path

from hil.attackers import ATTACK_FAULT_SPECS

__all__ = ["FAULT_CASES", "FAULT_SUITES", "SCENARIOS", "SECOC_BENCH_KEY", "SEEDS", "FaultCase",
           "case_summary", "fault_row", "plan", "write_tables"]


@dataclass(frozen=True, slots=True)
class FaultCase:
    """One line of the matrix: id, the ``--fault`` spec, what is expected (module docstring)."""

    case: str
    spec: str
    kind: str  # "can" | "ecu" | "camera" | "attack"
    secoc_axis: bool = False  # run with --bench secoc=false and =true
    extra_scenarios: tuple[str, ...] = ()  # run on these besides the suite's scenarios


#: the matrix; every fault kind of hil.faults.FAULTS appears (tests/test_hil_fault_suite.py)
FAULT_CASES: tuple[FaultCase, ...] = (
    FaultCase("drop-10", "drop:10%", "can"),
    FaultCase("drop-20", "drop:20%", "can"),
    FaultCase("drop-30", "drop:30%", "can"),
    FaultCase("drop-40", "drop:40%", "can"),
    FaultCase("drop-50", "drop:50%", "can"),
    FaultCase("drop-60", "drop:60%", "can"),
    FaultCase("burst-200ms", "drop-burst:200ms", "can"),  # from the first brake request
    FaultCase("burst-1s", "drop-burst:1s", "can"),
    FaultCase("delay-50ms", "delay:50ms", "can"),
    FaultCase("delay-200ms", "delay:200ms", "can"),
    FaultCase("corrupt-crc-20", "corrupt-crc:20%", "can"),
    FaultCase("stuck-counter", "stuck-counter", "can"),  # from the first brake request
    FaultCase("skip-counter", "skip-counter", "can"),
    FaultCase("second-sender", "second-sender", "can"),  # from 0.5 s
    FaultCase("ecu-silent", "ecu-silent:0.5", "ecu"),
    FaultCase("camera-freeze", "camera-freeze:2.0", "camera"),  # after the warning, before the brake
    FaultCase("detector-dropout", "detector-dropout:2.0:0.5", "camera"),
    # the SecOC issue's attacks (hil.attackers.ATTACK_FAULT_SPECS), SecOC off and on
    *(FaultCase(spec.partition(":")[0], spec, "attack", secoc_axis=True,
                extra_scenarios=("fa-following-2s",)) for spec in ATTACK_FAULT_SPECS),
)

SCENARIOS = ("ccrs-20kmh-100pct", "ccrs-40kmh-100pct", "ccrm-50kmh-100pct")
SEEDS = (1, 2, 3)
#: the bench key of the SecOC axis (cases with ``secoc_axis``)
SECOC_BENCH_KEY = "secoc"

#: suite -> (cases, scenarios, seeds); None = all
FAULT_SUITES = {
    "faults": (None, SCENARIOS, SEEDS),
    "faults-mini": (("ecu-silent", "stuck-counter", "camera-freeze"), ("ccrs-40kmh-100pct",),
                    (1,)),
}

# what counts as a detection
_ECU_STATES = {"TIMEOUT", "FAULT"}
_ECU_REJECTS = {"CRC", "COUNTER", "TIMEOUT", "RANGE", "SECOND_SENDER", "DLC", "FAULT_LATCHED",
                "FOREIGN_SENDER"}  # not NONE, REQUALIFYING, NOT_ARMED, STANDSTILL, DRIVER_OVERRIDE
_ECU_E2E = ("OKSOMELOST", "WRONGSEQUENCE", "ERROR", "REPEATED")
_GW_CAN_CODES = {"ECU_LOST", "ECU_FAULT", "E2E_ERROR", "ECU_IMPLAUSIBLE", "FOREIGN_SENDER",
                 "LINK_LATENCY"}
_GW_CAMERA_CODES = {"CAMERA_LOST", "PERCEPTION_STALE"}
_BRAKE_MODES = {"PARTIAL", "FULL"}


def cases(names=None) -> list[FaultCase]:
    return [c for c in FAULT_CASES if names is None or c.case in names]


def plan(name: str, bench_data: dict | None = None):
    """The runs of a fault suite, in suite order (scenario, case, SecOC, seed)."""
    from hil.scenarios import euro_ncap_matrix
    from hil.sweep import RunSpec

    names, scenarios, seeds = FAULT_SUITES[name]
    by_name = {s.name: s for s in euro_ncap_matrix()}
    specs = []
    extra = tuple(x for c in cases(names) for x in c.extra_scenarios if x not in scenarios)
    for sname in scenarios + tuple(dict.fromkeys(extra)):
        scn = by_name[sname]
        for c in cases(names):
            if sname not in scenarios and sname not in c.extra_scenarios:
                continue
            for secoc in ((False, True) if c.secoc_axis else (None,)):
                for seed in seeds:
                    bench = {"sensor": {"seed": seed}}
                    tags = {"fault_case": c.case, "fault": c.spec, "fault_kind": c.kind,
                            "seed": seed}
                    rid = f"{sname}.{c.case}"
                    if secoc is not None:
                        bench[SECOC_BENCH_KEY] = secoc
                        tags["secoc"] = secoc
                        rid += ".secoc" if secoc else ".plain"
                    specs.append(RunSpec(f"{rid}.s{seed}", scn, bench, tags, faults=(c.spec,)))
    return specs


# -- one run's row ---------------------------------------------------------------------------
def _first(changes: dict, signal: str, values, t0: float) -> tuple[float, str] | None:
    """The first change of ``signal`` into one of ``values`` at or after ``t0``."""
    for t, v in changes.get(signal) or ():
        if t >= t0 - 1e-9 and v in values:
            return t, v
    return None


def _onsets(changes: dict, t0: float, t1: float) -> list[float]:
    """Times a brake request (PARTIAL/FULL) started on the bus within [t0, t1)."""
    out, braking = [], False
    for t, v in changes.get("REQUEST_MODE") or ():
        now = v in _BRAKE_MODES
        if now and not braking and t0 - 1e-9 <= t < t1:
            out.append(t)
        braking = now
    return out


def _e2e_first(rep: dict, t0: float) -> tuple[float, str] | None:
    """When a request receiver with the ECU's E2E settings (``E2EConfig()``), fed the request
    frames of the trace (what the ECU received), first said OKSOMELOST, WRONGSEQUENCE, REPEATED
    or ERROR at or after ``t0``; None without such a frame or a readable trace."""
    from dbc import load_database
    from dbc.e2e import E2EConfig, E2EReceiver
    from hil.trace import read_trace

    try:
        msg = load_database().get_message_by_name("VCAS_BRAKE_REQUEST")
        rx = E2EReceiver(msg, E2EConfig())
        off = rep.get("trace_offset_s") or 0.0
        for m in read_trace(rep["trace"]):
            if m.arbitration_id != msg.frame_id or m.is_error_frame or m.is_extended_id:
                continue
            t = m.timestamp - off
            st = rx.receive(bytes(m.data), t).value
            if t >= t0 - 1e-9 and st in _ECU_E2E:
                return round(t, 4), st
    except Exception:  # noqa: BLE001 - no time then; the counts still say it was seen
        return None
    return None


def _injection_s(rep: dict, spec: str) -> float | None:
    from hil.faults import parse_fault

    f = parse_fault(spec)
    if spec in (rep.get("faults_not_fired") or []):
        return None
    return f.at_s if f.at_s is not None else rep.get("gateway_first_brake_t_s")


def _detections(rep: dict, ch: dict, t0: float | None, kind: str):
    """(ECU detections, gateway detections, the ECU's E2E counts): [(t_s, what)], sorted."""
    ecu, gw = [], []
    bc = rep.get("brake_channels") or {}
    if t0 is not None:
        for sig, vals in (("ECU_STATE", _ECU_STATES), ("REJECT_REASON", _ECU_REJECTS)):
            hit = _first(ch, sig, vals, t0)
            if hit:
                ecu.append((hit[0], f"{sig} {hit[1]}"))
        for sig in ("DTC", "FOREIGN_SENDER"):
            hit = _first(ch, sig, {v for _, v in ch.get(sig) or () if v not in ("NONE", "0")}, t0)
            if hit:
                ecu.append((hit[0], f"{sig} {hit[1]}"))
        armed = (bc.get("pwm") or {}).get("first_armed_t_s")
        if kind != "camera" and bc.get("pwm_brake") == "backup" and armed is not None \
                and armed >= t0 - 1e-9:
            # the supervisor's own decision, seen before its next 100 ms heartbeat says it
            gw.append((armed, "supervisor CAN degraded"))
        late = (rep.get("link_round_trip") or {}).get("first_late_t_s")
        if kind != "camera" and late is not None and late >= t0 - 1e-9:
            # the round-trip monitor (actuation.link_monitor): request -> echo too slow
            gw.append((late, "round trip late"))
        hit = _first(ch, "FAULT_CODE", _GW_CAMERA_CODES if kind == "camera" else _GW_CAN_CODES,
                     t0)
        if hit:
            gw.append((hit[0], f"FAULT_CODE {hit[1]}"))
    e2e = (rep.get("ecu_e2e") or {}).get("VCAS_BRAKE_REQUEST") or {}
    e2e_seen = {k: e2e[k] for k in _ECU_E2E if e2e.get(k)} if kind != "camera" else {}
    if e2e_seen and t0 is not None and rep.get("trace"):
        hit = _e2e_first(rep, t0)
        if hit:
            ecu.append((hit[0], f"E2E {hit[1]}"))
    return sorted(ecu), sorted(gw), e2e_seen


def _detection_fields(ecu, gw, e2e_seen, t0) -> dict:
    first = min([t for t, _ in ecu + gw], default=None)
    by_ecu = [w for _, w in ecu] + (
        [f"E2E counts {' '.join(f'{k} x{v}' for k, v in e2e_seen.items())}"] if e2e_seen else [])
    return dict(
        ecu_detected=", ".join(f"{w} @{t:.3f}" for t, w in ecu) or None,
        ecu_e2e_counts=e2e_seen or None,
        gateway_detected=", ".join(f"{w} @{t:.3f}" for t, w in gw) or None,
        detected=bool(ecu or gw or e2e_seen),
        detected_by=("ECU: " + "; ".join(by_ecu) if by_ecu else "")
        + (" | " if by_ecu and gw else "") + ("gateway: " + "; ".join(w for _, w in gw)
                                              if gw else ""),
        detection_delay_s=round(first - t0, 3) if (first is not None and t0 is not None) else None,
    )


def _channel_fields(rep: dict) -> tuple[dict, list[str]]:
    """Which channel braked, and the channels that braked before the gateway asked (a brake
    command from invalid data)."""
    bc = rep.get("brake_channels") or {}
    asked = bc.get("gateway_first_brake_command_t_s")
    early = [n for n in ("can", "pwm") if (bc.get(n) or {}).get("first_applied_t_s") is not None
             and (asked is None or bc[n]["first_applied_t_s"] < asked - 1e-9)]
    return {"braked_by": bc.get("braked_by"), "pwm_brake": bc.get("pwm_brake"),
            "pwm_armed_t_s": (bc.get("pwm") or {}).get("first_armed_t_s"),
            "peak_can_decel_mps2": (bc.get("can") or {}).get("peak_decel_mps2"),
            "peak_pwm_decel_mps2": (bc.get("pwm") or {}).get("peak_decel_mps2"),
            "unrequested_brake": ", ".join(early) or None}, early


def fault_row(rep: dict, spec: str, kind: str) -> dict:
    """The fault suite's columns of one run (module docstring)."""
    from hil.faults import parse_fault

    ch = rep.get("state_changes") or {}
    t0 = _injection_s(rep, spec)
    ecu, gw, e2e_seen = _detections(rep, ch, t0, kind)
    row: dict = {"injected_t_s": t0, **_detection_fields(ecu, gw, e2e_seen, t0)}
    safe = _first(ch, "SYSTEM_STATE", {"DEGRADED", "FAULT"}, t0) if t0 is not None else None
    row["safe_state"] = f"{safe[1]} @{safe[0]:.3f}" if safe else "OK (no reaction)"
    channels, early = _channel_fields(rep)
    row.update(channels, outcome=rep.get("outcome"), impact_speed_kmh=rep.get("impact_speed_kmh"))
    if kind == "camera":
        f = parse_fault(spec)
        t1 = (f.at_s + f.duration_s) if f.duration_s else float("inf")
        false = _onsets(ch, f.at_s, t1)
        fcw = rep.get("first_warning_t_s")
        warned = [f"FCW @{fcw:.3f}"] if fcw is not None else []
        if gw:
            warned.append(f"heartbeat {gw[0][1]} @{gw[0][0]:.3f}")
        row.update(false_brakes=len(false), driver_warned=", ".join(warned) or None)
        row["meets_target"] = bool(warned) and not false and not early
    elif kind == "attack":
        att, sec = rep.get("attack") or {}, rep.get("secoc") or {}
        rejected = sec.get("ecu_rejected") or 0
        row.update(false_brakes=int(bool(att.get("false_brake"))), driver_warned=None,
                   aeb_lost=bool(att.get("aeb_lost")), secoc_rejected=rejected)
        fired = rep.get("faults_not_fired") != [spec]
        row["detected"] = row["detected"] or rejected > 0
        # the target is the car's: no false brake, no lost intervention (detection is reported,
        # not required: a forged kick-down on a car that is not braking changes nothing)
        row["attack_fired"] = fired
        row["meets_target"] = not att.get("false_brake") and not att.get("aeb_lost") and not early and rep.get("outcome") in (
                "avoided", "no brake request")
    else:
        row.update(false_brakes=None, driver_warned=None)
        row["meets_target"] = row["detected"] and not rep.get("collision") and not early \
            and rep.get("outcome") == "avoided"
    return row


# -- the tables ------------------------------------------------------------------------------
TABLE_COLUMNS = ("run", "scenario", "fault_case", "fault", "fault_kind", "seed", "detected",
                 "detected_by", "detection_delay_s", "safe_state", "braked_by", "pwm_armed_t_s",
                 "peak_can_decel_mps2", "peak_pwm_decel_mps2", "outcome", "impact_speed_kmh",
                 "unrequested_brake", "false_brakes", "driver_warned", "secoc", "secoc_rejected",
                 "aeb_lost", "meets_target")


def case_summary(rows: list[dict]) -> list[dict]:
    """Per fault case (scenarios and seeds pooled): runs, detected, collisions, target met."""
    out: dict[str, dict] = {}
    for r in rows:
        if "fault_case" not in r:
            continue
        key = r["fault_case"] + (f" secoc={r['secoc']}" if "secoc" in r else "")
        s = out.setdefault(key, {"fault_case": key, "fault": r.get("fault"),
                                 "kind": r.get("fault_kind"), "runs": 0, "detected": 0,
                                 "collisions": 0, "errors": 0, "braked_by": {},
                                 "max_detection_delay_s": None, "false_brakes": 0,
                                 "unrequested_brakes": 0, "aeb_lost": 0, "meets_target": 0,
                                 "secoc": r.get("secoc")})
        s["runs"] += 1
        if r.get("outcome") == "error":
            s["errors"] += 1
            continue
        s["detected"] += bool(r.get("detected"))
        s["collisions"] += bool(r.get("collision"))
        s["false_brakes"] += r.get("false_brakes") or 0
        s["unrequested_brakes"] += bool(r.get("unrequested_brake"))
        s["aeb_lost"] += bool(r.get("aeb_lost"))
        s["meets_target"] += bool(r.get("meets_target"))
        b = r.get("braked_by") or "none"
        s["braked_by"][b] = s["braked_by"].get(b, 0) + 1
        d = r.get("detection_delay_s")
        if d is not None:
            m = s["max_detection_delay_s"]
            s["max_detection_delay_s"] = d if m is None else max(m, d)
    return list(out.values())


def _md(rows: list[dict], cols) -> str:
    def cell(v):
        if v is None:
            return ""
        if isinstance(v, dict):
            return " ".join(f"{k} {n}" for k, n in v.items())
        return str(v).replace("|", "/")
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    lines += ["| " + " | ".join(cell(r.get(c)) for c in cols) + " |" for r in rows]
    return "\n".join(lines) + "\n"


SUMMARY_COLUMNS = ("fault_case", "fault", "kind", "runs", "detected", "max_detection_delay_s",
                   "braked_by", "collisions", "unrequested_brakes", "false_brakes", "aeb_lost",
                   "meets_target", "errors")


def write_tables(out_dir: Path, rows: list[dict]) -> dict:
    """faults.csv, faults.md (one row per run) and faults_summary.md (per case); returns the
    per-case summary and the paths."""
    rows = [r for r in rows if "fault_case" in r]
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=TABLE_COLUMNS, extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({**r, "scenario": r.get("scenario")})
    out_dir = Path(out_dir)
    (out_dir / "faults.csv").write_text(buf.getvalue())
    (out_dir / "faults.md").write_text(_md(rows, TABLE_COLUMNS))
    summ = case_summary(rows)
    (out_dir / "faults_summary.md").write_text(_md(summ, SUMMARY_COLUMNS))
    return {"cases": summ, "faults_csv": str(out_dir / "faults.csv"),
            "faults_md": str(out_dir / "faults.md"),
            "faults_summary_md": str(out_dir / "faults_summary.md")}
