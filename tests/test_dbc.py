"""The DBC is the contract: it loads strictly, round-trips, and holds what the code relies on."""
from __future__ import annotations

import cantools
import pytest

from actuation.command import BrakeReason, RequestMode
from dbc import DBC_PATH, REQUIRED_SIGNALS, ContractError, load_database, validate_contract
from dbc.e2e import data_id_list
from dbc.secoc import secoc_layouts
from vcas.types import RiskReason


def test_loads_strict_and_round_trips(db):
    again = cantools.database.load_string(db.as_dbc_string(), database_format="dbc", strict=True)
    assert [m.name for m in again.messages] == [m.name for m in db.messages]
    for m1 in db.messages:
        m2 = again.get_message_by_name(m1.name)
        assert (m1.frame_id, m1.length, m1.cycle_time, m1.senders) == \
               (m2.frame_id, m2.length, m2.cycle_time, m2.senders)
        assert data_id_list(m1) == data_id_list(m2)
        for s1 in m1.signals:
            s2 = m2.get_signal_by_name(s1.name)
            assert (s1.start, s1.length, s1.byte_order, s1.is_signed, s1.scale, s1.offset,
                    s1.minimum, s1.maximum, s1.unit, s1.choices, s1.comment) == \
                   (s2.start, s2.length, s2.byte_order, s2.is_signed, s2.scale, s2.offset,
                    s2.minimum, s2.maximum, s2.unit, s2.choices, s2.comment)


def test_bus_is_500k_can20_standard_ids(db):
    assert db.dbc.attributes["Baudrate"].value == 500000
    assert {n.name for n in db.nodes} == {"VCAS", "BRAKE_ECU", "VEHICLE"}
    for m in db.messages:
        assert not m.is_extended_frame and m.frame_id < 0x800 and m.length == 8
        assert not m.is_fd


@pytest.mark.parametrize("name,cycle_ms,sender", [
    ("VCAS_BRAKE_REQUEST", 10, "VCAS"), ("BRAKE_ECU_STATUS", 10, "BRAKE_ECU"),
    ("VCAS_HEARTBEAT", 100, "VCAS"), ("VEHICLE_DYNAMICS", 10, "VEHICLE"),
])
def test_cycle_times_and_senders(db, name, cycle_ms, sender):
    m = db.get_message_by_name(name)
    assert m.cycle_time == cycle_ms
    assert m.senders == [sender]


def test_every_signal_has_comment_and_units_where_physical(db):
    physical = {"TARGET_DECEL": "m/s^2", "CONFIDENCE": "%", "PWM_DUTY": "%", "TTC": "s",
                "ACTUAL_DECEL": "m/s^2", "BRAKE_PRESSURE": "bar", "COMMANDED_DECEL": "m/s^2",
                "EGO_SPEED": "km/h", "EGO_ACCEL": "m/s^2", "BRAKE_PEDAL": "%",
                "ACCEL_PEDAL": "%", "PERCEPTION_RATE": "Hz"}
    for m in db.messages:
        assert m.comment
        for s in m.signals:
            assert s.comment, f"{m.name}.{s.name} has no CM_"
            if s.name in physical:
                assert s.unit == physical[s.name], f"{m.name}.{s.name}"


def test_e2e_layout_crc_byte0_counter_low_nibble(db):
    for m in map(db.get_message_by_name, REQUIRED_SIGNALS):  # SecOC frames carry no E2E
        crc, ctr = m.get_signal_by_name("CRC"), m.get_signal_by_name("COUNTER")
        assert (crc.start, crc.length, crc.byte_order) == (0, 8, "little_endian")
        assert (ctr.start, ctr.length, ctr.byte_order) == (8, 4, "little_endian")
        ids = data_id_list(m)
        assert ids is not None and len(ids) == 16 and len(set(ids)) == 16


def test_data_id_lists_are_unique_across_messages(db):
    seen = set()
    for m in map(db.get_message_by_name, REQUIRED_SIGNALS):
        ids = set(data_id_list(m))
        assert not ids & seen, "a frame of one id must never verify as another"
        seen |= ids


