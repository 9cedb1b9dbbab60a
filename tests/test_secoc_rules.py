"""The SecOC rules of the contract at their edges, the layout read from the DBC, the raw-field
codec on any frame layout, the authenticator input at every freshness width, and key files that
read the same whatever the locale and time zone of the node.

`tests/test_secoc.py` covers the common cases; this file is what mutation testing of
`dbc/secoc.py` showed the suite did not pin down (see docs/mutation-report.md).
"""
from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import cantools
import pytest
from cantools.database.can import Message, Signal
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc import ContractError, load_database
from dbc.secoc import (PROTECTED, KeyRing, RawFields, SecOCKey, authenticator_input,
                       load_key_file, secoc_layouts, write_key_file)

from conftest import dbc_variant, fresh_dbc

REPO = Path(__file__).resolve().parents[1]
REQ = "message VCAS_BRAKE_REQUEST: "

# the DBC lines the variants below change (each must be in the DBC exactly once)
DATA_ID = 'BA_ "SecOC_DataID" BO_ 256 4352;'
SYNC_DATA_ID = 'BA_ "SecOC_DataID" BO_ 1792 5888;'
FV_LENGTH = 'BA_ "SecOC_FreshnessLength" BO_ 256 48;'
WINDOW = 'BA_ "SecOC_AcceptanceWindow" BO_ 256 200;'
PAIR = 'BA_ "SecOC_PairTimeout" BO_ 256 10;'
SYNC_PERIOD = 'BA_ "SecOC_SyncPeriod" BO_ 256 1000;'
AUTH_SIGNALS = ('BO_ 258 VCAS_BRAKE_REQUEST_AUTH: 8 VCAS\n'
                ' SG_ FRESHNESS : 0|12@1+ (1,0) [0|4095] "" BRAKE_ECU\n'
                ' SG_ KEY_ID : 12|4@1+ (1,0) [0|15] "" BRAKE_ECU\n'
                ' SG_ MAC : 23|48@0+ (1,0) [0|281474976710655] "" BRAKE_ECU\n')
SYNC_BO = "BO_ 1792 VCAS_BRAKE_REQUEST_SYNC: 8 VCAS"
SYNC_FV = ('BO_ 1792 VCAS_BRAKE_REQUEST_SYNC: 8 VCAS\n'
           ' SG_ FRESHNESS : 7|48@0+ (1,0) [0|281474976710655] "" BRAKE_ECU')


def _variant(tmp_path, *edits):
    """The contract DBC with each (old, new) of ``edits`` replaced (conftest.dbc_variant)."""
    return dbc_variant(tmp_path, *edits[0], *edits[1:])


def _sync_fv(bits: int):
    return (SYNC_FV, SYNC_FV.replace("7|48@0+ (1,0) [0|281474976710655]",
                                     f"7|{bits}@0+ (1,0) [0|{2 ** bits - 1}]"))


def _mac(bits: int, start: int = 23, order: int = 0):
    return (AUTH_SIGNALS, AUTH_SIGNALS.replace("23|48@0+ (1,0) [0|281474976710655]",
                                       f"{start}|{bits}@{order}+ (1,0) [0|{2 ** bits - 1}]"))


