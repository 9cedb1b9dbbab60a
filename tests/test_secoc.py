"""SecOC building blocks both ends share: DBC layout, CMAC authenticator, key files, freshness."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbc import ContractError, load_database
from dbc.freshness import (RX_BLOCK, FreshnessError, FreshnessExhausted, FreshnessManager,
                           reconstruct)
from dbc.secoc import (PROTECTED, KeyFileError, KeyRing, SecOCKey, authenticator_input,
                       cmac_aes128, load_key_file, secoc_layouts, truncated_mac, write_key_file)

from conftest import dbc_variant as _variant

REPO = Path(__file__).resolve().parents[1]


# -- layout (the DBC contract) ---------------------------------------------------------------
def test_every_protected_message_has_an_authenticator_and_a_sync_frame(db):
    lays = secoc_layouts(db)
    assert set(lays) == set(PROTECTED)
    ids = set()
    for name, lay in lays.items():
        msg = db.get_message_by_name(name)
        auth, sync = lay.auth_message, lay.sync_message
        assert auth.senders == sync.senders == msg.senders
        assert not auth.is_fd and auth.length == 8 and sync.length == 8  # classic CAN
        # the widths the code uses are the DBC's signal lengths
        assert lay.freshness_tx_bits == auth.get_signal_by_name("FRESHNESS").length == 12
        assert lay.mac_tx_bits == auth.get_signal_by_name("MAC").length == 48
        assert lay.key_id_bits == auth.get_signal_by_name("KEY_ID").length == 4
        assert sync.get_signal_by_name("FRESHNESS").length == lay.freshness_bits == 48
        # FRESHNESS + KEY_ID + MAC fill the authenticator frame, nothing left unauthenticated
        assert lay.freshness_tx_bits + lay.key_id_bits + lay.mac_tx_bits == 64
        assert 0 < lay.acceptance_window < 2 ** (lay.freshness_tx_bits - 1)
        assert lay.pair_timeout_s == pytest.approx(0.010)
        # sync: at start and every SecOC_SyncPeriod, not a cyclic message (absent with SecOC off)
        assert lay.sync_period_s == pytest.approx(1.0) and not sync.cycle_time
        assert not auth.cycle_time  # sent with its protected frame, never on its own
        ids |= {lay.data_id, lay.sync_data_id}
    assert len(ids) == 2 * len(lays)  # a frame of one message never verifies as another


def test_authenticator_frame_is_priority_neighbour_of_its_message(db):
    # arbitration: the authenticator must not be starved by traffic the protected frame beats
    for lay in secoc_layouts(db).values():
        assert 0 < lay.auth_frame_id - lay.frame_id <= 2


def test_mac_bytes_are_the_leading_cmac_bytes_in_order(db):
    auth = secoc_layouts(db)["VCAS_BRAKE_REQUEST"].auth_message
    data = auth.encode({"FRESHNESS": 0xABC, "KEY_ID": 3, "MAC": 0x010203040506})
    assert data[2:] == bytes([1, 2, 3, 4, 5, 6])
    assert auth.decode(data) == {"FRESHNESS": 0xABC, "KEY_ID": 3, "MAC": 0x010203040506}


@pytest.mark.parametrize("old, new, message", [
    ('BA_ "SecOC_AcceptanceWindow" BO_ 256 200;', 'BA_ "SecOC_AcceptanceWindow" BO_ 256 2048;',
     "SecOC_AcceptanceWindow must be 1..2047"),
    ('BA_ "SecOC_AuthMessage" BO_ 288 "VEHICLE_DYNAMICS_AUTH";', '', "VEHICLE_DYNAMICS has no "
     "SecOC_AuthMessage"),
    ('BA_ "SecOC_AuthMessage" BO_ 257 "BRAKE_ECU_STATUS_AUTH";',
     'BA_ "SecOC_AuthMessage" BO_ 257 "NOPE";', "NOPE is not in the DBC"),
    ('BA_ "SecOC_DataID" BO_ 288 4384;', 'BA_ "SecOC_DataID" BO_ 288 4352;', "also used by"),
    ('BA_ "SecOC_FreshnessLength" BO_ 256 48;', 'BA_ "SecOC_FreshnessLength" BO_ 256 40;',
     "needs FRESHNESS of 40 bits"),
    ('BA_ "SecOC_PairTimeout" BO_ 256 10;', 'BA_ "SecOC_PairTimeout" BO_ 256 0;',
     "SecOC_PairTimeout must be > 0"),
    (' SG_ MAC : 23|48@0+ (1,0) [0|281474976710655] "" BRAKE_ECU\n',
     ' SG_ MAC : 23|24@0+ (1,0) [0|16777215] "" BRAKE_ECU\n', "MAC must be 32..128 bits"),
])
def test_inconsistent_secoc_attributes_break_the_contract(tmp_path, old, new, message):
    with pytest.raises(ContractError, match=message) as exc:
        load_database(_variant(tmp_path, old, new))
    assert "\n" not in str(exc.value)


# -- CMAC and the authenticator ----------------------------------------------------------------
RFC4493_KEY = bytes.fromhex("2b7e151628aed2a6abf7158809cf4f3c")
RFC4493_MSG = bytes.fromhex(
    "6bc1bee22e409f96e93d7e117393172aae2d8a571e03ac9c9eb76fac45af8e51"
    "30c81c46a35ce411e5fbc1191a0a52eff69f2445df4f9b17ad2b417be66c3710")


@pytest.mark.parametrize("length, mac", [
    (0, "bb1d6929e95937287fa37d129b756746"),
    (16, "070a16b46b4d4144f79bdd9dd04a287c"),
    (40, "dfa66747de9ae63030ca32611497c827"),
    (64, "51f0bebf7e3b9d92fc49741779363cfe"),
])
def test_cmac_rfc4493_vectors(length, mac):
    assert cmac_aes128(RFC4493_KEY, RFC4493_MSG[:length]).hex() == mac


def _cantools_message(db, lay):
    from cantools.database.can.formats.arxml.message_specifics import AutosarMessageSpecifics
    from cantools.database.can.formats.arxml.secoc_properties import AutosarSecOCProperties

    msg = db.get_message_by_name(lay.name)
    spec = AutosarMessageSpecifics()
    spec._secoc = AutosarSecOCProperties(
        auth_algorithm_name="CMAC/AES-128", freshness_algorithm_name="VCAS-FVM",
        payload_length=msg.length, data_id=lay.data_id, auth_tx_bit_length=lay.mac_tx_bits,
        freshness_bit_length=lay.freshness_bits, freshness_tx_bit_length=lay.freshness_tx_bits)
    return type(msg)(frame_id=msg.frame_id, name=msg.name, length=msg.length + 8,
                     signals=[], autosar_specifics=spec)


@settings(max_examples=200, deadline=None)
@given(payload=st.binary(min_size=8, max_size=8), fv=st.integers(0, 2 ** 48 - 1),
       key=st.binary(min_size=16, max_size=16))
def test_authenticator_equals_cantools_compute_authenticator(db, payload, fv, key):
    from cantools.autosar.secoc import apply_authenticator, compute_authenticator

    lay = secoc_layouts(db)["VCAS_BRAKE_REQUEST"]
    seen = []

    def cmac_fn(_msg, auth_data, _fv):
        seen.append(auth_data)
        return cmac_aes128(key, auth_data)

    cmsg = _cantools_message(db, lay)
    theirs = compute_authenticator(payload, cmsg, cmac_fn, fv)
    ours_input = authenticator_input(lay.data_id, payload, fv, lay.freshness_bits)
    assert seen[0] == ours_input and len(ours_input) == 16  # one AES block
    assert theirs == cmac_aes128(key, ours_input)
    # cantools' in-PDU layout (payload | FV low bits | MAC leading bits) holds the same values
    # our authenticator frame carries as FRESHNESS and MAC
    secured = apply_authenticator(payload + bytes(8), cmsg, cmac_fn, fv)
    tail = int.from_bytes(secured[8:], "big") >> (64 - lay.freshness_tx_bits - lay.mac_tx_bits)
    assert tail >> lay.mac_tx_bits == fv % 2 ** lay.freshness_tx_bits
    assert tail & (2 ** lay.mac_tx_bits - 1) == truncated_mac(
        key, lay.data_id, payload, fv, lay.freshness_bits, lay.mac_tx_bits)


def test_every_input_bit_changes_the_mac():
    key, payload, fv = bytes(range(16)), bytes(8), 12345
    base = truncated_mac(key, 0x1100, payload, fv, 48, 48)
    assert truncated_mac(key, 0x1101, payload, fv, 48, 48) != base
    assert truncated_mac(key, 0x1100, payload, fv + 1, 48, 48) != base
    for i in range(64):
        flipped = (int.from_bytes(payload, "big") ^ (1 << i)).to_bytes(8, "big")
        assert truncated_mac(key, 0x1100, flipped, fv, 48, 48) != base
    assert truncated_mac(bytes(16), 0x1100, payload, fv, 48, 48) != base


# -- keys --------------------------------------------------------------------------------------
def _write(tmp_path, ring, name="k.key"):
    p = tmp_path / name
    write_key_file(p, ring)
    return p


def test_key_file_round_trip_mode_0600_and_never_overwritten(tmp_path):
    ring = KeyRing(SecOCKey(2, os.urandom(16)),
                   (SecOCKey(1, os.urandom(16), accept_until=2_000_000_000.0),), role="gateway")
    p = _write(tmp_path, ring)
    assert (p.stat().st_mode & 0o777) == 0o600
    assert load_key_file(p) == ring
    with pytest.raises(KeyFileError, match="exists; not overwriting"):
        write_key_file(p, ring)
    assert ring.current.key.hex() not in repr(ring)


@pytest.mark.parametrize("mode", [0o640, 0o604, 0o644, 0o660, 0o601])
def test_key_readable_by_others_is_refused_in_one_line(tmp_path, mode):
    p = _write(tmp_path, KeyRing.single(os.urandom(16)))
    p.chmod(mode)
    with pytest.raises(KeyFileError) as exc:
        load_key_file(p)
    text = str(exc.value)
    assert "accessible by group or others" in text and f"chmod 600 {p}" in text
    assert "\n" not in text


@pytest.mark.parametrize("content, message", [
    ("not json", "not a V-CAS key file"),
    ('{"format": "other"}', "format must be"),
    ('{"format": "vcas-secoc-key 1", "key_id": 1, "key": "abcd"}', "AES-128 needs 16 bytes"),
    ('{"format": "vcas-secoc-key 1", "key_id": 16, "key": "' + "00" * 16 + '"}',
     "key id 16 outside 0..15"),
    ('{"format": "vcas-secoc-key 1", "key_id": 1, "key": "zz"}', "non-hexadecimal"),
    ('{"format": "vcas-secoc-key 1", "key_id": 1, "key": "' + "00" * 16 + '", "previous": '
     '[{"key_id": 1, "key": "' + "11" * 16 + '", "accept_until": "2030-01-01T00:00:00Z"}]}',
     "key ids must differ"),
    ('{"format": "vcas-secoc-key 1", "key_id": 1, "key": "' + "00" * 16 + '", "previous": '
     '[{"key_id": 0, "key": "' + "11" * 16 + '"}]}', "needs accept_until"),
])
def test_bad_key_file_is_one_line(tmp_path, content, message):
    p = tmp_path / "bad.key"
    p.write_text(content)
    p.chmod(0o600)
    with pytest.raises(KeyFileError, match=message) as exc:
        load_key_file(p)
    assert "\n" not in str(exc.value) and str(p) in str(exc.value)


def test_missing_key_file(tmp_path):
    with pytest.raises(KeyFileError, match="not found"):
        load_key_file(tmp_path / "none.key")


def test_rotation_window_accepts_the_old_key_until_its_end():
    new, old = SecOCKey(3, b"N" * 16), SecOCKey(2, b"O" * 16, accept_until=1000.0)
    ring = KeyRing(new, (old,))
    assert ring.accepted(999.9) == {3: b"N" * 16, 2: b"O" * 16}
    assert ring.accepted(1000.0) == {3: b"N" * 16}


# -- freshness ---------------------------------------------------------------------------------
@given(last=st.integers(0, 2 ** 48 - 5000), ahead=st.integers(1, 2047))
def test_reconstruct_finds_the_value_within_the_window_across_wraps(last, ahead):
    value = last + ahead
    assert reconstruct(value % 4096, 12, last) == value


@given(last=st.integers(0, 2 ** 40), back=st.integers(0, 10_000))
def test_reconstruct_never_returns_a_past_value(last, back):
    old = max(0, last - back)
    v = reconstruct(old % 4096, 12, last)
    assert last < v <= last + 4096 and v % 4096 == old % 4096


def test_truncated_freshness_wraps_4095_to_0():
    assert reconstruct(0, 12, 4095) == 4096
    assert reconstruct(4095, 12, 4094) == 4095
    assert reconstruct(5, 12, 4090) == 4096 + 5


def test_tx_values_are_monotonic_and_survive_a_restart(tmp_path):
    store = tmp_path / "fv.json"
    fvm = FreshnessManager(store, tx_block=10)
    used = [fvm.next_tx("REQ", 2 ** 48 - 1) for _ in range(25)]
    assert used == list(range(25))
    fvm.close()
    assert fvm.writes <= 8  # about one reservation per block of 10, not one per value
    again = FreshnessManager(store, tx_block=10)
    nxt = again.next_tx("REQ", 2 ** 48 - 1)
    assert nxt > max(used) + RX_BLOCK  # above anything a receiver may hold as its floor
    assert (store.stat().st_mode & 0o777) == 0o600


def test_rx_floor_survives_a_restart_so_old_frames_stay_refused(tmp_path):
    store = tmp_path / "rx.json"
    fvm = FreshnessManager(store, rx_block=5)
    for v in (3, 4, 9, 10):
        fvm.accept_rx("REQ", v)
    with pytest.raises(ValueError, match="not above the last accepted 10"):
        fvm.accept_rx("REQ", 10)
    again = FreshnessManager(store, rx_block=5)
    assert again.rx_last("REQ") >= 10


def test_sender_restart_starts_above_a_restarted_receivers_floor(tmp_path):
    tx, rx = FreshnessManager(tmp_path / "tx.json"), FreshnessManager(tmp_path / "rx.json")
    for _ in range(2500):
        rx.accept_rx("REQ", tx.next_tx("REQ", 2 ** 48 - 1))
    tx2, rx2 = FreshnessManager(tmp_path / "tx.json"), FreshnessManager(tmp_path / "rx.json")
    assert tx2.next_tx("REQ", 2 ** 48 - 1) > rx2.rx_last("REQ")


def test_exhausted_freshness_refuses_instead_of_wrapping():
    fvm = FreshnessManager()
    assert [fvm.next_tx("X", 2) for _ in range(3)] == [0, 1, 2]
    with pytest.raises(FreshnessExhausted, match="provision a new key"):
        fvm.next_tx("X", 2)


@pytest.mark.parametrize("content", ["{", '{"format": "x"}', '{"format": "vcas-secoc-freshness 1"}'])
def test_damaged_store_is_refused_not_reset(tmp_path, content):
    p = tmp_path / "fv.json"
    p.write_text(content)
    with pytest.raises(FreshnessError, match="damaged") as exc:
        FreshnessManager(p)
    assert "\n" not in str(exc.value)


def test_kill_9_never_reuses_a_freshness_value(tmp_path):
    """A sender killed with SIGKILL at a random point: after reopening, the next value is above
    every value it printed (printed = used on the bus)."""
    store = tmp_path / "fv.json"
    child = textwrap.dedent(f"""
        import sys
        from dbc.freshness import FreshnessManager
        fvm = FreshnessManager({str(store)!r}, tx_block=7)
        while True:
            v = fvm.next_tx("VCAS_BRAKE_REQUEST", 2 ** 48 - 1)
            sys.stdout.write(f"{{v}}\\n"); sys.stdout.flush()
    """)
    env = dict(os.environ, PYTHONPATH=str(REPO))
    highest = -1
    for _ in range(3):
        proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE, env=env,
                                cwd=REPO, text=True)
        try:
            seen = []
            deadline = time.monotonic() + 30.0
            while len(seen) < 50 and time.monotonic() < deadline:
                line = proc.stdout.readline()
                if not line:
                    break
                seen.append(int(line))
            os.kill(proc.pid, signal.SIGKILL)
            rest = proc.stdout.read()  # values written before the kill landed
        finally:
            proc.kill()
            proc.wait(timeout=10)
            proc.stdout.close()
        seen += [int(x) for x in rest.split()]
        assert len(seen) >= 50, "child did not run"
        assert min(seen) > highest  # this run never repeated a value of an earlier run
        highest = max(seen)
    assert FreshnessManager(store).next_tx("VCAS_BRAKE_REQUEST", 2 ** 48 - 1) > highest


@settings(max_examples=300, deadline=None)
@given(fv=st.integers(0, 4095), kid=st.integers(0, 15), mac=st.integers(0, 2 ** 48 - 1),
       full=st.integers(0, 2 ** 48 - 1), raw=st.binary(min_size=8, max_size=8))
def test_raw_fields_match_cantools_encode_and_decode(db, fv, kid, mac, full, raw):
    for lay in secoc_layouts(db).values():
        values = {"FRESHNESS": fv, "KEY_ID": kid, "MAC": mac}
        assert lay.auth_fields.pack(values) == lay.auth_message.encode(values, scaling=False)
        assert lay.auth_fields.unpack(raw) == lay.auth_message.decode(raw, scaling=False,
                                                                      decode_choices=False)
        assert lay.sync_fields.pack({"FRESHNESS": full}) == lay.sync_message.encode(
            {"FRESHNESS": full}, scaling=False)
        assert lay.sync_fields.unpack(raw)["FRESHNESS"] == lay.sync_message.decode(
            raw, scaling=False)["FRESHNESS"]
