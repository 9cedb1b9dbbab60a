"""dbc.freshness at its boundaries: when the write-ahead reservations are made (sender and
receiver), what reaches the store, and the background writer's life.

In memory (no path) a reservation is written at once, so ``writes`` counts them exactly."""
from __future__ import annotations

import json
import threading
import time

import pytest

from dbc.freshness import FreshnessError, FreshnessManager

MSG = "VCAS_BRAKE_REQUEST"


def rx_writes(fvm: FreshnessManager, values) -> list[int]:
    out = []
    for v in values:
        fvm.accept_rx(MSG, v)
        out.append(fvm.writes)
    return out


@pytest.mark.parametrize("rx_block, expected, floor", [
    # first accept: floor 0 + 10 written before it returns; once a value passes the middle of
    # the reserved block (value > floor - block // 2: 6, 16, 26, 36) the next block is reserved
    (10, [1] * 6 + [2] * 10 + [3] * 10 + [4] * 10 + [5] * 5, 50),
    # an odd block: the middle is floor - 5 (integer), so 7, 18, 29, 40
    (11, [1] * 7 + [2] * 11 + [3] * 11 + [4] * 11 + [5] * 5, 55),
])
def test_receiver_reserves_its_next_floor_half_way_through_each_block(rx_block, expected, floor):
    fvm = FreshnessManager(rx_block=rx_block)
    assert rx_writes(fvm, range(len(expected))) == expected
    assert fvm._rx_durable[MSG] == floor


def test_a_jump_beyond_the_floor_is_written_before_it_is_accepted():
    fvm = FreshnessManager(rx_block=10)
    fvm.accept_rx(MSG, 0)
    assert fvm.writes == 1 and fvm._rx_durable[MSG] == 10
    fvm.accept_rx(MSG, 50)  # beyond the floor: reserve 50 + block first
    assert fvm.writes == 2 and fvm._rx_durable[MSG] == 60 and fvm.rx_last(MSG) == 50


def test_sender_reserves_its_next_block_half_way_through_each_block():
    fvm = FreshnessManager(tx_block=10)
    writes = []
    for v in range(41):
        assert fvm.next_tx(MSG, 2 ** 48 - 1) == v
        writes.append(fvm.writes)
    # first value: reservation 10 written before it is used; from 5 (v >= durable - 5) on,
    # the next block; and so on
    assert writes == [1] * 5 + [2] * 10 + [3] * 10 + [4] * 10 + [5] * 6
    assert fvm._tx_durable[MSG] == 50


def test_sender_reservation_stops_at_the_top_of_the_range():
    fvm = FreshnessManager(tx_block=10)
    top, writes = 10, []
    for v in range(top + 1):
        assert fvm.next_tx(MSG, top) == v
        writes.append(fvm.writes)
    # 0: reserve 10; 5 (half-way, the reservation 10 <= top): reserve up to top + 1 only; then
    # nothing more can be reserved, and top itself is the last value
    assert writes == [1] * 5 + [2] * 6
    assert fvm._tx_durable[MSG] == top + 1
    with pytest.raises(FreshnessError, match="exhausted"):
        fvm.next_tx(MSG, top)


def gated_writer(fvm):
    """Make the background writer's store writes wait for ``gate``; count every write."""
    gate, entered, calls = threading.Event(), threading.Event(), []
    save = fvm._save

    def slow_save(tx, rx):
        if threading.current_thread().name == "vcas-secoc-freshness":
            entered.set()
            assert gate.wait(10.0)
        save(tx, rx)
        calls.append(threading.current_thread().name)

    fvm._save = slow_save
    return gate, entered, calls


@pytest.mark.parametrize("side", ["tx", "rx"])
def test_while_a_reservation_is_being_written_no_second_one_is_asked_for(tmp_path, side):
    fvm = FreshnessManager(tmp_path / "f.json", tx_block=10, rx_block=10, fsync=False)
    gate, entered, calls = gated_writer(fvm)
    step = ((lambda v: fvm.next_tx(MSG, 2 ** 48 - 1)) if side == "tx"
            else (lambda v: fvm.accept_rx(MSG, v)))
    try:
        for v in range(7):  # the first reservation by the caller; half-way: the background one
            step(v)
        assert entered.wait(10.0)
        for v in range(7, 10):  # still inside the block on disk while the writer is held
            step(v)
        gate.set()
        deadline = time.monotonic() + 10.0
        while len(calls) < 2 and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.2)  # a second, redundant background write would come now
        assert calls == ["MainThread", "vcas-secoc-freshness"]
    finally:
        gate.set()
        fvm.close()


def test_one_background_writer_thread_per_manager_and_it_never_keeps_the_process_alive(tmp_path):
    fvm = FreshnessManager(tmp_path / "f.json", tx_block=4, rx_block=4, fsync=False)
    before = {t.ident for t in threading.enumerate()}
    try:
        for v in range(40):
            fvm.next_tx(MSG, 2 ** 48 - 1)
            fvm.accept_rx("OTHER", v)
        writers = [t for t in threading.enumerate()
                   if t.name == "vcas-secoc-freshness" and t.ident not in before]
        assert len(writers) == 1 and writers[0].daemon
    finally:
        fvm.close()
    assert fvm._writer is None
    stored = json.loads((tmp_path / "f.json").read_text())
    assert stored["tx"][MSG] >= 40 and stored["rx"]["OTHER"] >= 39  # close() wrote the marks


def test_a_store_of_another_format_is_refused_naming_the_format(tmp_path):
    p = tmp_path / "f.json"
    p.write_text(json.dumps({"format": "something else", "tx": {}, "rx": {}}))
    with pytest.raises(FreshnessError, match="format must be 'vcas-secoc-freshness 1'"):
        FreshnessManager(p)


@pytest.mark.parametrize("kw", [{"tx_block": 1}, {"rx_block": 1}, {"tx_block": 0}])
def test_a_block_below_two_values_is_refused(kw):
    with pytest.raises(ValueError, match=r"^tx_block and rx_block must be >= 2$"):
        FreshnessManager(**kw)


def test_blocks_of_two_values_work():
    fvm = FreshnessManager(tx_block=2, rx_block=2)
    assert [fvm.next_tx(MSG, 100) for _ in range(5)] == [0, 1, 2, 3, 4]
    for v in range(5):
        fvm.accept_rx(MSG, v)
    assert fvm.rx_last(MSG) == 4


@pytest.mark.timeout(30)
def test_a_range_smaller_than_one_block_is_reserved_exactly_once():
    fvm = FreshnessManager(tx_block=10)
    assert [fvm.next_tx(MSG, 3) for _ in range(4)] == [0, 1, 2, 3]
    assert fvm.writes == 1 and fvm._tx_durable[MSG] == 4  # values < 4: the whole range


def test_a_restarted_sender_starts_exactly_two_receiver_blocks_above_its_reservation(tmp_path):
    p = tmp_path / "f.json"
    p.write_text(json.dumps({"format": "vcas-secoc-freshness 1", "tx": {MSG: 1234}, "rx": {}}))
    fvm = FreshnessManager(p, rx_block=100, fsync=False)
    try:
        assert fvm.next_tx(MSG, 2 ** 48 - 1) == 1234 + 2 * 100
    finally:
        fvm.close()
