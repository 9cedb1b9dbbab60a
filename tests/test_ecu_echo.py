"""The brake ECU echoes the E2E COUNTER of the request in force in BRAKE_ECU_STATUS
(REQUEST_COUNTER_ECHO / REQUEST_ECHO_VALID), the input of the gateway's round-trip monitor.

"In force": the last request frame that passed every message check (CRC, sender, E2E usable,
range), at most request_timeout_s (30 ms, restated here on purpose) old. Frames the ECU does not
accept never change the echo.
"""
from __future__ import annotations

from tests.test_ecu_core import CYCLE_S, Sim

REQUEST_TIMEOUT_S = 0.030


def last(sim):
    return sim.decoded()[-1][1]


def echo(sim):
    d = last(sim)
    return None if d["REQUEST_ECHO_VALID"] == "NONE" else int(d["REQUEST_COUNTER_ECHO"])


def test_no_echo_before_any_request_and_in_init(db):
    sim = Sim(db)
    sim.ecu.step(sim.t, [])
    sim.cycle(dt=0.05)
    assert sim.ecu.request_counter_echo is None
    assert all(d["REQUEST_ECHO_VALID"] == "NONE" and d["REQUEST_COUNTER_ECHO"] == 0
               for _, d in sim.decoded())


def test_first_frame_of_a_sequence_is_not_echoed_the_second_is(db):
    sim = Sim(db)
    sim.ecu.step(sim.t, [])
    sim.cycle(dt=0.05)
    sim.cycle("NONE")  # counter 0: E2E INITIAL, never used
    assert echo(sim) is None
    sim.cycle("NONE")  # counter 1: OK -> accepted
    assert echo(sim) == 1 and sim.ecu.request_counter_echo == 1


def test_echo_follows_every_accepted_counter_through_the_wrap(db):
    sim = Sim(db)
    sim.boot()
    seen = []
    for _ in range(40):
        sim.cycle("PARTIAL", 3.0)
        seen.append(echo(sim))
    assert seen == [(2 + k) % 16 for k in range(40)]  # boot used counters 0 and 1


def test_echo_is_the_last_of_several_frames_in_one_step(db):
    sim = Sim(db)
    sim.boot()
    sim.step([sim.dynamics(), sim.request("WARN"), sim.request("PARTIAL", 2.0)])
    assert echo(sim) == 3


def test_rejected_frames_leave_the_echo_alone(db):
    sim = Sim(db)
    sim.boot()
    assert echo(sim) == 1
    bad_crc = sim.request("FULL", 5.0)
    bad = bad_crc._replace(data=bytes([bad_crc.data[0] ^ 0xFF]) + bad_crc.data[1:])
    sim.step([sim.dynamics(), bad])
    assert last(sim)["REJECT_REASON"] == "CRC" and echo(sim) == 1
    sim.step([sim.dynamics(), sim.request("FULL", 11.5)])  # above target_decel_max: RANGE
    assert last(sim)["REJECT_REASON"] == "RANGE" and echo(sim) == 1
    sim.step([sim.dynamics(), sim.request("FULL", 5.0, counter=sim.req_counter - 1)])  # REPEATED
    assert echo(sim) == 1


def test_echo_is_kept_exactly_request_timeout_then_none(db):
    sim = Sim(db)
    sim.boot()
    t_acc = sim.t  # the request (counter 1) was accepted at this step
    sim.cycle(n=2)  # 20 ms, no request
    assert echo(sim) == 1
    sim.step([sim.dynamics()], dt=round(t_acc + REQUEST_TIMEOUT_S - sim.t, 6))  # exactly 30 ms
    assert sim.ecu.request_counter_echo == 1 and echo(sim) == 1
    sim.step([sim.dynamics()], dt=0.001)  # 31 ms: the request timed out
    assert sim.ecu.state == "TIMEOUT" and sim.ecu.request_counter_echo is None
    sim.step([sim.dynamics()], dt=0.009)  # the next status frame says so
    assert last(sim)["ECU_STATE"] == "TIMEOUT" and echo(sim) is None
    sim.cycle("PARTIAL", 2.0)  # a new sequence: the ECU re-qualifies, then echoes again
    sim.cycle("PARTIAL", 2.0)
    assert echo(sim) == sim.req_counter - 1


def test_reset_clears_the_echo(db):
    sim = Sim(db)
    sim.boot()
    assert sim.ecu.request_counter_echo == 1
    sim.ecu.reset()
    assert sim.ecu.request_counter_echo is None


def test_echo_signals_come_from_the_dbc(db):
    st = db.get_message_by_name("BRAKE_ECU_STATUS")
    echo_sig = st.get_signal_by_name("REQUEST_COUNTER_ECHO")
    valid = st.get_signal_by_name("REQUEST_ECHO_VALID")
    assert echo_sig.length == 4 and (echo_sig.minimum, echo_sig.maximum) == (0, 15)
    assert {str(v) for v in valid.choices.values()} == {"NONE", "VALID"}
    assert CYCLE_S * 16 == 0.16  # the wrap the gateway's monitor documents