# -- the rules, each at the edge where it starts refusing --------------------------------------
@pytest.mark.parametrize("edits, error", [
    pytest.param([(DATA_ID, "")], "SecOC_DataID must be 1..65535", id="data-id-missing"),
    pytest.param([(DATA_ID, DATA_ID.replace("4352", "0"))], "SecOC_DataID must be 1..65535",
                 id="data-id-0"),
    pytest.param([(DATA_ID, DATA_ID.replace("4352", "65536"))],
                 "SecOC_DataID must be 1..65535", id="data-id-65536"),
    pytest.param([(AUTH_SIGNALS, AUTH_SIGNALS.replace("KEY_ID", "KEY_NO"))],
                 "authenticator VCAS_BRAKE_REQUEST_AUTH lacks signal KEY_ID", id="no-key-id"),
    pytest.param([(SYNC_BO, SYNC_BO.replace(": 8 ", ": 6 "))],
                 "authenticator and sync frames must be 8 bytes", id="sync-6-bytes"),
    pytest.param([(SYNC_BO, "BO_ 1792 VCAS_BRAKE_REQUEST_SYNC: 8 BRAKE_ECU")],
                 "VCAS_BRAKE_REQUEST_AUTH and VCAS_BRAKE_REQUEST_SYNC must have the sender of "
                 "VCAS_BRAKE_REQUEST", id="sync-other-sender"),
    pytest.param([(FV_LENGTH, "")], "SecOC_FreshnessLength must be 16..64 bits",
                 id="fv-length-missing"),
    pytest.param([(FV_LENGTH, FV_LENGTH.replace("48", "15")), _sync_fv(15)],
                 "SecOC_FreshnessLength must be 16..64 bits", id="fv-length-15"),
    pytest.param([(FV_LENGTH, FV_LENGTH.replace("48", "65"))],
                 "SecOC_FreshnessLength must be 16..64 bits", id="fv-length-65"),
    # a 16-bit truncated value as long as the full one (MAC 40 bits, KEY_ID in the last byte)
    pytest.param([(FV_LENGTH, FV_LENGTH.replace("48", "16")), _sync_fv(16),
                  (AUTH_SIGNALS, AUTH_SIGNALS
                   .replace("0|12@1+ (1,0) [0|4095]", "0|16@1+ (1,0) [0|65535]")
                   .replace("KEY_ID : 12|4@1+", "KEY_ID : 56|4@1+")
                   .replace("23|48@0+ (1,0) [0|281474976710655]",
                            "23|40@0+ (1,0) [0|1099511627775]"))],
                 "truncated FRESHNESS must be shorter than the full value", id="fv-tx-equal"),
    pytest.param([_mac(31)], "MAC must be 32..128 bits", id="mac-31"),
    pytest.param([_mac(48, start=16, order=1)], "MAC must be big-endian (leading CMAC bits)",
                 id="mac-little-endian"),
    pytest.param([(WINDOW, "")], "SecOC_AcceptanceWindow must be 1..2047 for a 12-bit FRESHNESS",
                 id="window-missing"),
    pytest.param([(WINDOW, WINDOW.replace("200", "0"))],
                 "SecOC_AcceptanceWindow must be 1..2047 for a 12-bit FRESHNESS", id="window-0"),
    pytest.param([(PAIR, "")], "SecOC_PairTimeout must be > 0 ms", id="pair-missing"),
    pytest.param([(SYNC_PERIOD, "")], "SecOC_SyncPeriod must be > 0 ms", id="sync-period-missing"),
    pytest.param([(SYNC_PERIOD, SYNC_PERIOD.replace("1000", "0"))],
                 "SecOC_SyncPeriod must be > 0 ms", id="sync-period-0"),
    pytest.param([(SYNC_DATA_ID, "")], "sync VCAS_BRAKE_REQUEST_SYNC needs its own SecOC_DataID",
                 id="sync-id-missing"),
    pytest.param([(SYNC_DATA_ID, SYNC_DATA_ID.replace("5888", "0"))],
                 "sync VCAS_BRAKE_REQUEST_SYNC needs its own SecOC_DataID", id="sync-id-0"),
    pytest.param([(SYNC_DATA_ID, SYNC_DATA_ID.replace("5888", "65536"))],
                 "sync VCAS_BRAKE_REQUEST_SYNC needs its own SecOC_DataID", id="sync-id-65536"),
])
def test_each_secoc_rule_refuses_with_its_own_line(tmp_path, edits, error):
    path = _variant(tmp_path, *edits)
    with pytest.raises(ContractError) as exc:
        load_database(path)
    assert str(exc.value) == f"{path}: {REQ}{error}"


def test_a_data_id_used_twice_names_both_messages(tmp_path):
    old = 'BA_ "SecOC_DataID" BO_ 288 4384;'
    path = _variant(tmp_path, (old, old.replace("4384", "4352")))
    with pytest.raises(ContractError) as exc:
        load_database(path)
    assert str(exc.value) == (f"{path}: message VEHICLE_DYNAMICS: SecOC data id 0x1100 also "
                              f"used by VCAS_BRAKE_REQUEST")


