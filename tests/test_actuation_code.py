"""actuation/ stays readable (issue 14): no module over 600 lines, and the split of the CAN
requester and the supervisor into several modules kept every import path callers use."""
from __future__ import annotations

import importlib
import logging
from pathlib import Path

import pytest

ACTUATION = Path(__file__).resolve().parents[1] / "actuation"
MAX_LINES = 600

#: every public module-level name of the two modules before they were split (hil/, vcas/cli,
#: bench/ and the tests import them from here)
OLD_PUBLIC = {
    "actuation.can_requester": (
        "REQUEST", "STATUS", "HEARTBEAT", "DYNAMICS", "ECU_STATES", "SYSTEM_STATES", "FAULT_CODES",
        "CAN_TIME_RANGES_S", "CanConfig", "EcuFeedback", "HeartbeatState", "request_signals",
        "heartbeat_signals", "encode_request", "encode_heartbeat", "decode_message",
        "decode_request", "decode_status", "open_bus_for", "BrakeRequester"),
    "actuation.supervisor": (
        "CAMERA_POSITIONS", "SUPERVISOR_RANGES", "MAX_WATCHDOG_TIMEOUT_S", "SupervisorConfig",
        "REQUEST_INTEGRITY_REJECTS", "SupervisorStatus", "SupervisorStopped", "Terminated",
        "CanLinkError", "CanLink", "can_link", "check_can_link", "Supervisor",
        "install_signal_handlers", "run_supervised", "supervised"),
}


def test_no_actuation_module_is_longer_than_600_lines():
    long = [f"{p.name} ({n} lines)" for p in sorted(ACTUATION.glob("*.py"))
            if (n := len(p.read_text().splitlines())) > MAX_LINES]
    assert not long, long


@pytest.mark.parametrize("module", sorted(OLD_PUBLIC))
def test_every_name_is_still_imported_from_the_old_module(module):
    mod = importlib.import_module(module)
    missing = [n for n in OLD_PUBLIC[module] if not hasattr(mod, n)]
    assert not missing, f"{module} lost {missing}"
    assert set(mod.__all__) <= set(dir(mod))


def test_the_config_sections_stay_where_vcas_config_names_them():
    from vcas.config import SECTIONS

    for section in ("can", "supervisor"):
        module, _, attr = SECTIONS[section].partition(":")
        cls = getattr(importlib.import_module(module), attr)
        assert cls.__module__ == module


@pytest.mark.parametrize("module, logger", [
    ("actuation.can_cyclic", "actuation.can_requester"),
    ("actuation.can_receive", "actuation.can_requester"),
    ("actuation.supervisor_health", "actuation.supervisor"),
])
def test_split_modules_log_under_the_old_logger_name(module, logger):
    """A log configuration that filters 'actuation.can_requester' still sees every CAN-path line."""
    assert importlib.import_module(module).log is logging.getLogger(logger)
