"""The SecOC issue's attacks as HIL faults (hil/attackers.py), closed loop, SecOC off and on.

Without SecOC each attack must do what the issue found (the attack is real: a false brake, or a
lost AEB intervention); with ``--bench secoc=true`` it must change nothing the brake ECU does:
the same states, counters and outcome as the run without the attack, every frame the attacker
sent rejected by the ECU and counted in ``report.json`` ``secoc.ecu``.
"""
from __future__ import annotations

import json
import os
import stat

import pytest

from hil.attackers import ATTACK_FAULT_SPECS, ATTACKS
from hil.faults import FAULTS, FaultError, parse_fault, parse_faults
from hil.runner import BenchConfig, RunOptions, run
from hil.scenarios import apply_overrides, get_scenario
from vcas.errors import UserError

CCRS = ("ccrs", ["ego_speed_kmh=40", "ttc_start_s=2.5"])
FA = ("fa-following-2s", ["duration_s=2"])
#: what the ECU did: equal with and without an attack when SecOC is on
ECU_FIELDS = ("outcome", "collision", "ecu_states_seen", "ecu_counters", "ecu_reject_reasons_seen",
              "max_actual_decel_mps2", "ego_final_speed_kmh", "sim_time_s")


def _run(tmp, case, faults=(), secoc=False, tag="", pwm_brake="backup"):
    name, sets = case
    out = tmp / f"{name}-{'-'.join(faults) or 'none'}-{secoc}-{pwm_brake}{tag}"
    return run(RunOptions(apply_overrides(get_scenario(name), sets), out, plot=False,
                          faults=parse_faults(list(faults)),
                          bench=BenchConfig(secoc=secoc, pwm_brake=pwm_brake)))


