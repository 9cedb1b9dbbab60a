"""E2E Profile 2: CRC-8H2F, counters and the receiver state machine."""
from __future__ import annotations

import crccheck
import pytest
from cantools.autosar import compute_profile2_crc
from hypothesis import given, settings, strategies as st

from dbc.e2e import (E2EConfig, E2EReceiver, E2EState, E2EStatus, check_crc, counter_of,
                     data_id_list, protect)


@pytest.fixture
def req(db):
    return db.get_message_by_name("VCAS_BRAKE_REQUEST")


def frame(msg, counter, **signals):
    values = {s.name: 0 for s in msg.signals}
    values.update(signals)
    return protect(msg, msg.encode(values, strict=False), counter)


def test_crc8h2f_check_value():
    assert crccheck.crc.Crc8Autosar().calc(b"123456789") == 0xDF


@pytest.mark.parametrize("counter", range(16))
def test_all_16_counters_protect_and_verify(req, counter):
    data = frame(req, counter, REQUEST_MODE=2, TARGET_DECEL=3.0)
    assert counter_of(data) == counter
    assert data[0] == compute_profile2_crc(data, data_id_list(req)[counter])
    assert check_crc(req, data)
    assert req.decode(data)["COUNTER"] == counter


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8), counter=st.integers(0, 15),
       flip=st.integers(0, 63))
def test_remembered_crcs_agree_with_cantools_frame_after_frame(db, payload, counter, flip):
    # the CRC is remembered per frame (dbc.e2e._crc); asking again, after other frames, or
    # for the same frame with one bit flipped must give cantools' answer every time
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    data = protect(req, payload, counter)
    ids = data_id_list(req)
    for _ in range(2):
        assert data[0] == compute_profile2_crc(data, ids[counter]) and check_crc(req, data)
    bad = (int.from_bytes(data, "big") ^ (1 << flip)).to_bytes(8, "big")
    assert check_crc(req, bad) == (compute_profile2_crc(bad, ids[bad[1] & 0x0F]) == bad[0])
    assert check_crc(req, data)


def test_remembering_crcs_takes_bounded_memory(req):
    # a flood of distinct frames (an attacker, random garbage) must not grow the memory
    from dbc.e2e import _crc

    for i in range(5000):
        check_crc(req, i.to_bytes(8, "big"))
    assert _crc.cache_info().currsize <= 4096


def test_protect_keeps_the_high_nibble_of_byte1(req):
    data = frame(req, 5, REQUEST_MODE=4)
    assert req.decode(data)["REQUEST_MODE"] == "FULL"


@pytest.mark.parametrize("byte", range(8))
def test_any_corrupted_byte_fails(req, byte):
    data = bytearray(frame(req, 7, REQUEST_MODE=3, TARGET_DECEL=5.0))
    data[byte] ^= 0x01
    assert not check_crc(req, bytes(data))


def test_frame_of_other_message_does_not_verify(db, req):
    status = db.get_message_by_name("BRAKE_ECU_STATUS")
    data = frame(status, 3)
    assert not check_crc(req, data)


def feed(rx, msg, counters, t0=0.0, dt=0.01):
    return [rx.receive(frame(msg, c), t0 + i * dt) for i, c in enumerate(counters)]


def test_sequence_statuses(req):
    rx = E2EReceiver(req, E2EConfig(max_delta_counter=2))
    got = feed(rx, req, [0, 1, 2, 2, 4, 8, 9, 10])
    # 8 after 4 within one cycle: WRONGSEQUENCE, the reference follows it (SyncCounterInit 1),
    # so 9 is SYNC (confirms the new sequence, data not used) and 10 is OK again
    assert got == [E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.OK, E2EStatus.REPEATED,
                   E2EStatus.OKSOMELOST, E2EStatus.WRONGSEQUENCE, E2EStatus.SYNC, E2EStatus.OK]
    assert rx.usable


def test_sync_phase_length_is_sync_counter_init(req):
    for init in (0, 1, 3):
        rx = E2EReceiver(req, E2EConfig(sync_counter_init=init))
        got = feed(rx, req, [0, 1, 9, 10, 11, 12, 13])
        if init == 0:  # no re-synchronisation: the reference stays at 1, 10.. keep jumping
            assert got[2:] == [E2EStatus.WRONGSEQUENCE] * 5
        else:
            assert got[2] is E2EStatus.WRONGSEQUENCE
            assert got[3:3 + init] == [E2EStatus.SYNC] * init
            assert got[3 + init:] == [E2EStatus.OK] * (4 - init)


