"""Fault injection: parsing, the TapBus proxy on its own, and every fault closed-loop with its
documented safe reaction, checked on the recorded trace. After every run the trace must hold
exactly the frames every sender put on the bus."""
from __future__ import annotations

from dataclasses import replace

import can
import pytest
from cantools.autosar import compute_profile2_crc
from conftest import drain

from firmware_sim.limits import EcuLimits
from hil.faults import FaultError, TapBus, parse_fault, parse_faults
from hil.report import outcome_line
from hil.runner import RunOptions, run
from hil.scenarios import apply_overrides, get_scenario
from hil.trace import E2ETraceCheck, read_trace
from vcas.cli import main
from vcas.tracetool import inspect_trace, load_dbcs

# -- parsing ----------------------------------------------------------------------------------
@pytest.mark.parametrize("spec, name, share, duration, at", [
    ("drop:30%", "drop", 0.3, 0.0, 0.0), ("drop:30", "drop", 0.3, 0.0, 0.0),
    ("drop:5%@1.5", "drop", 0.05, 0.0, 1.5),
    ("drop-burst:200ms", "drop-burst", 0.0, 0.2, None), ("drop-burst:0.5s@2", "drop-burst", 0.0, 0.5, 2.0),
    ("delay:50ms", "delay", 0.0, 0.05, 0.0), ("corrupt-crc:10%", "corrupt-crc", 0.1, 0.0, 0.0),
    ("stuck-counter", "stuck-counter", 0.0, 0.0, None), ("skip-counter@1", "skip-counter", 0.0, 0.0, 1.0),
    ("second-sender", "second-sender", 0.0, 0.0, 0.5), ("ecu-silent:2.5", "ecu-silent", 0.0, 0.0, 2.5),
    ("camera-freeze:1", "camera-freeze", 0.0, 0.0, 1.0),
    ("detector-dropout:2:0.4", "detector-dropout", 0.0, 0.4, 2.0)])
def test_fault_specs_parse(spec, name, share, duration, at):
    f = parse_fault(spec)
    assert (f.name, f.share, f.duration_s, f.at_s) == (name, pytest.approx(share),
                                                        pytest.approx(duration), at)


@pytest.mark.parametrize("spec, words", [
    ("dorp:30%", "did you mean 'drop'"), ("drop", "needs an argument"), ("drop:130%", "0..100"),
    ("drop:lots", "share"), ("delay:5", "(0, 1]"), ("delay:abc", "duration"),
    ("stuck-counter:3", "takes no argument"), ("ecu-silent", "needs an argument"),
    ("ecu-silent:x", "seconds"), ("ecu-silent:1@2", "takes no @WHEN"),
    ("detector-dropout:2", "AT_S:DURATION_S"), ("detector-dropout:2:0", "> 0"),
    ("drop:1%@soon", "seconds"), ("drop:30%@", "empty @WHEN"), ("drop-burst:200ms@ ", "empty @WHEN"),
    ("ecu-silent:1@", "takes no @WHEN"), ("camera-freeze:1@", "takes no @WHEN")])
def test_bad_fault_specs_are_one_line_errors(spec, words):
    with pytest.raises(FaultError) as e:
        parse_fault(spec)
    assert words in str(e.value) and "\n" not in str(e.value)


def test_a_fault_given_twice_is_rejected():
    with pytest.raises(FaultError, match="twice"):
        parse_faults(["drop:1%", "drop:2%"])


@pytest.mark.parametrize("spec", ["ecu-silent:1000", "ecu-silent:8", "camera-freeze:9",
                                  "detector-dropout:8.5:1", "drop:30%@8", "second-sender@20"])
def test_a_fault_timed_after_the_scenario_is_refused_before_anything_runs(tmp_path, capsys, spec):
    out = tmp_path / "out"
    rc = main(["hil", "run", "ccrs", "--fault", spec, "--out", str(out)])  # ccrs: duration_s 8
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and err.startswith("vcas hil: error:")
    assert spec in err and "never fire" in err and "duration_s 8" in err
    assert not out.exists()  # nothing ran, nothing was made
    with pytest.raises(FaultError):  # the API refuses it the same way
        run(RunOptions(get_scenario("ccrs"), out, faults=parse_faults([spec]), plot=False))
    assert not out.exists()


