"""dbc.secoc_link at its boundaries: when the sender adds a sync pair, what it counts, and what
the receiver says about each frame it does not use (which id, when, replayed or stale)."""
from __future__ import annotations

import pytest

from dbc import load_database
from dbc.freshness import FreshnessManager
from dbc.secoc import KeyRing, SecOCKey, secoc_layouts, truncated_mac
from dbc.secoc_link import SecOCReceiver, SecOCTransmitter
from firmware_sim.core import Frame
from hil.secoc_bench import BENCH_TEST_ONLY_KEY

DB = load_database()
LAY = secoc_layouts(DB)
NAME = "VCAS_BRAKE_REQUEST"
L = LAY[NAME]
RING = KeyRing(SecOCKey(1, BENCH_TEST_ONLY_KEY))  # the bench's key, TEST ONLY
PAYLOAD = bytes(8)


def kinds(frames):
    return ["sync" if i == L.sync_frame_id else "data" if i == L.frame_id else "auth"
            for i, _ in frames]


def test_sync_pair_when_due_by_the_configured_period():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME], sync_period_s=0.5)
    assert kinds(tx.frames(NAME, PAYLOAD, 0.0)) == ["sync", "auth", "data", "auth"]
    assert kinds(tx.frames(NAME, PAYLOAD, 0.49)) == ["data", "auth"]
    assert kinds(tx.frames(NAME, PAYLOAD, 0.5)) == ["sync", "auth", "data", "auth"]  # exactly due
    assert kinds(tx.frames(NAME, PAYLOAD, 0.4)) == ["sync", "auth", "data", "auth"]  # clock back
    assert tx.frames_authenticated == 4


def test_without_a_period_the_dbc_one_is_used():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    assert tx.sync_period_s is None and L.sync_period_s == 1.0
    tx.frames(NAME, PAYLOAD, 0.0)
    assert kinds(tx.frames(NAME, PAYLOAD, 0.5)) == ["data", "auth"]
    assert kinds(tx.frames(NAME, PAYLOAD, 1.0)) == ["sync", "auth", "data", "auth"]


def receiver(history=256):
    seen = []
    rx = SecOCReceiver(DB, RING, FreshnessManager(), [NAME], wall_clock=lambda: 0.0,
                       history=history, on_reject=lambda k, fid, t: seen.append((k, fid, t)))
    return rx, seen


def frames_of(pairs):
    return [Frame(i, d) for i, d in pairs]


def test_a_sync_frame_without_its_authenticator_is_reported_on_the_sync_id():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    rx, seen = receiver()
    sync, _auth = tx.sync_frames(NAME)
    rx.receive(0.0, frames_of([sync]))
    rx.receive(0.5, [])
    assert seen == [("unpaired", L.sync_frame_id, 0.0)]


def test_a_wrong_key_is_reported_on_the_authenticator_id_at_its_time():
    rx, seen = receiver()
    auth = L.auth_message.encode({"FRESHNESS": 1, "KEY_ID": 7, "MAC": 0}, scaling=False)
    rx.receive(0.25, [Frame(L.frame_id, PAYLOAD), Frame(L.auth_frame_id, auth)])
    assert seen == [("wrong_key", L.auth_frame_id, 0.25)]


def test_an_authenticator_exactly_the_pair_timeout_after_its_frame_still_pairs():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    rx, seen = receiver()
    assert rx.receive(0.0, frames_of(tx.frames(NAME, PAYLOAD, 0.0))) != []
    (d_id, d), (a_id, a) = tx.frames(NAME, PAYLOAD, 0.01)
    t0 = 5.0
    got = rx.receive(0.01, [Frame(d_id, d, timestamp_s=t0),
                            Frame(a_id, a, timestamp_s=t0 + L.pair_timeout_s)])
    assert len(got) == 1 and seen == []


def test_a_resent_frame_is_replayed_while_remembered_then_stale():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    rx, seen = receiver(history=2)
    sent = [tx.frames(NAME, PAYLOAD, 0.01 * k) for k in range(5)]  # sync 0, data 1..5
    for k, fr in enumerate(sent):
        assert len(rx.receive(0.01 * k, frames_of(fr))) == 1
    # the receiver remembers the last 2 accepted values (4 and 5): a resent 5 is a replay, a
    # resent 1 (forgotten) is stale, and so is a resent 4 once 6 and 7 pushed it out
    rx.receive(0.1, frames_of(sent[4][-2:]))
    rx.receive(0.1, frames_of(sent[0][-2:]))
    rx.receive(0.1, frames_of(sent[3][-2:]))
    assert [k for k, _, _ in seen] == ["replayed", "stale", "replayed"]
    for k in range(5, 7):
        rx.receive(0.01 * k, frames_of(tx.frames(NAME, PAYLOAD, 0.01 * k)))
    seen.clear()
    rx.receive(0.2, frames_of(sent[3][-2:]))
    assert [k for k, _, _ in seen] == ["stale"]


def test_a_resent_frame_at_freshness_zero_is_stale_not_forged():
    rx, seen = receiver()
    rx.fvm.accept_rx(NAME, 0)  # synchronised at 0 (e.g. restored), no frame accepted since
    mac = truncated_mac(BENCH_TEST_ONLY_KEY, L.data_id, PAYLOAD, 0, L.freshness_bits, L.mac_tx_bits)
    auth = L.auth_message.encode({"FRESHNESS": 0, "KEY_ID": 1, "MAC": mac}, scaling=False)
    rx.receive(0.0, [Frame(L.frame_id, PAYLOAD), Frame(L.auth_frame_id, auth)])
    assert [k for k, _, _ in seen] == ["stale"]


