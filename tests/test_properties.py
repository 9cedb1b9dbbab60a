"""Property tests over the brake ECU core and the E2E receiver (hypothesis).

The number of cases comes from the hypothesis profile (tests/conftest.py): a few hundred per test
by default, 10,000 per test with ``--hypothesis-profile=slow`` (run by ``.ci/run``).
"""
from __future__ import annotations

from hypothesis import example, given, strategies as st

from dbc import load_database, out_of_range
from dbc.e2e import E2EConfig, E2EReceiver, E2EStatus, check_crc, protect
from firmware_sim import BrakeEcu, EcuLimits, Frame

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
DYN = DB.get_message_by_name("VEHICLE_DYNAMICS")
STATUS = DB.get_message_by_name("BRAKE_ECU_STATUS")
RISE_MPS3 = 250.0  # EcuLimits.decel_rise_rate_max_mps3, restated
PERIOD_S = 0.01
REQUEST_TIMEOUT_S = 0.03


def request(counter, mode, target_raw, conf_raw=180, duty_raw=100, reason=1):
    values = {sig.name: 0 for sig in REQ.signals}
    values.update(REQUEST_MODE=mode, TARGET_DECEL=target_raw, CONFIDENCE=conf_raw,
                  PWM_DUTY=duty_raw, TTC=20, REASON=reason)
    return Frame(REQ.frame_id, protect(REQ, REQ.encode(values, scaling=False, strict=False),
                                       counter))


def dynamics(counter, speed_raw=5000):
    values = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": speed_raw, "EGO_ACCEL": 0, "BRAKE_PEDAL": 0,
              "ACCEL_PEDAL": 0}
    return Frame(DYN.frame_id, protect(DYN, DYN.encode(values, scaling=False, strict=False),
                                       counter))


# one firmware step: (dt_ms, genuine frame kept?, its mode/target/signals, extra frames)
_extra = st.one_of(
    # garbage: bytes that are no E2E-valid request. One random 8-byte payload in 256 carries
    # the Profile 2 CRC of its own counter: that is a valid frame of another sender, and two of
    # them interleaved with ours are a second sender, which the ECU latches on by design
    # (tests/test_ecu_foreign.py); found by the slow profile, which drew the same such payload
    # in two cycles
    st.tuples(st.just("garbage"), st.binary(min_size=0, max_size=9).filter(
        lambda b: not (len(b) == REQ.length and check_crc(REQ, b)))),
    st.tuples(st.just("crcbad"), st.integers(0, 15)),
    st.tuples(st.just("range"), st.sampled_from(["CONFIDENCE", "PWM_DUTY", "REASON", "MODE",
                                                 "TARGET"])),
)
_step = st.tuples(
    st.one_of(st.just(10), st.just(10), st.integers(1, 30), st.integers(31, 400)),  # dt, ms
    st.booleans() | st.just(True),  # the genuine frame arrives (else lost)
    st.sampled_from([0, 1, 2, 3, 4, 4, 4]),  # REQUEST_MODE
    st.integers(0, 500),  # TARGET_DECEL raw (0..10 m/s^2)
    st.lists(_extra, max_size=2),
)


@given(st.lists(_step, min_size=1, max_size=60))
# found by the slow profile: a PARTIAL request, then the firmware task stalls 31 ms (past the
# 30 ms request timeout) and sees the next frame of it: the brake rose over the whole stall
@example(steps=[(10, True, 0, 0, []), (10, True, 0, 0, []), (10, True, 3, 251, []),
                (31, True, 3, 251, [])])