def test_max_delta_counter_grows_per_cycle_without_new_data(req):
    rx = E2EReceiver(req, E2EConfig(max_delta_counter=2, timeout_s=0.2))
    feed(rx, req, [0, 1])  # t = 0.00, 0.01
    assert rx.max_delta_counter(0.01) == 2
    assert rx.max_delta_counter(0.02) == 2  # the next frame is due: nothing missed yet
    assert rx.max_delta_counter(0.05) == 5  # 3 cycles passed without new data
    assert rx.receive(frame(req, 6), 0.05) is E2EStatus.OKSOMELOST  # 4 frames lost
    assert rx.max_delta_counter(0.05) == 2  # back to MaxDeltaCounterInit after new data
    assert rx.receive(frame(req, 10), 0.06) is E2EStatus.WRONGSEQUENCE  # ahead of the time


def test_max_delta_counter_is_capped_at_15(req):
    rx = E2EReceiver(req, E2EConfig(max_delta_counter=2, timeout_s=10.0))
    feed(rx, req, [0, 1])
    assert rx.max_delta_counter(5.0) == 15
    # delta 15 is within MaxDeltaCounter, but 499 cycles without new data exceed
    # MaxNoNewOrRepeatedData (14): the sequence is re-confirmed (SYNC) before it is used
    assert rx.receive(frame(req, 0), 5.0) is E2EStatus.SYNC
    assert rx.receive(frame(req, 1), 5.01) is E2EStatus.OK


def test_repeated_is_no_error_and_does_not_hold_off_nodata(req):
    rx = E2EReceiver(req, E2EConfig(timeout_s=0.05))
    feed(rx, req, [0, 1, 2])  # last new data at 0.02
    for k in range(1, 8):  # a frozen counter: REPEATED every cycle
        t = 0.02 + k * 0.01
        status = rx.receive(frame(req, 2), t)
        if t - 0.02 <= 0.05 + 1e-9:
            assert status is E2EStatus.REPEATED and rx.state is E2EState.VALID
            assert not rx.usable
    assert rx.state is E2EState.INIT  # NODATA fired at 0.08 though frames kept coming
    assert rx.counts["NODATA"] == 1 and rx.counts["ERROR"] == 0


def test_many_cycles_without_new_data_restart_the_sync_phase(req):
    cfg = E2EConfig(max_no_new_or_repeated_data=2, timeout_s=1.0, sync_counter_init=1)
    rx = E2EReceiver(req, cfg)
    feed(rx, req, [0, 1])
    for k in range(3):
        assert rx.receive(frame(req, 1), 0.02 + k * 0.01) is E2EStatus.REPEATED
    assert rx.receive(frame(req, 2), 0.05) is E2EStatus.SYNC  # 3 > MaxNoNewOrRepeatedData
    assert rx.receive(frame(req, 3), 0.06) is E2EStatus.OK


def test_first_frame_after_silence_is_never_used(req):
    rx = E2EReceiver(req, E2EConfig(timeout_s=0.05))
    feed(rx, req, [0, 1, 2])
    assert rx.usable
    # no poll() in between: the frame itself reveals the silence
    assert rx.receive(frame(req, 3), 0.5) is E2EStatus.INITIAL
    assert rx.counts["NODATA"] == 1 and not rx.usable
    assert rx.receive(frame(req, 4), 0.51) is E2EStatus.OK and rx.usable


@pytest.mark.parametrize("r42, init_ok, sync_ok", [(True, False, True), (False, True, False)])
def test_profile_behavior_mapping(req, r42, init_ok, sync_ok):
    rx = E2EReceiver(req, E2EConfig(profile_behavior_r42=r42, min_ok_init=1))
    rx.receive(frame(req, 0), 0.0)
    assert (rx.state is E2EState.VALID) is init_ok  # INITIAL counts as OK only in legacy
    rx = E2EReceiver(req, E2EConfig(profile_behavior_r42=r42, min_ok_init=3, window_size=4))
    feed(rx, req, [0, 1, 9, 10])  # OK, WRONGSEQUENCE, SYNC
    oks = 1 + (1 if not r42 else 0) + (1 if sync_ok else 0)
    assert (rx.state is E2EState.VALID) is (oks >= 3)


