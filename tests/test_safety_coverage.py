"""The error, restart and rotation paths of the safety code that the main suites do not reach.

Each test meets its path the way a user or an attacker would (a damaged DBC or store, a key file
in the wrong place, a background write that fails, a flood of frames) and asserts what the code
promises there: one clear line of error, no value used twice, no unauthenticated frame released.
"""
from __future__ import annotations

import hashlib
import json
import os
import re
import shutil
import threading
import time
from pathlib import Path

import pytest

from dbc import DBC_PATH, ContractError, load_database
from dbc.freshness import FreshnessError, FreshnessManager
from dbc.secoc import (KeyFileError, KeyRing, SecOCKey, load_key_file, secoc_layouts,
                       write_key_file)
from dbc.secoc_link import SecOCReceiver, SecOCTransmitter
from firmware_sim.core import Frame
from firmware_sim.secoc_rx import EcuSecOC
from firmware_sim.secoc_tx import EcuStatusAuth
from conftest import dbc_variant as _variant

#: TEST ONLY: derived from a public label; never provision a vehicle with it.
KEY = hashlib.sha256(b"TEST-ONLY vcas safety coverage key").digest()[:16]
RING = KeyRing(SecOCKey(1, KEY))
FV_MAX = 2 ** 48 - 1
REQ = "VCAS_BRAKE_REQUEST"


def _one_line(exc: BaseException) -> str:
    text = str(exc)
    assert "\n" not in text and text
    return text


# -- DBC loading -------------------------------------------------------------------------------
def test_empty_dbc_is_refused_in_words(tmp_path):
    p = tmp_path / "empty.dbc"
    p.write_bytes(b"")
    with pytest.raises(ContractError) as exc:
        load_database(p)
    assert _one_line(exc.value) == f"{p}: empty DBC (0 bytes)"
    p.write_bytes(b" \n\t\r\n")
    with pytest.raises(ContractError) as exc:
        load_database(p)
    assert _one_line(exc.value) == f"{p}: empty DBC (5 bytes, whitespace only)"


@pytest.mark.parametrize("data", [
    b"VERSION \"\"\n\x00\x01\x02 trailing",          # a NUL byte: never text
    bytes(range(1, 32)) * 4 + b"VERSION",              # many control bytes, no NUL
])
def test_binary_file_is_not_a_dbc(tmp_path, data):
    p = tmp_path / "image.dbc"
    p.write_bytes(data)
    with pytest.raises(ContractError) as exc:
        load_database(p)
    text = _one_line(exc.value)
    assert text.startswith(f"{p}: not a DBC: binary data, not text")
    assert "VERSION or NS_" in text


def test_text_with_tabs_and_crlf_is_not_taken_for_binary(tmp_path):
    # the binary check must not refuse a real DBC saved with CRLF and tab indents
    p = tmp_path / "crlf.dbc"
    p.write_bytes(DBC_PATH.read_bytes().replace(b"\n", b"\r\n").replace(b" SG_ ", b"\t SG_ "))
    db = load_database(p)
    assert db.get_message_by_name(REQ).length == 8


def test_unreadable_dbc_is_one_line(tmp_path, monkeypatch):
    p = tmp_path / "locked.dbc"
    p.write_bytes(DBC_PATH.read_bytes())
    real = Path.read_bytes

    def read_bytes(self):  # what a non-root user gets for chmod 000 (root reads anyway)
        if self == p:
            raise PermissionError(13, "Permission denied", str(self))
        return real(self)

    monkeypatch.setattr(Path, "read_bytes", read_bytes)
    with pytest.raises(ContractError) as exc:
        load_database(p)
    assert _one_line(exc.value) == f"{p}: cannot read DBC: Permission denied"