def test_ecu_never_latches_or_brakes_beyond_what_a_valid_request_asked(steps):
    """One genuine sender (one frame per cycle) through loss, gaps in the firmware task,
    garbage, CRC errors and frames with a signal out of its DBC range: the ECU never latches FAULT, never reports a DTC, never commands
    more than a valid in-range request of the last request timeout asked for, and its rise per
    step stays within the rise rate over at most one task period; every status frame is E2E
    valid and decodes."""
    ecu = BrakeEcu(DB)
    t = 100.0
    ecu.step(t, [])
    t += 0.06
    ecu.step(t, [])
    counter = dyn_counter = 0
    honourable: list[tuple[float, float]] = []
    prev = 0.0
    for dt_ms, kept, mode, target_raw, extras in steps:
        t = round(t + dt_ms / 1000, 6)
        frames = [dynamics(dyn_counter)]
        dyn_counter = (dyn_counter + 1) % 16
        ranged = [arg for kind, arg in extras if kind == "range"]
        if ranged:  # this cycle the sender sends a frame with one signal out of its DBC range
            arg = ranged[0]
            raw = dict(CONFIDENCE=dict(conf_raw=255), PWM_DUTY=dict(duty_raw=255),
                       REASON=dict(reason=9), MODE=dict(), TARGET=dict())[arg]
            tr = 520 if arg == "TARGET" else 500
            genuine = request(counter, 7 if arg == "MODE" else 4, tr, **raw)
            assert out_of_range(REQ, genuine.data) or tr > 500
        else:
            genuine = request(counter, mode, target_raw)
        counter = (counter + 1) % 16
        if kept:
            frames.append(genuine)
            if mode in (3, 4) and not ranged:
                honourable.append((t, target_raw * 0.02))
        for kind, arg in extras:
            if kind == "garbage":
                frames.append(Frame(REQ.frame_id, arg))
            elif kind == "crcbad":
                bad = bytearray(request(arg, 4, 500).data)
                bad[0] ^= 0x5A
                frames.append(Frame(REQ.frame_id, bytes(bad)))
        tx = ecu.step(t, frames)
        c = ecu.commanded_decel_mps2
        assert ecu.state != "FAULT" and ecu.dtc == "NONE" and ecu.counters["SECOND_SENDER"] == 0
        if c > prev + 1e-12:
            recent = [(tf, tg) for tf, tg in honourable if t - tf <= REQUEST_TIMEOUT_S + 1e-9]
            assert recent and max(tg for _, tg in recent) >= c - 1e-9
            # rise over the real time elapsed, and over at most one task period for a request
            # that arrived in this very step (a late step after a gap never spans the gap)
            assert c - prev <= RISE_MPS3 * dt_ms / 1000 + 1e-9
            if all(tf == t for tf, _ in recent):
                assert c - prev <= RISE_MPS3 * PERIOD_S + 1e-9
        prev = c
        for f in tx:
            assert check_crc(STATUS, f.data)
            d = STATUS.decode(f.data)
            assert d["DTC"] == "NONE" and d["FOREIGN_SENDER"] == "NONE"


@given(st.lists(st.tuples(st.integers(3, 13), st.integers(0, 500)), min_size=1, max_size=80),
       st.sampled_from(["latch", "keep"]))
def test_ecu_never_brakes_for_an_intruder_off_our_counter(rogue, action):
    """A genuine sender asking for NONE every 10 ms and an intruder asking for FULL 10 m/s^2
    0..5 ms later, its counter 3..13 away from the genuine one (an intruder that continues our
    counter cannot be told apart without SecOC): with either foreign_sender_action the ECU never
    commands any deceleration; if it latches, it says why."""
    ecu = BrakeEcu(DB, EcuLimits(foreign_sender_action=action))
    t = 100.0
    ecu.step(t, [])
    t += 0.06
    ecu.step(t, [])
    counter = dyn = 0
    for offset, delay_10us in rogue:
        t = round(t + PERIOD_S, 6)
        ecu.step(t, [dynamics(dyn), request(counter, 0, 0)])
        ecu.step(round(t + delay_10us * 1e-5, 6), [request((counter + offset) % 16, 4, 500)])
        dyn, counter = (dyn + 1) % 16, (counter + 1) % 16
        assert ecu.commanded_decel_mps2 == 0.0
    if ecu.state == "FAULT":
        assert action == "latch" and ecu.dtc in ("FOREIGN_SEQUENCE", "FOREIGN_FLOOD")
        assert ecu.foreign is not None and ecu.foreign["frames"] >= 1


# -- E2E receiver ----------------------------------------------------------------------------
def frame(counter, msg=REQ):
    values = {s.name: 0 for s in msg.signals}
    return protect(msg, msg.encode(values, strict=False), counter)