def test_counter_wraps(req):
    rx = E2EReceiver(req)
    got = feed(rx, req, [14, 15, 0, 1])
    assert got[1:] == [E2EStatus.OK] * 3


def test_bad_crc_is_error_and_does_not_move_counter(req):
    rx = E2EReceiver(req)
    feed(rx, req, [0, 1])
    bad = bytearray(frame(req, 2))
    bad[0] ^= 0xFF
    assert rx.receive(bytes(bad), 0.03) is E2EStatus.ERROR
    assert rx.receive(frame(req, 2), 0.04) is E2EStatus.OK


def test_wrong_length_is_error(req):
    rx = E2EReceiver(req)
    assert rx.receive(frame(req, 0)[:7], 0.0) is E2EStatus.ERROR


def test_state_machine_valid_after_min_ok_then_invalid_on_burst(req):
    cfg = E2EConfig(max_errors_valid=2, window_size=8, min_ok_init=2, min_ok_invalid=3)
    rx = E2EReceiver(req, cfg)
    rx.receive(frame(req, 0), 0.0)
    assert rx.state is E2EState.INIT and not rx.usable  # NODATA -> INIT, INITIAL not used
    rx.receive(frame(req, 1), 0.01)
    assert rx.state is E2EState.INIT  # INITIAL is no OK (R4.2 mapping): 1 OK < min_ok_init
    rx.receive(frame(req, 2), 0.02)
    assert rx.state is E2EState.VALID and rx.usable  # INIT -> VALID
    # repeats are no errors ...
    rx.receive(frame(req, 2), 0.025)
    assert rx.state is E2EState.VALID and not rx.usable  # but the repeated frame is not used
    rx.receive(frame(req, 3), 0.03)
    assert rx.usable
    # ... a burst of CRC errors is: VALID -> INVALID
    for t in (0.035, 0.036, 0.037):
        rx.receive(b"\x00" * 8, t)
    assert rx.state is E2EState.INVALID and not rx.usable
    # INVALID -> VALID once ErrorCount <= max_errors_invalid (= max_errors_valid) and 3 OKs
    got = [rx.receive(frame(req, c), 0.04 + i * 0.01) and rx.state for i, c in
           enumerate([4, 5, 6, 7, 8, 9])]
    assert got[:3] == [E2EState.INVALID] * 3  # 3 errors still in the window of 8
    assert E2EState.VALID in got
    assert rx.state is E2EState.VALID and rx.usable


def test_init_to_invalid_on_errors(req):
    rx = E2EReceiver(req, E2EConfig(max_errors_init=0, min_ok_init=3))
    rx.receive(frame(req, 0), 0.0)
    rx.receive(b"\x01" * 8, 0.001)
    assert rx.state is E2EState.INVALID


def test_valid_to_invalid_when_ok_count_falls_below_min_ok_valid(req):
    rx = E2EReceiver(req, E2EConfig(window_size=3, min_ok_valid=1))
    feed(rx, req, [0, 1])
    assert rx.state is E2EState.VALID
    # a sender whose counter jumps by 5 every cycle: WRONGSEQUENCE pushes the OKs out
    feed(rx, req, [6, 11, 0], t0=0.02)
    assert rx.state is E2EState.INVALID


def test_timeout_gives_nodata(req):
    rx = E2EReceiver(req, E2EConfig(timeout_s=0.05))
    assert rx.poll(1.0) is None  # never started: nothing to time out
    feed(rx, req, [0, 1, 2])
    assert rx.poll(0.07) is None  # 0.05 after the last frame: not yet
    assert rx.poll(0.0701) is E2EStatus.NODATA
    assert rx.state is E2EState.NODATA and not rx.usable
    assert rx.poll(0.2) is None  # reported once per outage
    assert rx.receive(frame(req, 9), 0.3) is E2EStatus.INITIAL