def test_parser_message_never_puts_raw_bytes_on_the_terminal(tmp_path):
    p = tmp_path / "bad.dbc"
    # UTF-8 'é' and '€' and an ANSI escape in a syntax error that the parser quotes back
    p.write_bytes('VERSION ""\nBO_ 1 é€\x1b[31m X: 8 A\n'.encode("utf-8"))
    with pytest.raises(ContractError) as exc:
        load_database(p)
    text = _one_line(exc.value)
    assert text.startswith(f"{p}: cannot load DBC: ")
    assert all(" " <= ch <= "~" for ch in text)  # nothing outside printable ASCII
    assert "\\x1b" in text and "\x1b" not in text  # the escape shown, not sent
    # characters below 0x100 as \xNN, above as \uNNNN (cantools decodes the file as cp1252:
    # UTF-8 'é' reads as two characters below 0x100, '€' yields U+201A among others)
    assert re.search(r"\\x[0-9a-f]{2}", text.replace("\\x1b", ""))
    assert re.search(r"\\u[0-9a-f]{4}", text)


# -- DBC SecOC contract --------------------------------------------------------------------------
@pytest.mark.parametrize("old, new, message", [
    ('BA_ "SecOC_SyncMessage" BO_ 257 "BRAKE_ECU_STATUS_SYNC";',
     'BA_ "SecOC_SyncMessage" BO_ 257 "NOPE_SYNC";',
     "message BRAKE_ECU_STATUS: SecOC_SyncMessage 'NOPE_SYNC' is not in the DBC"),
    (' SG_ KEY_ID : 12|4@1+ (1,0) [0|15] "" VCAS\n', ' SG_ KEY_ID : 12|4@1- (1,0) [-8|7] "" VCAS\n',
     "BRAKE_ECU_STATUS_AUTH.KEY_ID must be an unsigned raw value (scale 1)"),
    (' SG_ KEY_ID : 12|4@1+ (1,0) [0|15] "" VCAS\n', ' SG_ KEY_ID : 12|4@1+ (2,0) [0|30] "" VCAS\n',
     "BRAKE_ECU_STATUS_AUTH.KEY_ID must be an unsigned raw value (scale 1)"),
])
def test_secoc_frames_the_code_cannot_pack_break_the_contract(tmp_path, old, new, message):
    with pytest.raises(ContractError) as exc:
        load_database(_variant(tmp_path, old, new))
    assert message in _one_line(exc.value)


# -- key files -------------------------------------------------------------------------------------
def _key_text(p: Path, obj) -> Path:
    p.write_text(json.dumps(obj))
    p.chmod(0o600)
    return p


@pytest.mark.parametrize("obj, message", [
    ({"format": "vcas-secoc-key 1", "key_id": 1}, "needs key_id and key"),
    ({"format": "vcas-secoc-key 1", "key_id": 1, "key": "00" * 16, "previous": [42]},
     "previous key: needs key_id and key"),
    ({"format": "vcas-secoc-key 1", "key_id": 1, "key": "00" * 16,
      "previous": {"key_id": 0, "key": "11" * 16}}, "previous must be a list"),
])
def test_malformed_key_file_is_one_line_naming_the_file(tmp_path, obj, message):
    p = _key_text(tmp_path / "ecu.key", obj)
    with pytest.raises(KeyFileError) as exc:
        load_key_file(p)
    text = _one_line(exc.value)
    assert message in text and str(p) in text


def test_key_path_that_is_a_directory_is_refused(tmp_path):
    d = tmp_path / "ecu.key"
    d.mkdir(mode=0o700)
    with pytest.raises(KeyFileError) as exc:
        load_key_file(d)
    assert _one_line(exc.value) == f"SecOC key file {d} is not a regular file"


def test_key_path_below_a_file_is_one_line(tmp_path):
    f = tmp_path / "keys"
    f.write_text("")
    p = f / "ecu.key"  # "keys" is a file, not a directory: ENOTDIR, not "not found"
    with pytest.raises(KeyFileError) as exc:
        load_key_file(p)
    assert _one_line(exc.value) == f"SecOC key file {p}: Not a directory"


def test_writing_a_key_into_a_missing_directory_is_one_line(tmp_path):
    p = tmp_path / "no" / "such" / "ecu.key"
    with pytest.raises(KeyFileError) as exc:
        write_key_file(p, RING)
    assert _one_line(exc.value) == f"cannot create {p}: No such file or directory"
    assert not p.parent.exists()