@given(st.lists(st.tuples(st.booleans(), st.integers(-2, 2)), min_size=2, max_size=300),
       st.sampled_from([1, 2, 3]))
def test_e2e_single_sender_with_any_loss_never_wrong_sequence(pattern, max_delta):
    """A single 10 ms sender, any frames lost, receive jitter up to +-2 ms (cycle_tolerance 0.5:
    up to 5 ms between two frames): never WRONGSEQUENCE,
    never ERROR; after more than timeout_s without frames the next one is INITIAL and unused."""
    cfg = E2EConfig(max_delta_counter=max_delta, timeout_s=0.05)
    rx = E2EReceiver(REQ, cfg)
    last_t = None
    for i, (kept, jitter_ms) in enumerate(pattern):
        if not kept:
            continue
        t = i * 0.01 + jitter_ms / 1000
        status = rx.receive(frame(i % 16), t)
        assert status not in (E2EStatus.WRONGSEQUENCE, E2EStatus.ERROR, E2EStatus.REPEATED)
        if last_t is None or t - last_t > cfg.timeout_s:
            assert status is E2EStatus.INITIAL and not rx.usable
        last_t = t


@given(st.lists(st.tuples(st.integers(0, 15), st.integers(0, 100), st.booleans()),
                min_size=1, max_size=200))
def test_e2e_usable_only_for_a_frame_that_continues_the_reference_in_time(frames):
    """Any counters at any times, some with a bad CRC: a frame is usable only in VALID, only
    with status OK/OKSOMELOST, and only if its counter continues the previous CRC-valid,
    non-repeated frame by no more than MaxDeltaCounter at its arrival; REPEATED, SYNC and
    INITIAL frames never are; the state machine counts every frame once."""
    rx = E2EReceiver(REQ)
    t = 0.0
    ref = None  # (counter, time) of the previous new data
    for counter, dt_ms, good_crc in frames:
        t = round(t + dt_ms / 1000, 6)
        data = bytearray(frame(counter))
        if not good_crc:
            data[0] ^= 0xFF
        allowed = rx.max_delta_counter(t) if ref is not None else None
        timed_out = ref is not None and t - ref[1] > rx.config.timeout_s
        status = rx.receive(bytes(data), t)
        if rx.usable:
            assert status in (E2EStatus.OK, E2EStatus.OKSOMELOST)
            assert ref is not None and not timed_out
            assert 1 <= (counter - ref[0]) % 16 <= allowed
        if status in (E2EStatus.REPEATED, E2EStatus.SYNC, E2EStatus.INITIAL, E2EStatus.ERROR,
                      E2EStatus.WRONGSEQUENCE):
            assert not rx.usable
        if good_crc and status is not E2EStatus.REPEATED:
            ref = (counter, t)
        if timed_out and good_crc:
            assert status is E2EStatus.INITIAL
    assert sum(rx.counts.values()) == len(frames) + rx.counts["NODATA"]


def test_a_random_payload_that_passes_the_crc_twice_is_a_second_sender():
    # the slow profile's draw that the garbage strategy now leaves out: an 8-byte payload whose
    # byte 0 happens to be the Profile 2 CRC of its counter (8), sent twice beside our frames
    # 9, 10, 11: a valid sequence interleaved with ours, so the ECU latches FAULT on a second
    # sender, the fail-safe reaction (no brake from a bus someone else writes on)
    payload = bytes.fromhex("fce8795e54689a96")
    assert check_crc(REQ, payload)
    ecu = BrakeEcu(DB)
    t = 100.0
    ecu.step(t, [])
    t += 0.06
    ecu.step(t, [])
    for k in range(12):
        t = round(t + 0.01, 6)
        frames = [dynamics(k % 16)] + ([request(k, 0, 0)] if k >= 9 else []) \
            + ([Frame(REQ.frame_id, payload)] if k >= 10 else [])
        ecu.step(t, frames)
        assert ecu.state == ("FAULT" if k == 11 else "STANDBY")
    assert ecu.dtc == "FOREIGN_SEQUENCE" and ecu.commanded_decel_mps2 == 0.0