def test_a_fault_the_run_never_reached_is_reported(tmp_path):
    # in time for duration_s, but the AEB test is decided (ego stopped) long before
    rep = _run(tmp_path, ["ecu-silent:5.5"])
    assert rep["sim_time_s"] < 5.5 and rep["faults_not_fired"] == ["ecu-silent:5.5"]
    assert "fault ecu-silent:5.5 never fired" in outcome_line(rep)
    assert rep["ecu_final_state"] == "STANDBY"


def test_ecu_silent_from_the_start_says_the_ecu_was_never_heard(tmp_path):
    rep = _run(tmp_path, ["ecu-silent:0"])
    assert rep["ecu_final_state"] is None and rep["faults_not_fired"] == []
    line = outcome_line(rep)
    assert "ECU never heard" in line and "None" not in line


# -- the proxy on its own -----------------------------------------------------------------------
@pytest.fixture
def pair(db):
    ch = "test-hil-tap"
    now = [0.0]
    buses = []

    def make(faults=()):
        inner = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
        tap = TapBus(inner, "gw", clock=lambda: now[0], db=db,
                     faults=tuple(parse_fault(f) for f in faults))
        rx = can.Bus(interface="virtual", channel=ch, preserve_timestamps=True)
        buses.extend([tap, rx])
        return tap, rx

    yield make, now
    for b in buses:
        b.shutdown()


def _request(db, counter, mode="PARTIAL"):
    from dbc.e2e import protect

    m = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    payload = m.encode({"CRC": 0, "COUNTER": 0, "REQUEST_MODE": mode, "TARGET_DECEL": 3.0,
                        "CONFIDENCE": 70, "PWM_DUTY": 70, "TTC": 1.5, "REASON": "TTC"},
                       strict=False)
    return can.Message(arbitration_id=m.frame_id, is_extended_id=False,
                       data=protect(m, payload, counter))


def _heartbeat(db, counter):
    from dbc.e2e import protect

    m = db.get_message_by_name("VCAS_HEARTBEAT")
    data = protect(m, m.encode({s.name: 0 for s in m.signals}, strict=False), counter)
    return can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=data)


def _drain(bus):
    return drain(bus)


def test_tap_counts_and_passes_frames_unchanged(db, pair):
    make, _ = pair
    tap, rx = make()
    sent = [_request(db, i % 16) for i in range(20)] + [_heartbeat(db, 0)]
    for m in sent:
        tap.send(m)
    got = _drain(rx)
    assert [bytes(m.data) for m in got] == [bytes(m.data) for m in sent]
    assert tap.total_sent == 21 and tap.offered == tap.sent


def test_corrupt_crc_touches_only_request_crcs(db, pair):
    make, _ = pair
    tap, rx = make(["corrupt-crc:100%"])
    for i in range(16):
        tap.send(_request(db, i))
    tap.send(_heartbeat(db, 3))
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    hb = db.get_message_by_name("VCAS_HEARTBEAT")
    got = _drain(rx)
    ids = [int(x, 16) for x in req.dbc.attributes["E2E_DataIDList"].value.split(",")]
    for m in got[:16]:
        d = bytes(m.data)
        assert compute_profile2_crc(d, ids[d[1] & 0x0F]) != d[0]  # wrong CRC
        assert d[1:] == bytes(_request(db, d[1] & 0x0F).data)[1:]  # the rest untouched
    assert got[16].arbitration_id == hb.frame_id and bytes(got[16].data) == bytes(_heartbeat(db, 3).data)
    assert len(tap.corrupted) == 16


@pytest.mark.parametrize("fault, deltas", [("stuck-counter@0", {0}), ("skip-counter@0", {3})])
def test_counter_faults_keep_the_crc_valid(db, pair, fault, deltas):
    make, _ = pair
    tap, rx = make([fault])
    for i in range(10):
        tap.send(_request(db, i))
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    ids = [int(x, 16) for x in req.dbc.attributes["E2E_DataIDList"].value.split(",")]
    got = [bytes(m.data) for m in _drain(rx)]
    for d in got:
        assert compute_profile2_crc(d, ids[d[1] & 0x0F]) == d[0]
    assert {((b[1] & 15) - (a[1] & 15)) % 16 for a, b in zip(got, got[1:])} == deltas