def test_target_decel_range_and_resolution(db):
    s = db.get_message_by_name("VCAS_BRAKE_REQUEST").get_signal_by_name("TARGET_DECEL")
    assert s.scale <= 0.05 and s.minimum == 0 and s.maximum >= 10
    assert (2 ** s.length - 1) * s.scale >= s.maximum


def test_ttc_has_a_none_value(db):
    s = db.get_message_by_name("VCAS_BRAKE_REQUEST").get_signal_by_name("TTC")
    assert "NONE" in [str(v) for v in s.choices.values()]


def test_enums_match_the_code(db):
    req = db.get_message_by_name("VCAS_BRAKE_REQUEST")
    modes = {v: str(n) for v, n in req.get_signal_by_name("REQUEST_MODE").choices.items()}
    assert modes == {m.value: m.name for m in RequestMode}
    reasons = {v: str(n) for v, n in req.get_signal_by_name("REASON").choices.items()}
    assert reasons == {r.value: r.name for r in BrakeReason}
    for r in RiskReason:
        assert BrakeReason[r.name].value == r.value
    status = db.get_message_by_name("BRAKE_ECU_STATUS")
    states = [str(n) for n in status.get_signal_by_name("ECU_STATE").choices.values()]
    assert states == ["INIT", "STANDBY", "ACTIVE", "TIMEOUT", "OVERRIDE", "FAULT"]
    rejects = {str(n) for n in status.get_signal_by_name("REJECT_REASON").choices.values()}
    assert {"NONE", "CRC", "COUNTER", "TIMEOUT", "RANGE", "NOT_ARMED", "DRIVER_OVERRIDE",
            "SECOND_SENDER"} <= rejects


def test_missing_signal_is_named(tmp_path):
    text = DBC_PATH.read_text().replace(" SG_ TARGET_DECEL : 16|10@1+ (0.02,0) [0|12] \"m/s^2\" BRAKE_ECU\n", "")
    bad = tmp_path / "bad.dbc"
    bad.write_text(text)
    with pytest.raises(ContractError, match="VCAS_BRAKE_REQUEST lacks required signal TARGET_DECEL"):
        load_database(bad)


@pytest.mark.parametrize("old, new, message", [
    ('BA_ "E2E_DataIDList" BO_ 257 "0x20,', 'BA_ "E2E_DataIDList" BO_ 257 "', "must hold 16 bytes"),
    ('BA_ "E2E_DataIDList" BO_ 288 "0x30,', 'BA_ "E2E_DataIDList" BO_ 288 "zz,', "not comma-separated hex"),
])
def test_malformed_data_id_list_breaks_the_contract(tmp_path, old, new, message):
    text = DBC_PATH.read_text()
    assert old in text
    bad = tmp_path / "bad.dbc"
    bad.write_text(text.replace(old, new))
    with pytest.raises(ContractError, match=message):
        load_database(bad)


def test_missing_data_id_list_breaks_the_contract(tmp_path):
    lines = [ln for ln in DBC_PATH.read_text().splitlines(keepends=True)
             if not ln.startswith('BA_ "E2E_DataIDList" BO_ 784 ')]
    bad = tmp_path / "bad.dbc"
    bad.write_text("".join(lines))
    with pytest.raises(ContractError, match="VCAS_HEARTBEAT has no E2E_DataIDList attribute"):
        load_database(bad)


def test_unparsable_dbc_is_one_line(tmp_path):
    bad = tmp_path / "broken.dbc"
    bad.write_text("BO_ 1 X: 8 Y\n SG_ oops\n")
    with pytest.raises(ContractError) as exc:
        load_database(bad)
    assert "broken.dbc" in str(exc.value) and "\n" not in str(exc.value)


def test_missing_file(tmp_path):
    with pytest.raises(ContractError, match="not found"):
        load_database(tmp_path / "nope.dbc")


def test_required_signals_cover_all_messages(db):
    secoc = {n for lay in secoc_layouts(db).values() for n in (lay.auth_name, lay.sync_name)}
    assert set(REQUIRED_SIGNALS) | secoc == {m.name for m in db.messages}
    validate_contract(db)