def test_config_rejects_nonsense():
    for kwargs in ({"max_delta_counter": 0}, {"max_delta_counter": 15}, {"timeout_s": 0},
                   {"timeout_s": True}, {"window_size": 0}, {"min_ok_init": 0},
                   {"min_ok_invalid": 0}, {"max_errors_valid": 8}, {"min_ok_valid": 9},
                   {"max_errors_init": 8}, {"max_errors_invalid": -1}, {"sync_counter_init": 15},
                   {"max_no_new_or_repeated_data": 15}, {"cycle_s": 0}, {"cycle_s": True},
                   {"cycle_tolerance": 1.0}, {"cycle_tolerance": "x"}, {"window_size": 2.5}):
        with pytest.raises(ValueError):
            E2EConfig(**kwargs)


def test_cycle_comes_from_the_dbc_or_the_config(db, req):
    import cantools
    assert E2EReceiver(req)._cycle_s == pytest.approx(0.01)
    assert E2EReceiver(req, E2EConfig(cycle_s=0.1))._cycle_s == pytest.approx(0.1)
    db2 = cantools.database.load_string(
        'VERSION ""\nBU_: A\nBO_ 5 X: 8 A\n SG_ S : 0|8@1+ (1,0) [0|255] "" A\n'
        'BA_DEF_ BO_ "E2E_DataIDList" STRING ;\nBA_DEF_DEF_ "E2E_DataIDList" "";\n'
        'BA_ "E2E_DataIDList" BO_ 5 "0,1,2,3,4,5,6,7,8,9,A,B,C,D,E,F";\n', strict=True)
    msg = db2.messages[0]
    with pytest.raises(ValueError, match="GenMsgCycleTime"):
        E2EReceiver(msg)
    rx = E2EReceiver(msg, E2EConfig(cycle_s=0.02))
    rx.reset()
    assert rx.state is E2EState.NODATA and rx.sync_counter == 0


def test_garbage_alone_never_leaves_nodata(req):
    rx = E2EReceiver(req)
    for i in range(20):
        rx.receive(bytes([i] * 8), i * 0.01)
    assert rx.state is E2EState.NODATA and not rx.usable


def test_message_without_data_ids_is_rejected_up_front(db):
    import cantools
    foreign = cantools.database.load_string(
        'VERSION ""\nBU_: A\nBO_ 5 X: 8 A\n SG_ S : 0|8@1+ (1,0) [0|255] "" A\n', strict=True)
    with pytest.raises(ValueError, match="not E2E protected"):
        E2EReceiver(foreign.messages[0])


@settings(max_examples=300, deadline=None)
@given(st.lists(st.binary(min_size=0, max_size=9), max_size=40))
def test_random_payloads_never_usable(db, payloads):
    """Random bytes essentially never carry a valid CRC; even when one does by chance, a single
    frame cannot make the receiver usable (INITIAL is never used)."""
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    rx = E2EReceiver(req)
    for i, p in enumerate(payloads):
        rx.receive(p, i * 0.01)
        if rx.usable:
            assert rx.counts["INITIAL"] + rx.counts["OK"] + rx.counts["OKSOMELOST"] >= 2


# -- tests added for surviving mutants (docs/mutation-report.md) ---------------------------------
def test_protect_clears_the_whole_counter_nibble_and_keeps_two_byte_payloads(req):
    data = protect(req, bytes([0, 0xFF] + [0] * 6), 0)
    assert data[1] == 0xF0  # high nibble kept, low nibble exactly the counter
    assert protect(req, b"\x00\x00", 1)[1] == 1  # 2 bytes are enough for Profile 2


def test_sync_threshold_counts_no_new_data_exactly(req):
    # MaxNoNewOrRepeatedData 0: the first frame after INITIAL is OK (counter reset to 0), ...
    rx = E2EReceiver(req, E2EConfig(max_no_new_or_repeated_data=0, timeout_s=1.0))
    assert feed(rx, req, [0, 1, 2]) == [E2EStatus.INITIAL, E2EStatus.OK, E2EStatus.OK]
    # ... 2 repeats with MaxNoNewOrRepeatedData 2 are still fine, 3 are not
    for repeats, expect in ((2, E2EStatus.OK), (3, E2EStatus.SYNC)):
        rx = E2EReceiver(req, E2EConfig(max_no_new_or_repeated_data=2, timeout_s=1.0))
        feed(rx, req, [0, 1])
        for k in range(repeats):
            rx.receive(frame(req, 1), 0.011 + k * 0.001)
        assert rx.receive(frame(req, 2), 0.02) is expect


