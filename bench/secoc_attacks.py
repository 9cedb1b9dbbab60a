"""Benchmark: the SecOC issue's attacks closed loop, SecOC off and on. Prints ONE JSON line per
run, and with ``--markdown`` the README's table.

Each attack of ``hil.attackers.ATTACK_FAULT_SPECS`` (and no attack) runs on CCRs 40 km/h and on
fa-following-2s, with ``--bench secoc=false`` and ``secoc=true``; without SecOC twice: with the
PWM brake module off (``pwm_brake=none``: what the attack does to the CAN channel alone) and in
``backup`` (the bench's default: the PWM line brakes once the gateway says the CAN path is
degraded). A false brake is the ECU braking
the car (ACTUAL_DECEL > 0.5 m/s^2) in a case where nothing should brake; a lost AEB intervention
a collision in an AEB case.

    python bench/secoc_attacks.py --out /tmp/secoc-attacks --markdown
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from hil.attackers import ATTACK_FAULT_SPECS  # noqa: E402
from hil.faults import parse_faults  # noqa: E402
from hil.runner import BenchConfig, RunOptions, run  # noqa: E402
from hil.scenarios import apply_overrides, get_scenario  # noqa: E402

CASES = (("CCRs 40", "ccrs", ["ego_speed_kmh=40"]), ("fa-following-2s", "fa-following-2s", []))


#: (SecOC, PWM brake module) of each attack's rows
SETTINGS = ((False, "none"), (False, "backup"), (True, "backup"))


def one(out: Path, label, name, sets, spec, secoc, pwm_brake="backup") -> dict:
    t0 = time.perf_counter()
    faults = [spec] if spec else []
    d = out / f"{name}-{spec or 'none'}-{'on' if secoc else 'off'}-{pwm_brake}".replace(":", "_")
    rep = run(RunOptions(apply_overrides(get_scenario(name), sets), d, plot=False,
                         faults=parse_faults(faults),
                         bench=BenchConfig(secoc=secoc, pwm_brake=pwm_brake)))
    ecu = (rep.get("secoc") or {}).get("ecu") or {}
    att = rep.get("attack") or {}
    return {"bench": "secoc_attacks", "case": label, "attack": spec or "none", "secoc": secoc,
            "pwm_brake": pwm_brake, "braked_by": rep["brake_channels"]["braked_by"],
            "outcome": rep["outcome"], "collision": rep["collision"],
            "impact_speed_kmh": rep["impact_speed_kmh"],
            "max_actual_decel_mps2": rep["max_actual_decel_mps2"],
            "ego_final_speed_kmh": rep["ego_final_speed_kmh"],
            "ecu_states_seen": sorted(rep["ecu_states_seen"]),
            "gateway_final_fault_code": rep["gateway_final_fault_code"],
            "false_brake": bool(att.get("false_brake")), "aeb_lost": bool(att.get("aeb_lost")),
            "fired": spec is None or spec not in rep["faults_not_fired"],
            "attack_frames": att.get("data_frames_sent", 0) + att.get("auth_frames_sent", 0),
            "ecu_secoc_rejected": {k: v for k, v in ecu.items()
                                   if v and k not in ("accepted", "synced")},
            "ecu_secoc_accepted": ecu.get("accepted"),
            "wall_s": round(time.perf_counter() - t0, 2)}


def markdown(rows) -> str:
    out = ["| case | attack | SecOC | PWM brake | outcome | braked by | max decel m/s^2 | "
           "final km/h | ECU states | gateway fault | attack frames | ECU SecOC rejected |",
           "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        what = r["outcome"]
        if r["false_brake"]:
            what = (f"**false brake** to {r['ego_final_speed_kmh']:g} km/h (V-CAS: "
                    f"{r['outcome']})")
        if r["aeb_lost"]:
            what += f" at {r['impact_speed_kmh']:g} km/h (**AEB lost**)"
        if not r["fired"]:
            what += " (attack never armed)"
        rej = ", ".join(f"{k} {v}" for k, v in r["ecu_secoc_rejected"].items()) or "-"
        out.append(f"| {r['case']} | `{r['attack']}` | {'on' if r['secoc'] else 'off'} | "
                   f"{r['pwm_brake']} | {what} | {r['braked_by'] or '-'} | "
                   f"{r['max_actual_decel_mps2']:g} | {r['ego_final_speed_kmh']:g} | "
                   f"{' '.join(r['ecu_states_seen'])} | {r['gateway_final_fault_code']} | "
                   f"{r['attack_frames']} | {rej if r['secoc'] else 'n/a'} |")
    return "\n".join(out)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=None, help="run directories (default: a temporary one)")
    ap.add_argument("--markdown", action="store_true", help="also print the README table")
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(args.out or tmp)
        rows = []
        for label, name, sets in CASES:
            for spec in (None, *ATTACK_FAULT_SPECS):
                for secoc, pwm_brake in SETTINGS:
                    r = one(out, label, name, sets, spec, secoc, pwm_brake)
                    rows.append(r)
                    print(json.dumps(r), flush=True)
        if args.markdown:
            print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