@pytest.mark.parametrize("edits, field, value", [
    pytest.param([(DATA_ID, DATA_ID.replace("4352", "1"))], "data_id", 1, id="data-id-1"),
    pytest.param([(DATA_ID, DATA_ID.replace("4352", "65535"))], "data_id", 65535,
                 id="data-id-65535"),
    pytest.param([(SYNC_DATA_ID, SYNC_DATA_ID.replace("5888", "1"))], "sync_data_id", 1,
                 id="sync-id-1"),
    pytest.param([(SYNC_DATA_ID, SYNC_DATA_ID.replace("5888", "65535"))], "sync_data_id", 65535,
                 id="sync-id-65535"),
    pytest.param([(FV_LENGTH, FV_LENGTH.replace("48", "16")), _sync_fv(16)], "freshness_bits", 16,
                 id="fv-length-16"),
    pytest.param([(FV_LENGTH, FV_LENGTH.replace("48", "64")), _sync_fv(64)], "freshness_bits", 64,
                 id="fv-length-64"),
    pytest.param([_mac(32)], "mac_tx_bits", 32, id="mac-32"),
    pytest.param([(WINDOW, WINDOW.replace("200", "1"))], "acceptance_window", 1, id="window-1"),
    pytest.param([(WINDOW, WINDOW.replace("200", "2047"))], "acceptance_window", 2047,
                 id="window-2047"),
    pytest.param([(PAIR, PAIR.replace("10", "1"))], "pair_timeout_s", 0.001, id="pair-1ms"),
    pytest.param([(SYNC_PERIOD, SYNC_PERIOD.replace("1000", "1"))], "sync_period_s", 0.001,
                 id="sync-period-1ms"),
])
def test_each_rule_accepts_its_edge(tmp_path, edits, field, value):
    db = load_database(_variant(tmp_path, *edits))
    assert getattr(secoc_layouts(db)["VCAS_BRAKE_REQUEST"], field) == value


# -- the layout is the DBC's ---------------------------------------------------------------------
@pytest.mark.parametrize("name, frame_id, data_id, auth, auth_id, sync, sync_id, sync_data_id", [
    ("VCAS_BRAKE_REQUEST", 256, 4352, "VCAS_BRAKE_REQUEST_AUTH", 258, "VCAS_BRAKE_REQUEST_SYNC",
     1792, 5888),
    ("BRAKE_ECU_STATUS", 257, 4353, "BRAKE_ECU_STATUS_AUTH", 259, "BRAKE_ECU_STATUS_SYNC",
     1793, 5889),
    ("VEHICLE_DYNAMICS", 288, 4384, "VEHICLE_DYNAMICS_AUTH", 289, "VEHICLE_DYNAMICS_SYNC",
     1794, 5890),
])
def test_layout_holds_the_ids_names_and_windows_of_the_dbc(db, name, frame_id, data_id, auth,
                                                           auth_id, sync, sync_id, sync_data_id):
    lay = secoc_layouts(db)[name]
    assert (lay.name, lay.frame_id, lay.data_id) == (name, frame_id, data_id)
    assert (lay.auth_name, lay.auth_frame_id) == (auth, auth_id)
    assert (lay.sync_name, lay.sync_frame_id, lay.sync_data_id) == (sync, sync_id, sync_data_id)
    assert lay.auth_message is db.get_message_by_name(auth)
    assert lay.sync_message is db.get_message_by_name(sync)
    assert (lay.freshness_bits, lay.freshness_tx_bits, lay.key_id_bits, lay.mac_tx_bits) == \
        (48, 12, 4, 48)
    assert lay.freshness_max == 2 ** 48 - 1
    assert (lay.acceptance_window, lay.pair_timeout_s, lay.sync_period_s) == (200, 0.010, 1.0)
    full = 0xA1B2C3D4E5F6
    assert lay.sync_fields.unpack(lay.sync_message.encode({"FRESHNESS": full})) == \
        {"FRESHNESS": full}


