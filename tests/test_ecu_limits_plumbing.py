"""EcuLimits / HydraulicParams: each check at its edge with its exact message; and the ECU's
SecOC filters get what they are given (freshness store, sync period, options). Written against
the survivors of the mutation run of ``firmware_sim/limits.py``, ``secoc_rx.py`` and
``secoc_tx.py`` (docs/mutation-report.md)."""
from __future__ import annotations

import pytest

from dbc import load_database
from dbc.freshness import FreshnessManager
from firmware_sim import EcuLimits, HydraulicParams
from firmware_sim.secoc_rx import EcuSecOC
from firmware_sim.secoc_tx import EcuStatusAuth, ecu_secoc
from vcas.cli import main

DB = load_database()


@pytest.mark.parametrize("cls, kw, exc, msg", [
    (EcuLimits, {"request_timeout_s": "0.03"}, TypeError,
     "EcuLimits.request_timeout_s must be a number, got '0.03'"),
    (HydraulicParams, {"tau_s": True}, TypeError, "HydraulicParams.tau_s must be a number, got True"),
    # a field after the one text field (foreign_sender_action) is checked too
    (EcuLimits, {"request_rate_window_s": "0.1"}, TypeError,
     "EcuLimits.request_rate_window_s must be a number, got '0.1'"),
    (EcuLimits, {"standstill_hold_max_s": -1.0}, ValueError,
     "EcuLimits.standstill_hold_max_s must be finite and >= 0, got -1.0"),
    (HydraulicParams, {"dead_time_s": float("inf")}, ValueError,
     "HydraulicParams.dead_time_s must be finite and >= 0, got inf"),
    (HydraulicParams, {"tau_s": 0.0}, ValueError, "HydraulicParams.tau_s must be > 0"),
    (EcuLimits, {"foreign_sender_action": "ignore"}, ValueError,
     "EcuLimits.foreign_sender_action must be one of latch, keep, got 'ignore'"),
    (EcuLimits, {"foreign_alive_s": 0.2, "foreign_sequence_live_s": 0.1}, ValueError,
     "EcuLimits.foreign_alive_s must not exceed foreign_sequence_live_s"),
    (EcuLimits, {"pedal_released_max_pct": 6.0}, ValueError,
     "EcuLimits.pedal_released_max_pct must not exceed the override thresholds, or OVERRIDE "
     "could never be left"),
])
def test_each_check_has_its_own_exact_message(cls, kw, exc, msg):
    with pytest.raises(exc) as info:
        cls(**kw)
    assert str(info.value) == msg


def test_every_limit_exactly_at_its_edge_is_accepted():
    EcuLimits(foreign_confirm_frames=1, request_rate_max_frames=1, rx_fifo_depth_frames=1)
    EcuLimits(foreign_alive_s=0.1, foreign_sequence_live_s=0.1)
    EcuLimits(brake_pedal_override_min_pct=100.0, accel_pedal_kickdown_pct=100.0)
    EcuLimits(pedal_released_max_pct=5.0, brake_pedal_override_min_pct=5.0)  # equal: can leave


def test_released_at_the_kickdown_threshold_is_refused():
    """A pedal 'released' at the kickdown level would be released and kicking down at once."""
    with pytest.raises(ValueError, match="pedal_released_max_pct must not exceed"):
        EcuLimits(pedal_released_max_pct=5.0, brake_pedal_override_min_pct=5.0,
                  accel_pedal_kickdown_pct=5.0)
    with pytest.raises(ValueError, match="foreign_confirm_frames must be an integer >= 1, got 0"):
        EcuLimits(foreign_confirm_frames=0)


@pytest.fixture
def ecu_key(tmp_path):
    assert main(["keys", "new", "--out-dir", str(tmp_path / "keys")]) == 0
    return tmp_path / "keys" / "ecu.key"


def test_the_ecus_two_filters_share_one_freshness_store(ecu_key, tmp_path):
    rx, tx = ecu_secoc(DB, ecu_key, tmp_path / "fv.json")
    assert rx.receiver.fvm is tx.tx.fvm


def test_status_auth_uses_the_given_store_and_sync_period(ecu_key):
    from dbc.secoc import load_key_file

    keys, fvm = load_key_file(ecu_key), FreshnessManager()
    auth = EcuStatusAuth(DB, keys, fvm, sync_period_s=0.5)
    assert auth.tx.fvm is fvm and auth.tx.sync_period_s == 0.5


def test_from_files_passes_its_options_on(ecu_key):
    clock = lambda: 123.0  # noqa: E731
    rx = EcuSecOC.from_files(DB, ecu_key, None, wall_clock=clock)
    assert rx.receiver.wall_clock is clock
