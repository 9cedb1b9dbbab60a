"""``vcas ecu --secoc-key FILE --freshness-file FILE``: the ECU process with SecOC in front of its
core and behind it. Authenticated requests brake, forged ones never reach the core (and are
counted in its summary line), every status frame is followed by its authenticator; bad key files
and missing options are one line and exit 2."""
from __future__ import annotations

import json
import re
import threading
import time
import uuid

import can
import pytest

from dbc import load_database
from dbc.e2e import protect
from dbc.freshness import FreshnessManager
from dbc.secoc import load_key_file, secoc_layouts
from dbc.secoc_link import SecOCTransmitter
from vcas.cli import main

DB = load_database()
REQ = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
DYN = DB.get_message_by_name("VEHICLE_DYNAMICS")
LAY = secoc_layouts(DB)


@pytest.fixture
def keys(tmp_path):
    assert main(["keys", "new", "--out-dir", str(tmp_path / "keys")]) == 0
    return tmp_path / "keys" / "gateway.key", tmp_path / "keys" / "ecu.key"


def _payloads(counter, mode, decel):
    req = {s.name: 0 for s in REQ.signals}
    req.update(REQUEST_MODE=mode, TARGET_DECEL=decel)
    dyn = {"CRC": 0, "COUNTER": 0, "EGO_SPEED": 50.0, "EGO_ACCEL": 0.0, "BRAKE_PEDAL": 0.0,
           "ACCEL_PEDAL": 0.0}
    return (protect(DYN, DYN.encode(dyn, strict=False), counter),
            protect(REQ, REQ.encode(req, strict=False), counter))


@pytest.mark.realtime  # a 100 Hz peer on the wall clock
def test_vcas_ecu_with_secoc_brakes_on_authenticated_requests_only(keys, tmp_path, capsys):
    gw_key, ecu_key = keys
    fv = tmp_path / "ecu-fv.json"
    channel = f"ecu-secoc-{uuid.uuid4().hex[:8]}"
    peer = can.Bus(interface="virtual", channel=channel)
    rc: list[int] = []
    seen: list[can.Message] = []
    try:
        cli = threading.Thread(target=lambda: rc.append(main(
            ["ecu", "-i", "virtual", "-c", channel, "--duration-s", "1.5", "--secoc-key",
             str(ecu_key), "--freshness-file", str(fv), "--verbose"])))
        cli.start()
        # send only once the ECU is on the bus (its first status frame): the sync pair must
        # reach it, the next one is a second later
        deadline = time.monotonic() + 10.0
        while time.monotonic() < deadline:
            m = peer.recv(0.05)
            if m is not None:
                seen.append(m)
                break
        assert seen, "vcas ecu sent nothing within 10 s"
        tx = SecOCTransmitter(DB, load_key_file(gw_key), FreshnessManager(),
                              ("VCAS_BRAKE_REQUEST", "VEHICLE_DYNAMICS"))
        t0 = time.monotonic()
        k = 0
        while time.monotonic() - t0 < 0.7:
            el = time.monotonic() - t0
            dyn, req = _payloads(k % 16, "NONE" if el < 0.15 else "FULL", 5.0)
            for name, payload in (("VEHICLE_DYNAMICS", dyn), ("VCAS_BRAKE_REQUEST", req)):
                for fid, data in tx.frames(name, payload, el):
                    peer.send(can.Message(arbitration_id=fid, data=data, is_extended_id=False))
            # a forger after each genuine cycle: FULL 9.8 with counter + 1 and a guessed MAC
            _, forged = _payloads((k + 1) % 16, "FULL", 9.8)
            peer.send(can.Message(arbitration_id=REQ.frame_id, data=forged, is_extended_id=False))
            peer.send(can.Message(arbitration_id=LAY["VCAS_BRAKE_REQUEST"].auth_frame_id,
                                  data=bytes([k % 256, 0x10]) + bytes(6), is_extended_id=False))
            k += 1
            while (m := peer.recv(0)) is not None:
                seen.append(m)
            time.sleep(max(0.0, t0 + k * 0.01 - time.monotonic()))
        cli.join(5.0)
        while (m := peer.recv(0.05)) is not None:
            seen.append(m)
    finally:
        peer.shutdown()
    assert rc == [0]
    out = capsys.readouterr().out
    assert "SecOC on: key id 1" in out and "ECU state" in out and "-> ACTIVE" in out
    m = re.search(r"SecOC: (\d+) frames authenticated, (\d+) syncs, rejected (.*)", out)
    assert m and int(m.group(1)) > 50, out
    assert "'forged'" in m.group(3)
    status = DB.get_message_by_name("BRAKE_ECU_STATUS")
    ids = [x.arbitration_id for x in seen]
    st = [i for i, x in enumerate(ids) if x == status.frame_id]
    assert st and all(ids[i + 1] == LAY["BRAKE_ECU_STATUS"].auth_frame_id for i in st[:-1])
    # the commanded deceleration is the genuine 5.0, never the forger's 9.8
    cmd = [status.decode(bytes(seen[i].data))["COMMANDED_DECEL"] for i in st]
    assert max(cmd) == pytest.approx(5.0, abs=0.05)
    assert json.loads(fv.read_text())["rx"]["VCAS_BRAKE_REQUEST"] > 0  # the floor persisted


@pytest.mark.parametrize("extra, needle", [
    (["--secoc-key", "KEY"], "--secoc-key needs --freshness-file"),
    (["--freshness-file", "FV"], "--freshness-file needs --secoc-key"),
    (["--secoc-key", "MISSING", "--freshness-file", "FV"], "SecOC key file not found"),
    (["--secoc-key", "OPEN", "--freshness-file", "FV"], "accessible by group or others"),
    (["--secoc-key", "KEY", "--freshness-file", "DAMAGED"], "is damaged"),
])
def test_vcas_ecu_secoc_bad_input_is_one_line(extra, needle, keys, tmp_path, capsys):
    _, ecu_key = keys
    (tmp_path / "open.key").write_text(ecu_key.read_text())
    (tmp_path / "open.key").chmod(0o644)
    (tmp_path / "damaged.json").write_text("{not json")
    files = {"KEY": str(ecu_key), "MISSING": str(tmp_path / "nope.key"),
             "OPEN": str(tmp_path / "open.key"), "FV": str(tmp_path / "fv.json"),
             "DAMAGED": str(tmp_path / "damaged.json")}
    argv = ["ecu", "-i", "virtual", "-c", f"x-{uuid.uuid4().hex[:8]}", "--duration-s", "0.1"]
    assert main(argv + [files.get(a, a) for a in extra]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("vcas ecu: error:") and needle in err[0], err