# -- freshness store ------------------------------------------------------------------------------
@pytest.mark.parametrize("kw", [{"tx_block": 1}, {"rx_block": 1}, {"tx_block": 0}])
def test_block_below_two_is_refused(kw):
    # a block of 1 would reserve only the value being sent: no write-ahead at all
    with pytest.raises(ValueError, match="tx_block and rx_block must be >= 2"):
        FreshnessManager(**kw)


def test_store_path_that_is_a_directory_is_refused_not_reset(tmp_path):
    d = tmp_path / "fv.json"
    d.mkdir()
    with pytest.raises(FreshnessError) as exc:
        FreshnessManager(d)
    assert _one_line(exc.value) == f"freshness store {d}: Is a directory"


def test_store_without_fsync_still_persists_across_a_restart(tmp_path):
    store = tmp_path / "fv.json"
    fvm = FreshnessManager(store, tx_block=10, rx_block=10, fsync=False)
    used = [fvm.next_tx(REQ, FV_MAX) for _ in range(3)]
    fvm.accept_rx("DYN", 7)
    fvm.close()
    again = FreshnessManager(store, tx_block=10, rx_block=10, fsync=False)
    assert again.next_tx(REQ, FV_MAX) > max(used)
    assert again.rx_last("DYN") >= 7
    with pytest.raises(ValueError, match="not above the last accepted"):
        again.accept_rx("DYN", 7)  # a pre-restart value stays refused


def test_close_without_a_background_writer_writes_the_marks(tmp_path):
    store = tmp_path / "fv.json"
    fvm = FreshnessManager(store, tx_block=100)
    assert fvm.next_tx(REQ, FV_MAX) == 0  # first value: written in the caller, no thread yet
    store.unlink()  # lose the store: close() must write the reservation again
    fvm.close()
    obj = json.loads(store.read_text())
    assert obj["tx"][REQ] >= 1  # a reservation above the value used
    assert FreshnessManager(store).next_tx(REQ, FV_MAX) > 0


def test_close_of_a_memory_only_manager_writes_nothing():
    fvm = FreshnessManager()
    for _ in range(5):
        fvm.next_tx(REQ, FV_MAX)
    writes = fvm.writes
    fvm.close()
    assert fvm.writes == writes and fvm.path is None
    assert fvm.next_tx(REQ, FV_MAX) == 5  # still usable, values go on


def _wait_for(cond, timeout_s=5.0):
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError("condition not met in time")
        time.sleep(0.001)


def test_failed_background_write_never_lets_a_value_past_the_store(tmp_path):
    """The store's directory disappears while a sender runs: the background write fails
    silently, values already reserved on disk are still used, and the first value beyond them
    raises in the caller instead of being sent unreserved."""
    d = tmp_path / "state"
    d.mkdir()
    store = d / "fv.json"
    fvm = FreshnessManager(store, tx_block=10)
    used = [fvm.next_tx(REQ, FV_MAX) for _ in range(5)]  # 0..4; reservation 10 on disk
    assert json.loads(store.read_text())["tx"][REQ] == 10 and fvm.writes == 1
    shutil.rmtree(d)
    used.append(fvm.next_tx(REQ, FV_MAX))  # 5: half the block used, background write kicked
    _wait_for(lambda: fvm.writes == 2)  # the writer tried ...
    time.sleep(0.05)
    assert fvm._writer is not None and fvm._writer.is_alive()  # ... failed and kept running
    used += [fvm.next_tx(REQ, FV_MAX) for _ in range(4)]  # 6..9 were reserved before
    assert used == list(range(10))
    with pytest.raises(FreshnessError) as exc:
        fvm.next_tx(REQ, FV_MAX)  # 10 was never reserved on disk: refused, not sent
    assert _one_line(exc.value) == (f"freshness store {store}: cannot write "
                                    f"(No such file or directory)")
    with pytest.raises(FreshnessError):
        fvm.next_tx(REQ, FV_MAX)  # and stays refused while the disk is gone
    d.mkdir()  # the disk is back: the next caller writes the reservation and goes on
    assert fvm.next_tx(REQ, FV_MAX) == 10
    fvm.close()
    assert json.loads(store.read_text())["tx"][REQ] > 10