def test_drop_burst_arms_at_the_first_brake_request(db, pair):
    make, now = pair
    tap, rx = make(["drop-burst:30ms"])
    for i in range(3):  # NONE requests: not armed yet
        tap.send(_request(db, i, "NONE"))
        now[0] += 0.01
    for i in range(3, 10):
        tap.send(_request(db, i))
        now[0] += 0.01
    got = [bytes(m.data)[1] & 15 for m in _drain(rx)]
    assert got == [0, 1, 2, 6, 7, 8, 9]  # 3, 4, 5 fell in [t_brake, t_brake + 30 ms)
    assert tap.first_brake_s == pytest.approx(0.03)


def test_delay_holds_every_frame_of_the_node_in_order_until_pumped(db, pair):
    # the gateway's transmit path is late: requests and heartbeat alike, nothing overtakes
    make, now = pair
    tap, rx = make(["delay:50ms"])
    hb_id = db.get_message_by_name("VCAS_HEARTBEAT").frame_id
    req_id = db.get_message_by_name("VCAS_BRAKE_REQUEST").frame_id
    tap.send(_request(db, 0))
    tap.send(_heartbeat(db, 0))
    assert _drain(rx) == [] and tap.held == 2 and tap.release_end_s == pytest.approx(0.05)
    now[0] = 0.01
    tap.send(_request(db, 1))
    now[0] = 0.049
    assert tap.pump(now[0]) == 0 and tap.held == 3
    now[0] = 0.05
    assert tap.pump(now[0]) == 2
    got = _drain(rx)
    assert [m.arbitration_id for m in got] == [req_id, hb_id]
    assert all(m.timestamp == 0.05 for m in got)  # stamped when they reached the bus
    now[0] = 0.06
    assert tap.pump(now[0]) == 1 and tap.held == 0 and tap.release_end_s is None
    assert tap.fault_counts() == {"delay": 3} and tap.sent == tap.offered


# -- closed loop --------------------------------------------------------------------------------
BASE = apply_overrides(get_scenario("ccrs"), ["ego_speed_kmh=30", "ttc_start_s=3", "duration_s=6"])


def _run(tmp_path, faults, scn=BASE, **kw):
    return run(RunOptions(scn, tmp_path, faults=parse_faults(faults), plot=False, **kw))


def _frames(db, rep):
    """[(t, name, signals)] of every CRC-valid frame in the trace, and the raw frame count."""
    out, n = [], 0
    for m in read_trace(rep["trace"]):
        n += 1
        try:
            msg = db.get_message_by_frame_id(m.arbitration_id)
        except KeyError:
            continue
        d = bytes(m.data)
        ids = [int(x, 16) for x in msg.dbc.attributes["E2E_DataIDList"].value.split(",")]
        if compute_profile2_crc(d, ids[d[1] & 0x0F]) != d[0]:
            out.append((m.timestamp, msg.name, None))
            continue
        out.append((m.timestamp, msg.name, msg.decode(d, decode_choices=True)))
    return out, n


def _assert_trace_complete(rep):
    """Every frame any sender put on the bus is in the trace, and nothing else."""
    assert rep["frames_recorded"] == rep["frames_sent"]
    total = sum(rep["frames_sent"].values())
    assert total > 0 and len(read_trace(rep["trace"])) == total
    assert rep["frames_held_at_end"] == 0


def _states(frames, name, sig):
    return [(t, str(s[sig])) for t, n, s in frames if n == name and s is not None]


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    return _run(tmp_path_factory.mktemp("base"), [])


def test_baseline_brakes_and_avoids(baseline):
    _assert_trace_complete(baseline)
    assert baseline["collision"] is False and baseline["e2e_errors"] == 0