def test_protected_messages_after_plain_ones_are_all_found(tmp_path):
    # a DBC lists its messages in any order: a plain message first must not hide the rest
    first = 'BO_ 256 VCAS_BRAKE_REQUEST: 8 VCAS'
    plain = 'BO_ 1024 OTHER_NODE_STATUS: 8 VCAS\n SG_ X : 0|8@1+ (1,0) [0|255] "" BRAKE_ECU\n\n'
    db = load_database(_variant(tmp_path, (first, plain + first)))
    assert db.messages[0].name == "OTHER_NODE_STATUS"
    assert set(secoc_layouts(db)) == set(PROTECTED)


def test_layouts_are_built_once_per_database():
    # the 10 ms path of both ends asks for the layouts every frame: it must not rebuild them
    db = fresh_dbc()
    first = secoc_layouts(db)
    assert set(first) == set(PROTECTED)
    assert secoc_layouts(db) is first


def test_a_database_without_secoc_attributes_has_no_protected_message():
    # e.g. a DBC of another bus, or one built in code: nothing to protect, nothing raised
    msg = Message(0x123, "OTHER", 8, [Signal("X", 0, 8)])
    assert secoc_layouts(cantools.database.can.Database(messages=[msg])) == {}


# -- the raw-field codec on layouts the contract does not use (yet) ------------------------------
def _frame(length, specs):
    return Message(0x321, "F", length, [Signal(n, start, bits, byte_order=order)
                                        for n, start, bits, order in specs])


FRAMES = [
    # two Motorola fields and one Intel field in one frame
    _frame(8, [("A", 7, 12, "big_endian"), ("B", 19, 20, "big_endian"),
               ("C", 48, 16, "little_endian")]),
    # a short frame, fields that cross bytes in both orders
    # (B's start bit 17 is in byte 2: a start bit's byte and bit are both in the numbering)
    _frame(5, [("A", 3, 9, "little_endian"), ("B", 17, 13, "big_endian"),
               ("C", 12, 4, "little_endian")]),
    # one field filling a whole frame, Motorola
    _frame(8, [("A", 7, 64, "big_endian")]),
]


@settings(max_examples=200, deadline=None)
@given(which=st.integers(0, len(FRAMES) - 1), values=st.lists(st.integers(0, 2 ** 64 - 1),
                                                              min_size=3, max_size=3),
       raw=st.binary(min_size=8, max_size=8))
def test_raw_fields_match_cantools_on_any_layout(which, values, raw):
    msg = FRAMES[which]
    fields = RawFields(msg, [s.name for s in msg.signals])
    vals = {s.name: v % 2 ** s.length for s, v in zip(msg.signals, values)}
    assert fields.pack(vals) == msg.encode(vals, scaling=False)
    data = raw[:msg.length]
    assert fields.unpack(data) == msg.decode(data, scaling=False, decode_choices=False)


def test_raw_fields_refuse_scaled_or_signed_signals():
    from cantools.database.conversion import BaseConversion

    scaled = Message(1, "M", 8, [Signal("S", 0, 8, conversion=BaseConversion.factory(scale=2))])
    signed = Message(2, "N", 8, [Signal("S", 0, 8, is_signed=True)])
    offset = Message(3, "O", 8, [Signal("S", 0, 8, conversion=BaseConversion.factory(offset=1))])
    for msg in (scaled, signed, offset):
        with pytest.raises(ValueError, match=f"{msg.name}.S must be an unsigned raw value"):
            RawFields(msg, ["S"])


# -- the authenticator input at every width ------------------------------------------------------
def _cantools_secured(payload_len, fv_bits, data_id):
    from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics
    from cantools.database.can.formats.arxml.secoc_properties import AutosarSecOCProperties

    spec = AutosarMessageSpecifics()
    spec._secoc = AutosarSecOCProperties(
        auth_algorithm_name="CMAC/AES-128", freshness_algorithm_name="VCAS-FVM",
        payload_length=payload_len, data_id=data_id, auth_tx_bit_length=32,
        freshness_bit_length=fv_bits, freshness_tx_bit_length=min(fv_bits, 8))
    return Message(frame_id=0x100, name="M", length=payload_len + 8, signals=[],
                   autosar_specifics=spec)


@settings(max_examples=300, deadline=None)
@given(data=st.data(), payload=st.binary(min_size=1, max_size=8),
       fv_bits=st.integers(1, 64), data_id=st.integers(0, 0xFFFF))