@pytest.mark.parametrize("ahead", [1, L.acceptance_window])
def test_a_frame_up_to_the_window_ahead_is_accepted(ahead):
    tx_fvm = FreshnessManager()
    tx = SecOCTransmitter(DB, RING, tx_fvm, [NAME])
    rx, seen = receiver()
    assert len(rx.receive(0.0, frames_of(tx.frames(NAME, PAYLOAD, 0.0)))) == 1
    for _ in range(ahead - 1):  # frames lost on the way
        tx_fvm.next_tx(NAME, L.freshness_max)
    assert len(rx.receive(0.01, frames_of(tx.frames(NAME, PAYLOAD, 0.01)))) == 1
    assert seen == []


# -- survivors of the complete mutation run (all 461 mutants) -------------------------------------
def test_receiver_defaults_hold_four_frames_and_256_freshness_values():
    rx = SecOCReceiver(DB, RING, FreshnessManager(), [NAME])
    assert rx.max_pending == 4 and rx._accepted[NAME].maxlen == 256


def test_python_can_messages_pair_by_their_interface_timestamps():
    """A python-can Message carries its receive time in ``timestamp``: an authenticator more
    than the pair timeout after its frame does not pair, even when both come in one call."""
    import can

    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    rx, seen = receiver()
    assert rx.receive(0.0, frames_of(tx.frames(NAME, PAYLOAD, 0.0))) != []
    (d_id, d), (a_id, a) = tx.frames(NAME, PAYLOAD, 0.01)
    msgs = [can.Message(arbitration_id=d_id, data=d, is_extended_id=False, timestamp=5.0),
            can.Message(arbitration_id=a_id, data=a, is_extended_id=False,
                        timestamp=5.0 + L.pair_timeout_s + 0.005)]
    assert rx.receive(0.01, msgs) == [] and seen[0][0] == "unpaired"


def test_an_extended_python_can_message_on_a_protected_number_is_not_secocs():
    import can

    rx, seen = receiver()
    m = can.Message(arbitration_id=L.frame_id, data=PAYLOAD, is_extended_id=True)
    assert rx.receive(0.0, [m]) == [m] and seen == []


def test_an_authenticator_with_nothing_held_is_unpaired_on_its_own_id_at_its_time():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    rx, seen = receiver()
    pairs = tx.frames(NAME, PAYLOAD, 0.0)
    rx.receive(0.3, [Frame(*pairs[-1])])  # the data frame's authenticator alone
    assert seen == [("unpaired", L.auth_frame_id, 0.3)]


def _synced_receiver():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    rx, seen = receiver()
    first = tx.frames(NAME, PAYLOAD, 0.0)
    assert rx.receive(0.0, frames_of(first)) != []
    return tx, rx, seen, first


def test_a_replayed_sync_pair_is_replayed_and_an_older_unseen_one_stale():
    tx, rx, seen, first = _synced_receiver()
    sync_pair = first[:2]  # the sync frame and its authenticator, already accepted
    rx.receive(0.1, frames_of(sync_pair))
    assert seen == [("replayed", L.auth_frame_id, 0.1)] and rx.counts["synced"] == 1
    # a sync pair for a value below the last accepted that was never accepted: stale
    fvm = FreshnessManager()
    old = SecOCTransmitter(DB, RING, fvm, [NAME])
    rx2, seen2 = receiver()
    stale_sync = old.sync_frames(NAME)  # freshness 1
    for _ in range(5):
        tx.frames(NAME, PAYLOAD, 0.2)
    newer = tx.sync_frames(NAME)
    rx2.receive(0.2, frames_of(newer))  # synced far above 1
    rx2.receive(0.3, frames_of(stale_sync))
    assert seen2 == [("stale", L.auth_frame_id, 0.3)]


def test_a_sync_value_with_bits_above_the_transmitted_ones_is_accepted():
    """The sync authenticator carries only the low freshness_tx_bits of the full value; a full
    value with the next bit set still matches (modulus 2 ** bits)."""
    fvm = FreshnessManager()
    bits = L.freshness_tx_bits
    fvm.accept_rx(NAME, 0)
    tx_fvm = FreshnessManager()
    for _ in range((1 << bits) + 3):
        tx_fvm.next_tx(NAME, L.freshness_max)
    tx = SecOCTransmitter(DB, RING, tx_fvm, [NAME])
    rx, seen = receiver()
    rx.receive(0.0, frames_of(tx.sync_frames(NAME)))
    assert rx.counts["synced"] == 1 and seen == []


def test_before_the_first_sync_a_newer_held_data_frame_does_not_hide_the_sync():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    rx, seen = receiver()
    (s_id, s), (sa_id, sa) = tx.sync_frames(NAME)
    rx.receive(0.0, [Frame(s_id, s), Frame(L.frame_id, PAYLOAD), Frame(sa_id, sa)])
    assert rx.counts["synced"] == 1


def test_the_very_last_sync_pair_replayed_is_refused():
    tx = SecOCTransmitter(DB, RING, FreshnessManager(), [NAME])
    rx, seen = receiver()
    pair = tx.sync_frames(NAME)
    rx.receive(0.0, frames_of(pair))
    rx.receive(0.1, frames_of(pair))  # its freshness is exactly the last accepted one
    assert rx.counts["synced"] == 1 and seen == [("replayed", L.auth_frame_id, 0.1)]