def test_drop_30pct(tmp_path, db, baseline):
    rep = _run(tmp_path, ["drop:30%"])
    _assert_trace_complete(rep)
    on_bus = rep["frames_sent_by_node"]["gateway"]["0x100"]
    dropped = rep["fault_stats"]["drop"]
    assert 0.2 < dropped / (dropped + on_bus) < 0.4
    assert rep["frames_recorded"]["0x100"] == on_bus  # every request that was on the bus
    # the losses are visible in the trace as counter gaps, each dropped frame counted once as
    # lost, never as a bad CRC or an E2E error (the elapsed time explains every jump)
    e2e = rep["e2e_trace"]["VCAS_BRAKE_REQUEST"]
    # (a frame dropped after the last request on the bus leaves no gap to see: the seeded run
    # drops exactly one there)
    assert e2e["crc_errors"] == 0 and rep["e2e_errors"] == 0
    assert dropped - 1 <= e2e["lost_tolerated"] <= dropped
    # the ECU tolerates losses (OKSOMELOST, honoured: MaxDeltaCounter grows with every cycle
    # without new data, so loss is never a WRONGSEQUENCE) and re-qualifies after a silence of
    # more than 50 ms (INITIAL -> REJECT_REASON REQUALIFYING), as it does for every first frame
    ecu = rep["ecu_e2e"]["VCAS_BRAKE_REQUEST"]
    assert ecu["ERROR"] == 0 and ecu["REPEATED"] == 0
    assert ecu["OKSOMELOST"] > 10 and ecu["WRONGSEQUENCE"] == 0
    assert baseline["ecu_counters"]["REQUALIFYING"] == baseline["ecu_e2e"]["VCAS_BRAKE_REQUEST"]["INITIAL"] == 1
    assert rep["ecu_counters"]["REQUALIFYING"] >= ecu["INITIAL"] and rep["ecu_counters"]["COUNTER"] == 0
    assert 0 < rep["ecu_counters"]["ACCEPTED"] <= ecu["OK"] + ecu["OKSOMELOST"]
    assert rep["ecu_counters"]["SECOND_SENDER"] == 0 and "FAULT" not in rep["ecu_states_seen"]
    frames, _ = _frames(db, rep)
    reqs = [t for t, n, s in frames if n == "VCAS_BRAKE_REQUEST"]
    st = [(t, str(s["ECU_STATE"]), str(s["REJECT_REASON"]), float(s["COMMANDED_DECEL"]))
          for t, n, s in frames if n == "BRAKE_ECU_STATUS"]
    # it times out (30 ms without a usable request), and only after the bus went >= 30 ms
    # without a request: two or more lost in a row
    onsets = [b[0] for a, b in zip(st, st[1:]) if b[1] == "TIMEOUT" and a[1] != "TIMEOUT"]
    assert onsets and rep["ecu_counters"]["TIMEOUT"] > 0
    for t in onsets:
        assert any(b - a >= 0.03 - 1e-6 for a, b in zip(reqs, reqs[1:]) if t - 0.1 <= a < t), t
    # ... and ramps its command down at 20 m/s^3 while timed out
    for a, b in zip(st, st[1:]):
        if b[1] == "TIMEOUT" and a[3] > 0:
            assert a[3] - b[3] == pytest.approx(min(0.2, a[3]), abs=0.021), b[0]
    # braking continues on the frames that get through: ACTIVE again, the car stops in time
    assert [t for t, s, _, _ in st if s == "ACTIVE" and t > onsets[-1]] or rep["ego_final_speed_kmh"] == 0
    assert rep["max_actual_decel_mps2"] > 5.0 and rep["collision"] is False
    # the gateway sees the ECU's timeouts / COUNTER rejects and flags its CAN path degraded
    # (heartbeat CAN_DEGRADED, FAULT_CODE E2E_ERROR) only around them, and recovers
    hb = [(t, str(s["CAN_DEGRADED"]), str(s["FAULT_CODE"])) for t, n, s in frames
          if n == "VCAS_HEARTBEAT"]
    degraded = [t for t, d, code in hb if d == "DEGRADED"]
    # (a loss-only run may recover between two 100 ms heartbeats and show no DEGRADED at all)
    assert all(code == "E2E_ERROR" for t, d, code in hb if d == "DEGRADED")
    for t in degraded:
        assert [1 for ts, s, r, _ in st if t - 0.1 <= ts <= t
                and (s == "TIMEOUT" or r in ("COUNTER", "REQUALIFYING"))], t
    assert rep["heartbeat_flags_seen"].get("CAN_DEGRADED", 0) == len(degraded)
    assert rep["gateway_final_fault_code"] == "NONE"