def test_no_new_data_counter_saturates_at_14(req):
    rx = E2EReceiver(req, E2EConfig(max_no_new_or_repeated_data=14, timeout_s=1.0))
    feed(rx, req, [0, 1])
    for k in range(20):  # 20 repeats within one cycle: the counter stops at 14 (<= 14: no SYNC)
        rx.receive(frame(req, 1), 0.0101 + k * 0.0001)
    assert rx.receive(frame(req, 2), 0.02) is E2EStatus.OK


def test_config_boundaries_and_messages():
    """Every limit accepted exactly at its edge and refused one beyond, naming the field."""
    E2EConfig(window_size=1, max_errors_valid=0, min_ok_init=1, min_ok_invalid=1, min_ok_valid=0,
              max_errors_init=0, max_errors_invalid=0, max_no_new_or_repeated_data=0,
              sync_counter_init=0, cycle_tolerance=0.0, max_delta_counter=1)
    E2EConfig(window_size=8, max_errors_valid=7, max_errors_init=7, max_errors_invalid=7,
              min_ok_valid=8, min_ok_init=8, min_ok_invalid=8, max_no_new_or_repeated_data=14,
              sync_counter_init=14, max_delta_counter=14, cycle_s=1e9)
    for kwargs, field in (({"window_size": 0}, "window_size"), ({"min_ok_init": 9}, "min_ok_init"),
                          ({"min_ok_invalid": 0}, "min_ok_invalid"),
                          ({"max_errors_valid": 8}, "max_errors_valid"),
                          ({"max_errors_init": 8}, "max_errors_init"),
                          ({"min_ok_valid": -1}, "min_ok_valid"),
                          ({"max_no_new_or_repeated_data": -1}, "max_no_new_or_repeated_data"),
                          ({"timeout_s": 0}, "timeout_s"), ({"cycle_s": float("inf")}, "cycle_s"),
                          ({"cycle_tolerance": -0.1}, "cycle_tolerance")):
        with pytest.raises(ValueError, match=f"^{field} must"):
            E2EConfig(**kwargs)


def test_reset_starts_over_with_an_initial_frame(req):
    rx = E2EReceiver(req)
    feed(rx, req, [0, 1, 2])
    rx.reset()
    assert rx.last_status is E2EStatus.NODATA and not rx.usable
    assert rx.receive(frame(req, 3), 0.03) is E2EStatus.INITIAL


def test_window_holds_exactly_window_size_statuses(req):
    rx = E2EReceiver(req, E2EConfig(window_size=2, max_errors_valid=1, min_ok_valid=0,
                                    min_ok_invalid=1))
    feed(rx, req, [0, 1])
    rx.receive(b"\x00" * 8, 0.02)
    assert rx.state is E2EState.VALID  # 1 error of 2
    rx.receive(b"\x00" * 8, 0.021)
    assert rx.state is E2EState.INVALID  # 2 errors of 2


def test_init_tolerates_exactly_max_errors_init(req):
    rx = E2EReceiver(req, E2EConfig(max_errors_init=1, min_ok_init=3))
    rx.receive(frame(req, 0), 0.0)
    rx.receive(b"\x00" * 8, 0.001)
    assert rx.state is E2EState.INIT  # 1 error: still allowed
    rx.receive(b"\x00" * 8, 0.002)
    assert rx.state is E2EState.INVALID


# -- data_id_list / protect: malformed attributes and short payloads (mutation report) -----------
IDS_256 = ",".join(f"0x{i:02X}" for i in range(0x10, 0x20))


def _with_ids(tmp_path, value: str):
    """Message 256 of a copy of dbc/vcas.dbc whose E2E_DataIDList is ``value`` (loaded with plain
    cantools: dbc.load_database would refuse the broken contract before data_id_list is reached)."""
    import cantools

    from tests.conftest import dbc_variant
    path = dbc_variant(tmp_path, f'BO_ 256 "{IDS_256}"', f'BO_ 256 "{value}"')
    return cantools.database.load_file(str(path)).get_message_by_frame_id(256)


@pytest.mark.parametrize("value", ["", "   "])
def test_an_empty_data_id_list_means_not_protected(tmp_path, value):
    assert data_id_list(_with_ids(tmp_path, value)) is None