def test_authenticator_input_equals_cantools_at_every_freshness_width(data, payload, fv_bits,
                                                                       data_id):
    from cantools.autosar.secoc import compute_authenticator

    fv = data.draw(st.integers(0, 2 ** fv_bits - 1))
    seen = []
    compute_authenticator(payload, _cantools_secured(len(payload), fv_bits, data_id),
                          lambda _m, auth_data, _fv: seen.append(bytes(auth_data)), fv)
    assert authenticator_input(data_id, payload, fv, fv_bits) == seen[0]


@given(fv=st.integers(0, 2 ** 48 - 1), high=st.integers(1, 2 ** 16),
       payload=st.binary(min_size=8, max_size=8))
def test_authenticator_input_uses_only_the_freshness_bits_it_is_given(fv, high, payload):
    assert authenticator_input(0x1100, payload, fv + (high << 48), 48) == \
        authenticator_input(0x1100, payload, fv, 48)


# -- keys: the same ring whatever the node's clock zone and locale -------------------------------
@pytest.fixture
def time_zone(monkeypatch):
    """Run under a time zone far from UTC (as a Jetson set to local time is)."""
    monkeypatch.setenv("TZ", "IST-5:30")  # POSIX form: UTC+5:30 without a tz database
    time.tzset()
    yield
    monkeypatch.undo()
    time.tzset()


def test_rotation_end_is_utc_in_the_file_whatever_the_local_zone(tmp_path, time_zone):
    assert time.localtime(0).tm_gmtoff == 19800  # the zone is in effect
    until = 2_000_000_000.0  # 2033-05-18T03:33:20Z
    ring = KeyRing(SecOCKey(2, bytes(16)), (SecOCKey(1, bytes(range(16)), until),))
    write_key_file(tmp_path / "k.key", ring)
    obj = json.loads((tmp_path / "k.key").read_text())
    assert obj["previous"][0]["accept_until"] == "2033-05-18T03:33:20Z"
    assert load_key_file(tmp_path / "k.key").previous[0].accept_until == until


def test_accepted_without_a_time_uses_the_wall_clock():
    now = time.time()
    live, done = SecOCKey(2, b"L" * 16, now + 3600), SecOCKey(3, b"D" * 16, now - 1)
    assert KeyRing(SecOCKey(1, b"C" * 16), (live, done)).accepted() == {1: b"C" * 16,
                                                                         2: b"L" * 16}


def test_single_key_ring_is_the_first_key_vcas_keys_new_writes():
    ring = KeyRing.single(b"K" * 16)
    assert ring.current == SecOCKey(1, b"K" * 16) and ring.previous == () and ring.role == ""


def test_a_minimal_hand_written_key_file_loads(tmp_path):
    # only format, key_id and key: no previous keys, no role
    p = tmp_path / "min.key"
    p.write_text(json.dumps({"format": "vcas-secoc-key 1", "key_id": 4, "key": "ab" * 16}))
    p.chmod(0o600)
    assert load_key_file(p) == KeyRing(SecOCKey(4, bytes([0xAB] * 16)), (), "")


def test_a_utf8_key_file_loads_under_an_ascii_locale(tmp_path):
    # a service started without LANG (C locale, no UTF-8 coercion) still reads a key file a
    # person edited with a UTF-8 editor
    p = tmp_path / "k.key"
    p.write_bytes(json.dumps({"format": "vcas-secoc-key 1", "key_id": 1, "key": "00" * 16,
                              "role": "Bremsgerät"}, ensure_ascii=False).encode("utf-8"))
    p.chmod(0o600)
    env = dict(os.environ, LC_ALL="C", PYTHONUTF8="0", PYTHONCOERCECLOCALE="0",
               PYTHONPATH=str(REPO))
    out = subprocess.run(
        [sys.executable, "-c", "import locale, sys; from dbc.secoc import load_key_file; "
         "print(locale.getpreferredencoding(False), ascii(load_key_file(sys.argv[1]).role))",
         str(p)], env=env, cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["ANSI_X3.4-1968", ascii("Bremsgerät")]