def test_drop_burst_times_the_ecu_out_and_it_recovers(tmp_path, db):
    rep = _run(tmp_path, ["drop-burst:200ms"])
    _assert_trace_complete(rep)
    frames, _ = _frames(db, rep)
    t0 = rep["gateway_first_brake_t_s"]  # the burst starts when the gateway first asks to brake
    assert rep["first_brake_t_s"] >= t0 + 0.2  # that request itself was lost in the burst
    reqs = [t for t, n, s in frames if n == "VCAS_BRAKE_REQUEST"]
    assert not [t for t in reqs if t0 < t < t0 + 0.199]  # nothing got through the burst
    st = _states(frames, "BRAKE_ECU_STATUS", "ECU_STATE")
    timeout = [t for t, s in st if s == "TIMEOUT"]
    # request_timeout_s 30 ms + one 10 ms status cycle
    assert timeout and t0 < timeout[0] <= t0 + 0.045
    assert all(t < t0 + 0.2 + 0.03 for t in timeout)
    assert [t for t, s in st if s == "ACTIVE" and t > t0 + 0.2]  # honoured again afterwards
    hb = _states(frames, "VCAS_HEARTBEAT", "CAN_DEGRADED")
    assert [t for t, s in hb if s == "DEGRADED" and t0 < t < t0 + 0.35]


def test_delay_shifts_braking_and_e2e_cannot_see_it(tmp_path, db, baseline):
    rep = _run(tmp_path, ["delay:50ms"])
    _assert_trace_complete(rep)
    assert rep["e2e_errors"] == 0  # Profile 2 carries no time: a constant latency passes
    # ... the gateway's round-trip monitor sees it (request -> echo 50..61 ms > 30 ms)
    lrt = rep["link_round_trip"]
    assert lrt["late_events"] == 1 and 0.05 <= lrt["max_round_trip_s"] <= 0.061
    assert baseline["link_round_trip"]["late_events"] == 0

    def first_active(r):
        frames, _ = _frames(db, r)
        return min(t for t, s in _states(frames, "BRAKE_ECU_STATUS", "ECU_STATE") if s == "ACTIVE")

    # same seed, same perception: the gateway asks at the same time, the ECU acts 50 ms later
    assert rep["first_brake_t_s"] - 0.05 == pytest.approx(baseline["first_brake_t_s"], abs=0.011)
    shift = first_active(rep) - first_active(baseline)
    assert 0.04 <= shift <= 0.061


@pytest.mark.parametrize("dur", ["20ms", "50ms", "1s"])
def test_delay_leaves_no_gap_in_the_trace_but_its_own(tmp_path, db, dur):
    # every node keeps its cycle until the recording stops: the ECU and the vehicle to the end,
    # the gateway's delayed streams (requests, heartbeat) until their last held frame is out
    rep = _run(tmp_path, [f"delay:{dur}"])
    _assert_trace_complete(rep)  # nothing left in the delay line either
    delay = parse_fault(f"delay:{dur}").duration_s
    r = inspect_trace(rep["trace"], load_dbcs())
    explained = 0
    for m in r.messages:
        cycle = m.expected_cycle_ms / 1000.0
        # no stream ends early: its last frame is within a cycle of the end (the heartbeat's
        # last may precede the gateway's final NONE request by up to a cycle, + tail_s)
        assert r.end_s - m.last_s <= cycle + 0.01 + 1e-6, m.name
        for g in m.gaps["examples"]:
            # the only gap the fault explains: the gateway's first frames come `delay` late
            assert m.name in ("VCAS_BRAKE_REQUEST", "VCAS_HEARTBEAT"), (m.name, g)
            assert g["start_s"] == pytest.approx(r.start_s) and g["end_s"] == pytest.approx(m.first_s)
            assert m.first_s - r.start_s <= delay + 1e-6, (m.name, g)
            explained += 1
        assert m.gaps["count"] == len(m.gaps["examples"]), m.name
    assert r.violations["gaps"] == explained and r.violation_count == explained
    # the gateway's final NONE request reached the ECU, which stood down before the end
    frames, _ = _frames(db, rep)
    last_req = max(t for t, n, s in frames if n == "VCAS_BRAKE_REQUEST")
    assert str([s for t, n, s in frames if n == "VCAS_BRAKE_REQUEST"][-1]["REASON"]) == "SHUTDOWN"
    assert [t for t, n, s in frames if n == "BRAKE_ECU_STATUS" and t > last_req]
    assert rep["ecu_final_state"] == "STANDBY"