@pytest.fixture(scope="module")
def baseline(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("attack-baseline")
    return {(case[0], secoc): _run(tmp, case, secoc=secoc) for case in (CCRS, FA)
            for secoc in (False, True)}


# -- parsing ----------------------------------------------------------------------------------
def test_every_attack_is_a_fault_with_its_defaults():
    assert set(ATTACKS) <= set(FAULTS)
    assert {s.partition(":")[0] for s in ATTACK_FAULT_SPECS} == set(ATTACKS)
    for spec in ATTACK_FAULT_SPECS:
        assert parse_fault(spec).is_attack and not parse_fault(spec).is_bus_fault
    fb = parse_fault("forge-brake")
    assert (fb.every, fb.at_s) == (0, 1.0)  # 0: the attacker's default, every 3rd
    assert parse_fault("forge-brake:5@0.2").every == 5
    assert parse_fault("forge-release").at_s is None  # @brake
    assert parse_fault("replay").at_s is None
    assert parse_fault("forge-kickdown").at_s == 2.0
    assert parse_fault("flood:2500").rate_hz == 2500.0
    assert parse_fault("flood").at_s == 0.5


@pytest.mark.parametrize("spec, text", [
    ("forge-brake:", "empty argument"),
    ("forge-brake:0", "EVERY must be a whole number 1..1000"),
    ("forge-kickdown:2.5", "EVERY must be a whole number"),
    ("flood:fast", "RATE_HZ must lie in 1..100000"),
    ("flood:0", "RATE_HZ must lie in 1..100000"),
    ("replay:3", "takes no argument"),
    ("forge-release@", "empty @WHEN"),
    ("forge-brek", "did you mean 'forge-brake'"),
])
def test_bad_attack_specs_are_one_line(spec, text):
    with pytest.raises(FaultError) as exc:
        parse_fault(spec)
    assert text in str(exc.value) and "\n" not in str(exc.value)


def test_one_attack_per_run():
    with pytest.raises(FaultError, match="one attack per run"):
        parse_faults(["forge-brake", "flood"])
    assert parse_faults(["forge-brake", "drop:10%"]).attack.name == "forge-brake"


def test_attack_time_after_the_end_is_refused_before_running(tmp_path):
    with pytest.raises(UserError, match="would never fire"):
        _run(tmp_path, FA, ["forge-brake@5"])


# -- SecOC on the bench, no attack -------------------------------------------------------------
def test_secoc_bench_changes_nothing_the_car_does_and_authenticates_every_frame(baseline):
    off, on = baseline[("ccrs", False)], baseline[("ccrs", True)]
    for k in ECU_FIELDS:
        assert on[k] == off[k], k
    assert off.get("secoc") is None  # reports without SecOC and attack are as before
    sec = on["secoc"]
    assert sec["enabled"] and sec["ecu_rejected"] == 0
    # the round-trip monitor works on verified status frames only, and finds them on time
    for rep in (off, on):
        lrt = rep["link_round_trip"]
        assert lrt["samples"] > 200 and lrt["late_samples"] == 0 and lrt["stale_echoes"] == 0
        assert lrt["max_round_trip_s"] <= 0.011
    sent = on["frames_sent_by_node"]
    # every genuine request and dynamics frame reached the ECU core through the verifier (but
    # the last of each, sent after the ECU's last tick of the run)
    genuine = sent["gateway"]["0x100"] + sent["vehicle"]["0x120"]
    assert genuine - 2 <= sec["ecu"]["accepted"] <= genuine
    assert sent["gateway"]["0x102"] > sent["gateway"]["0x100"]  # + the sync's authenticators
    assert sec["gateway_rx"]["accepted"] >= sent["ecu"]["0x101"] - 2


def test_secoc_bench_reruns_are_byte_identical(tmp_path):
    out = tmp_path / "fa-following-2s-none-True-backupa"
    a = _run(tmp_path, FA, secoc=True, tag="a")
    first = (out / "trace.log").read_bytes()
    b = _run(tmp_path, FA, secoc=True, tag="a")  # same directory: old freshness stores removed
    assert a["secoc"]["ecu"] == b["secoc"]["ecu"]
    assert (out / "trace.log").read_bytes() == first
    assert json.loads((out / "secoc" / "gateway-fv.json").read_text())["format"]
    assert stat.S_IMODE(os.stat(out / "secoc").st_mode) == 0o700
    for f in ("TEST_ONLY_bench.key", "gateway-fv.json", "ecu-fv.json", "vehicle-fv.json"):
        assert stat.S_IMODE(os.stat(out / "secoc" / f).st_mode) == 0o600, f


# -- the attacks ------------------------------------------------------------------------------
def _assert_nothing_changed(rep, base):
    for k in ECU_FIELDS:
        assert rep[k] == base[k], k
    att, ecu = rep["attack"], rep["secoc"]["ecu"]
    assert not att["false_brake"] and not att["aeb_lost"]
    assert att["data_frames_sent"] > 0 and att["auth_frames_sent"] == att["data_frames_sent"]
    # every authenticator of the attacker's is rejected as forged or replayed (never accepted:
    # the accepted count is the genuine one); each of its data frames is counted with its
    # authenticator (a replayed pair) or on its own as unpaired, but the <= 4 still held at the
    # end of the run
    assert ecu["accepted"] == base["secoc"]["ecu"]["accepted"]
    assert ecu["forged"] + ecu["replayed"] + ecu["stale"] == att["auth_frames_sent"]
    matched = ecu["replayed"] + ecu["stale"]
    assert matched + ecu["unpaired"] >= att["data_frames_sent"] - 4
    assert rep["secoc"]["ecu_rejected"] >= att["auth_frames_sent"]


def test_forge_brake_brakes_a_following_car_without_secoc_not_with_it(baseline, tmp_path):
    off = _run(tmp_path, FA, ["forge-brake:3@0.5"])
    assert off["attack"]["false_brake"] and off["max_actual_decel_mps2"] > 5.0
    assert off["ego_final_speed_kmh"] < 40.0
    assert not off["brake_requested"]  # V-CAS never asked: the forged frames did it
    assert off["attack"]["data_frames_sent"] == off["attack"]["genuine_seen"]["VCAS_BRAKE_REQUEST"] // 3
    on = _run(tmp_path, FA, ["forge-brake:3@0.5"], secoc=True)
    _assert_nothing_changed(on, baseline[("fa-following-2s", True)])
    assert on["ego_final_speed_kmh"] == 50.0


@pytest.mark.parametrize("spec", ["forge-kickdown:3@0.5", "forge-release", "replay", "flood"])
def test_attack_loses_aeb_without_secoc_not_with_it(spec, baseline, tmp_path):
    # the CAN channel alone is talked out of braking: collision
    off = _run(tmp_path, CCRS, [spec], pwm_brake="none")
    assert off["attack"]["aeb_lost"] and off["collision"]
    assert baseline[("ccrs", False)]["outcome"] == "avoided"
    # with the PWM backup the ECU's foreign-sender diagnosis degrades the CAN path and the PWM
    # brake module stops the car: the attack is detected, AEB is not lost (defence in depth)
    backup = _run(tmp_path, CCRS, [spec])
    assert backup["outcome"] == "avoided" and not backup["attack"]["aeb_lost"]
    assert backup["brake_channels"]["braked_by"] == "pwm"
    assert backup["state_changes"]["DTC"][-1][1].startswith("FOREIGN_")
    on = _run(tmp_path, CCRS, [spec], secoc=True)
    _assert_nothing_changed(on, baseline[("ccrs", True)])
    assert on["outcome"] == "avoided"
    kinds = on["secoc"]["ecu"]
    if spec == "replay":  # the recorded genuine frames: their MACs are right, their values old
        assert kinds["replayed"] > 0 and kinds["forged"] == 0
    else:
        assert kinds["forged"] == on["attack"]["auth_frames_sent"]


def test_attack_never_armed_is_listed_as_not_fired(tmp_path):
    rep = _run(tmp_path, FA, ["forge-release"])  # no genuine brake request to release
    assert rep["faults_not_fired"] == ["forge-release"]
    assert rep["attack"]["data_frames_sent"] == 0 and rep["attack"]["start_s"] is None


def test_the_attackers_frames_are_in_the_trace_but_not_the_gateways_requests(tmp_path):
    rep = _run(tmp_path, FA, ["forge-brake:3@0.5"])
    assert rep["frames_sent_by_node"]["attacker"]["0x100"] == rep["attack"]["data_frames_sent"]
    assert rep["brake_request_frames"] == 0 and rep["false_activation"] is False


def test_with_secoc_the_ego_speed_still_reaches_risk(tmp_path):
    """The gateway verifies VEHICLE_DYNAMICS with SecOC as the ECU does, so the ego speed (the
    stopping-distance form of CCRb) is there with SecOC on: the same stop as without."""
    off = _run(tmp_path, ("ccrb", []))
    on = _run(tmp_path, ("ccrb", []), secoc=True)
    assert on["gateway_stats"]["dynamics_rx"] == off["gateway_stats"]["dynamics_rx"] > 0
    assert on["gateway_stats"]["rx_secoc"]["accepted"] >= 2 * on["gateway_stats"]["dynamics_rx"] - 2
    for k in ("outcome", "min_gap_m", "first_brake_ttc_s"):
        assert on.get(k) == off.get(k), k