def test_a_message_without_dbc_specifics_is_not_protected():
    import cantools
    msg = cantools.database.can.Message(frame_id=0x123, name="PLAIN", length=8, signals=[])
    assert msg.dbc is None  # e.g. a message built in code or read from another format
    assert data_id_list(msg) is None


@pytest.mark.parametrize("ids,ok", [
    ([0x00] * 15 + [0xFF], True),  # both ends of a byte
    ([0x10] * 15 + [0x100], False),  # 16 entries, one beyond a byte
    ([0x10] * 15, False),  # 15 entries, all in range
    ([0x10] * 17, False),
])
def test_data_id_list_needs_exactly_16_bytes(tmp_path, ids, ok):
    msg = _with_ids(tmp_path, ",".join(f"0x{i:02X}" for i in ids))
    if ok:
        assert data_id_list(msg) == tuple(ids)
    else:
        with pytest.raises(ValueError, match=f"^{msg.name}: E2E_DataIDList must hold 16 bytes, "
                                             f"has {len(ids)}$"):
            data_id_list(msg)


def test_data_id_list_that_is_not_hex_is_named(tmp_path):
    msg = _with_ids(tmp_path, "0x10,zz," + IDS_256[10:])
    with pytest.raises(ValueError, match=f"^{msg.name}: E2E_DataIDList is not comma-separated hex "
                                         "bytes$"):
        data_id_list(msg)


@pytest.mark.parametrize("payload", [b"", b"\x00"])
def test_protect_refuses_a_payload_shorter_than_two_bytes(req, payload):
    with pytest.raises(ValueError, match="^E2E Profile 2 needs at least 2 bytes$"):
        protect(req, payload, 0)


# -- survivors of the fresh mutmut run on dbc/e2e.py (docs/mutation-report.md) -------------------
@pytest.mark.parametrize("payload", [b"", b"\x00"])
def test_check_crc_refuses_a_payload_shorter_than_two_bytes(req, payload):
    assert check_crc(req, payload) is False


def test_check_crc_accepts_a_valid_two_byte_payload(req):
    assert check_crc(req, protect(req, b"\x00\x00", 5)) is True


def test_config_window_size_limits_and_types():
    assert E2EConfig(window_size=64).window_size == 64
    for bad in (65, True, 8.0, "8"):
        with pytest.raises(ValueError, match="^window_size must"):
            E2EConfig(window_size=bad)
    with pytest.raises(ValueError, match=r"^cycle_s must be > 0 \(or None: the DBC cycle time\)$"):
        E2EConfig(cycle_s=0.0)


def test_after_reset_there_is_no_reference_time_and_no_outage_to_report(req):
    rx = E2EReceiver(req)
    feed(rx, req, [0, 1, 2])
    rx.reset()
    assert rx.last_rx_s is None and rx.missed_cycles(5.0) == 0
    assert rx.max_delta_counter(5.0) == rx.config.max_delta_counter
    nodata = rx.counts["NODATA"]
    assert rx.poll(5.0) is None and rx.counts["NODATA"] == nodata  # NODATA already; not again


def test_valid_stays_valid_with_exactly_min_ok_valid_oks_in_the_window(req):
    rx = E2EReceiver(req, E2EConfig(window_size=2, max_errors_valid=1, min_ok_valid=1,
                                    min_ok_invalid=1))
    feed(rx, req, [0, 1])
    assert rx.state is E2EState.VALID
    rx.receive(b"\x00" * 8, 0.02)  # window [OK, ERROR]: 1 OK = min_ok_valid
    assert rx.state is E2EState.VALID


def test_invalid_recovers_with_exactly_min_ok_invalid_oks_in_the_window(req):
    rx = E2EReceiver(req, E2EConfig(window_size=2, max_errors_valid=0, min_ok_valid=1,
                                    min_ok_invalid=2))
    feed(rx, req, [0, 1])
    rx.receive(b"\x00" * 8, 0.02)
    assert rx.state is E2EState.INVALID
    rx.receive(frame(req, 2), 0.03)
    assert rx.state is E2EState.INVALID  # window [ERROR, OK]
    rx.receive(frame(req, 3), 0.04)
    assert rx.state is E2EState.VALID  # window [OK, OK]: 2 = min_ok_invalid