def test_corrupt_crc_frames_are_all_rejected(tmp_path, db):
    rep = _run(tmp_path, ["corrupt-crc:10%"])
    _assert_trace_complete(rep)
    n_bad = rep["fault_stats"]["corrupt-crc"]
    assert n_bad > 10
    assert rep["e2e_trace"]["VCAS_BRAKE_REQUEST"]["crc_errors"] == n_bad
    assert rep["ecu_counters"]["CRC"] == n_bad


def _inspected_e2e_errors(trace):
    v = inspect_trace(trace, load_dbcs()).violations
    return v["e2e_crc"] + v["e2e_repeated"] + v["e2e_wrong_sequence"]


@pytest.mark.parametrize("fault", ["corrupt-crc:10%", "corrupt-crc:30%", "drop-burst:200ms", "drop:30%"])
def test_the_report_counts_exactly_the_injected_crc_errors_like_the_inspector(tmp_path, db, fault):
    # a corrupted frame is one error, also when several follow each other (the next valid
    # frame's counter jump is the discarded frames); frames that never reached the bus are none
    rep = _run(tmp_path, [fault])
    name = fault.split(":")[0]
    injected = rep["fault_stats"][name] if name == "corrupt-crc" else 0
    e2e = rep["e2e_trace"]["VCAS_BRAKE_REQUEST"]
    assert rep["e2e_errors"] == injected == e2e["crc_errors"]
    assert e2e["wrong_sequence"] == e2e["repeated"] == 0
    if name in ("drop-burst", "drop"):
        # every dropped frame is one lost frame, but one dropped after the last request on the
        # bus leaves no gap to see
        applied = rep["fault_stats"][name]
        assert applied > 15 and applied - 1 <= e2e["lost_tolerated"] <= applied
    else:
        assert e2e["lost_tolerated"] == 0
        # the case that used to count twice: corrupted frames back to back
        frames, _ = _frames(db, rep)
        bad = [s is None for t, n, s in frames if n == "VCAS_BRAKE_REQUEST"]
        assert sum(bad) == injected and any(a and b for a, b in zip(bad, bad[1:]))
    assert _inspected_e2e_errors(rep["trace"]) == rep["e2e_errors"]


def _stream(db, check, name, frames):
    """Feed (t, counter, crc_ok) frames of message ``name`` to ``check``."""
    from dbc.e2e import protect

    m = db.get_message_by_name(name)
    payload = m.encode({s.name: 0 for s in m.signals}, strict=False)
    for t, c, ok in frames:
        data = bytearray(protect(m, payload, c))
        if not ok:
            data[0] ^= 0x5A
        check.feed(can.Message(arbitration_id=m.frame_id, is_extended_id=False, data=bytes(data),
                               timestamp=t))
    return check.summary()[name]


@pytest.mark.parametrize("frames, expected", [
    # (t, counter, CRC ok) every 10 ms -> (crc errors, repeated, wrong sequence, lost)
    ([(0.00, 0, 1), (0.01, 1, 0), (0.02, 2, 0), (0.03, 3, 0), (0.04, 4, 1)], (3, 0, 0, 0)),
    ([(0.00, 0, 1), (0.04, 4, 1)], (0, 0, 0, 3)),  # 3 frames never on the bus: OKSOMELOST
    ([(0.00, 0, 1), (0.21, 5, 1)], (0, 0, 0, 20)),  # a 200 ms burst: 20 lost (mod 16)
    ([(0.00, 0, 1), (0.01, 2, 1)], (0, 0, 0, 1)),  # a lost event frame: within max_delta 2
    ([(0.00, 0, 1), (0.01, 3, 1), (0.02, 6, 1)], (0, 0, 2, 0)),  # skip-counter on time
    ([(0.00, 0, 1), (0.01, 0, 1), (0.02, 0, 1), (0.03, 1, 1)], (0, 2, 0, 0)),  # stuck, then on
    ([(0.00, 0, 1), (0.01, 1, 0), (0.02, 5, 1)], (1, 0, 1, 0)),  # a jump no loss explains
])
def test_trace_e2e_check_is_an_autosar_profile2_receiver(db, frames, expected):
    got = _stream(db, E2ETraceCheck(db), "VCAS_BRAKE_REQUEST", frames)
    assert (got["crc_errors"], got["repeated"], got["wrong_sequence"], got["lost_tolerated"]) \
        == expected