def test_close_during_a_background_write_finishes_it_and_stops_the_writer(tmp_path, monkeypatch):
    store = tmp_path / "fv.json"
    fvm = FreshnessManager(store, tx_block=10)
    for _ in range(5):
        fvm.next_tx(REQ, FV_MAX)
    in_write, release = threading.Event(), threading.Event()
    real_fsync = os.fsync

    def slow_fsync(fd):  # a slow disk, only for the background writer
        if threading.current_thread().name == "vcas-secoc-freshness":
            in_write.set()
            assert release.wait(5.0)
        real_fsync(fd)

    monkeypatch.setattr(os, "fsync", slow_fsync)
    fvm.next_tx(REQ, FV_MAX)  # 5: kicks the background reservation of 20
    assert in_write.wait(5.0)
    writer = fvm._writer
    closer = threading.Thread(target=fvm.close)
    closer.start()
    _wait_for(lambda: fvm._closed)
    release.set()  # the write in flight completes after close() began
    closer.join(5.0)
    assert not closer.is_alive() and not writer.is_alive() and fvm._writer is None
    assert json.loads(store.read_text())["tx"][REQ] == 20
    assert FreshnessManager(store).next_tx(REQ, FV_MAX) > 20


# -- SecOC pairing on the bus ---------------------------------------------------------------------
def _pair(db):
    tx = SecOCTransmitter(db, RING, FreshnessManager(), [REQ])
    rx = SecOCReceiver(db, RING, FreshnessManager(), [REQ])
    return tx, rx


def _frames(pairs):
    return [Frame(i, d) for i, d in pairs]


def test_transmitter_and_receiver_refuse_an_unprotected_message(db):
    for cls in (SecOCTransmitter, SecOCReceiver):
        with pytest.raises(ValueError, match="VCAS_HEARTBEAT is not SecOC-protected in the DBC"):
            cls(db, RING, FreshnessManager(), [REQ, "VCAS_HEARTBEAT"])


def test_flood_of_data_frames_is_bounded_and_a_genuine_pair_still_passes(db):
    tx, rx = _pair(db)
    lay = secoc_layouts(db)[REQ]
    sync = tx.frames(REQ, bytes(8), 0.0)[:2]
    assert rx.receive(0.0, _frames(sync)) == [] and rx.counts["synced"] == 1
    flood = [Frame(lay.frame_id, bytes([i]) * 8) for i in range(10)]
    assert rx.receive(0.001, flood) == []
    # only the newest max_pending are held: the 6 oldest are dropped and counted
    assert rx.counts["unpaired"] == 10 - rx.max_pending
    data, auth = _frames(tx.frames(REQ, b"\x11" * 8, 0.002))
    assert rx.receive(0.002, [data, auth]) == [data]
    assert rx.counts["accepted"] == 1


def test_genuine_data_frame_older_than_a_flood_is_dropped_never_released_unauthenticated(db):
    tx, rx = _pair(db)
    lay = secoc_layouts(db)[REQ]
    rx.receive(0.0, _frames(tx.frames(REQ, bytes(8), 0.0)[:2]))
    data, auth = _frames(tx.frames(REQ, b"\x22" * 8, 0.001))
    fakes = [Frame(lay.frame_id, bytes([0xA0 + i]) * 8) for i in range(rx.max_pending)]
    assert rx.receive(0.001, [data] + fakes + [auth]) == []  # fail safe: nothing released
    assert rx.counts["unpaired"] == 1 and rx.counts["forged"] == 1 and rx.counts["accepted"] == 0