def test_all_requests_corrupt_never_brake_the_ecu_but_pwm_acts(tmp_path, db):
    rep = _run(tmp_path, ["corrupt-crc:100%"])
    _assert_trace_complete(rep)
    frames, _ = _frames(db, rep)
    assert not [1 for t, n, s in frames if n == "VCAS_BRAKE_REQUEST" and s is not None]
    st = _states(frames, "BRAKE_ECU_STATUS", "ECU_STATE")
    assert {s for _, s in st} <= {"INIT", "STANDBY"}
    assert max(float(s["ACTUAL_DECEL"]) for t, n, s in frames if n == "BRAKE_ECU_STATUS") == 0.0
    assert rep["ecu_counters"]["ACCEPTED"] == 0
    assert rep["max_pwm_duty_pct"] >= 60.0  # the second channel still brakes
    # ... and the PWM brake module (hil.pwm_brake, backup) stops the car on its own
    assert rep["collision"] is False and rep["brake_channels"]["braked_by"] == "pwm"
    # the gateway notices that its requests arrive damaged and says so in its heartbeat
    hb = [s for t, n, s in frames if n == "VCAS_HEARTBEAT" and t > 1.0]
    assert hb and all(str(s["CAN_DEGRADED"]) == "DEGRADED" and str(s["FAULT_CODE"]) == "E2E_ERROR"
                      for s in hb)


@pytest.mark.parametrize("fault", ["stuck-counter", "skip-counter"])
def test_counter_faults_time_out_the_ecu_and_degrade_the_can_path(tmp_path, db, fault):
    """A frozen or skipping counter is a fault of the one sender, not a second node: E2E refuses
    the data (REPEATED / WRONGSEQUENCE), the ECU times out and ramps down, nothing latches."""
    rep = _run(tmp_path, [fault])
    _assert_trace_complete(rep)
    frames, _ = _frames(db, rep)
    t0 = rep["gateway_first_brake_t_s"]
    st = _states(frames, "BRAKE_ECU_STATUS", "ECU_STATE")
    assert "FAULT" not in {s for _, s in st} and rep["ecu_counters"]["SECOND_SENDER"] == 0
    timeout_t = [t for t, s in st if s == "TIMEOUT" and t > t0]
    assert timeout_t and timeout_t[0] < t0 + 0.1  # 30 ms without usable data, plus the cycle
    decel_after = [float(s["ACTUAL_DECEL"]) for t, n, s in frames
                   if n == "BRAKE_ECU_STATUS" and t > timeout_t[0] + 0.6]
    assert max(decel_after) == 0.0
    hb = [(t, s) for t, n, s in frames if n == "VCAS_HEARTBEAT" and t > timeout_t[0] + 0.11]
    assert hb and all(str(s["FAULT_CODE"]) == "E2E_ERROR" and str(s["CAN_DEGRADED"]) == "DEGRADED"
                      for t, s in hb[:3])
    assert rep["max_pwm_duty_pct"] >= 60.0  # PWM path keeps acting on the policy


def test_second_sender_latches_fault_and_the_trace_holds_both_senders(tmp_path, db):
    rep = _run(tmp_path, ["second-sender@0.3"])
    _assert_trace_complete(rep)
    by = rep["frames_sent_by_node"]
    assert by["second-sender"]["0x100"] > 0 and by["gateway"]["0x100"] > 0
    assert rep["frames_recorded"]["0x100"] == by["second-sender"]["0x100"] + by["gateway"]["0x100"]
    frames, _ = _frames(db, rep)
    st = _states(frames, "BRAKE_ECU_STATUS", "ECU_STATE")
    fault_t = min(t for t, s in st if s == "FAULT")
    assert 0.3 < fault_t < 0.5
    assert not [t for t, s in st if s == "ACTIVE"]  # it never brakes on a contested id
    assert rep["gateway_final_fault_code"] == "ECU_FAULT"
    assert rep["max_pwm_duty_pct"] >= 60.0


def test_ecu_silent_is_detected_and_pwm_keeps_acting(tmp_path, db):
    at = 1.0
    rep = _run(tmp_path, [f"ecu-silent:{at}"])
    _assert_trace_complete(rep)
    frames, _ = _frames(db, rep)
    assert not [t for t, n, s in frames if n == "BRAKE_ECU_STATUS" and t > at]
    lost = [t for t, s in _states(frames, "VCAS_HEARTBEAT", "ECU_LOST") if s == "LOST"]
    # ecu_timeout_s 0.1 s + up to one 100 ms heartbeat cycle
    last_status = max(t for t, n, s in frames if n == "BRAKE_ECU_STATUS")
    assert lost and last_status + 0.1 < lost[0] <= last_status + 0.1 + 0.11
    codes = {str(s["FAULT_CODE"]) for t, n, s in frames if n == "VCAS_HEARTBEAT" and t > lost[0]}
    assert codes == {"ECU_LOST"}
    assert rep["gateway_final_fault_code"] == "ECU_LOST"
    # the policy's brake decision still reaches the PWM pin
    assert rep["first_brake_t_s"] > at and rep["max_pwm_duty_pct"] >= 60.0


def test_camera_freeze_is_reported_and_nothing_brakes_on_frozen_frames(tmp_path, db):
    at = 0.8
    rep = _run(tmp_path, [f"camera-freeze:{at}"])
    _assert_trace_complete(rep)
    frames, _ = _frames(db, rep)
    bad = [t for t, n, s in frames if n == "VCAS_HEARTBEAT"
           and (str(s["CAM_CENTER_OK"]), str(s["CAM_LEFT_OK"])) == ("STALE", "STALE")]
    # freeze_periods (10) frames at 30 fps + latency + one heartbeat cycle
    assert bad and at + 0.3 < bad[0] < at + 0.55
    codes = {str(s["FAULT_CODE"]) for t, n, s in frames if n == "VCAS_HEARTBEAT" and t > bad[0]}
    assert codes == {"CAMERA_LOST"}
    assert rep["brake_request_frames"] == 0 and rep["max_pwm_duty_pct"] == 0.0


def test_detector_dropout_starts_no_brake_and_braking_follows_after(tmp_path, db, baseline):
    # the dropout covers the moment the fault-free run starts braking
    dur = 0.5
    start = round(baseline["first_brake_t_s"] - 0.3, 3)
    rep = _run(tmp_path, [f"detector-dropout:{start}:{dur}"])
    _assert_trace_complete(rep)
    assert rep["first_brake_t_s"] > start + dur  # nothing started on missing detections
    frames, _ = _frames(db, rep)
    stale = [t for t, s in _states(frames, "VCAS_HEARTBEAT", "PERCEPTION_STALE")
             if s == "STALE" and t > 0.2]
    assert stale == []  # perception kept delivering fresh (empty) assessments
    assert rep["brake_request_frames"] > 0


@pytest.mark.parametrize("night", [False, True])
def test_rendered_cameras_are_healthy_until_they_freeze(tmp_path, db, night):
    # a rendered side camera sees a still road and sky; a live camera's frames still differ
    # (noise): no camera may be reported lost in a fault-free render run, day or night
    scn = replace(get_scenario("fa-lead-cut-out"), duration_s=2.0, night=night)
    rep = _run(tmp_path / "ok", [], scn=scn, sensor="render")
    assert rep["heartbeat_cameras_not_ok"] == 0
    assert set(rep["heartbeat_fault_codes_seen"]) == {"NONE"}
    frozen = _run(tmp_path / "frozen", ["camera-freeze:0.8"], scn=scn, sensor="render")
    assert frozen["heartbeat_cameras_not_ok"] > 0
    assert "CAMERA_LOST" in frozen["heartbeat_fault_codes_seen"]