def test_forged_sync_between_a_data_frame_and_its_authenticator_is_ignored(db):
    tx, rx = _pair(db)
    lay = secoc_layouts(db)[REQ]
    first = _frames(tx.frames(REQ, bytes(8), 0.0))  # sync pair, then the first data pair
    assert rx.receive(0.0, first) == [first[2]]
    last = rx.fvm.rx_last(REQ)
    data, auth = _frames(tx.frames(REQ, b"\x33" * 8, 0.001))
    # an attacker's sync claiming a far future value, with the genuine frame's low bits
    t = lay.auth_fields.unpack(auth.data)["FRESHNESS"]
    fake_fv = (1 << 40) | t
    fake_sync = Frame(lay.sync_frame_id, lay.sync_fields.pack({"FRESHNESS": fake_fv}))
    assert rx.receive(0.001, [data, fake_sync, auth]) == [data]
    assert rx.fvm.rx_last(REQ) == last + 1  # not moved to the attacker's value
    assert rx.counts["synced"] == 1 and rx.counts["accepted"] == 2
    rx.receive(0.5, [])  # the fake sync, never claimed, expires
    assert rx.counts["unpaired"] == 1


def test_forged_authenticator_for_a_held_sync_does_not_drop_the_sync(db):
    tx, rx = _pair(db)
    lay = secoc_layouts(db)[REQ]
    sync, sync_auth = _frames(tx.frames(REQ, bytes(8), 0.0)[:2])
    fields = lay.auth_fields.unpack(sync_auth.data)
    forged = Frame(lay.auth_frame_id, lay.auth_fields.pack({**fields, "MAC": fields["MAC"] ^ 1}))
    assert rx.receive(0.0, [sync, forged]) == []
    assert rx.counts["forged"] == 1 and rx.fvm.rx_last(REQ) is None
    assert rx.receive(0.001, [sync_auth]) == []  # the genuine one still synchronises
    assert rx.counts["synced"] == 1 and rx.fvm.rx_last(REQ) is not None


# -- the brake ECU's filters ----------------------------------------------------------------------
def test_ecu_filter_from_files_verifies_and_keeps_its_floor_across_a_restart(db, tmp_path):
    key_file = tmp_path / "ecu.key"
    write_key_file(key_file, RING)
    store = tmp_path / "ecu-fv.json"
    gw = SecOCTransmitter(db, RING, FreshnessManager(), [REQ])
    ecu = EcuSecOC.from_files(db, key_file, store)
    sent = _frames(gw.frames(REQ, b"\x44" * 8, 0.0))  # sync pair, data, auth
    assert ecu(0.0, sent) == [sent[2]]
    assert ecu.counts["synced"] == 1 and ecu.counts["accepted"] == 1
    ecu.receiver.fvm.close()
    # restarted ECU: a recording of the same frames is refused (floor from the store)
    again = EcuSecOC.from_files(db, key_file, store)
    assert again(10.0, sent) == []
    assert again.counts["accepted"] == 0 and again.counts["synced"] == 0
    assert again.counts["stale"] + again.counts["replayed"] == 2
    wrong = KeyRing(SecOCKey(2, bytes(16)))
    other = tmp_path / "other.key"
    write_key_file(other, wrong)
    assert EcuSecOC.from_files(db, other)(0.0, sent) == []  # another key: nothing passes


def test_ecu_status_auth_leaves_frames_it_does_not_protect_untouched(db):
    status = db.get_message_by_name("BRAKE_ECU_STATUS")
    lay = secoc_layouts(db)["BRAKE_ECU_STATUS"]
    auth = EcuStatusAuth(db, RING)
    other = Frame(0x7DF, b"\x02\x01\x00\x00\x00\x00\x00\x00")  # OBD request: not in the DBC
    assert 0x7DF not in {m.frame_id for m in db.messages}
    ext = Frame(status.frame_id, bytes(8), is_extended=True)  # 29-bit: another id altogether
    frame = Frame(status.frame_id, b"\x55" * 8)
    out = auth(0.0, [other, ext, frame])
    assert out[:2] == [other, ext]
    assert [f.can_id for f in out[2:]] == [lay.sync_frame_id, lay.auth_frame_id,
                                          status.frame_id, lay.auth_frame_id]
    assert out[4].data == frame.data
    assert auth.tx.frames_authenticated == 1
