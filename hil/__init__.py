"""The closed-loop HIL bench: the whole V-CAS chain tested without a car.

    hil.scenarios  Euro NCAP CCRs/CCRm/CCRb and false-activation cases, as data with units
    hil.world      ego/target kinematics (1 ms step) and the vehicle's CAN node
    hil.sensors    objects sensor: 3D box -> calibrated rig -> Detections (noise, dropout, latency)
    hil.render     synthetic camera frames (road, target rear, tail lamps) for --sensor render
    hil.oracle     the detector used on rendered frames (projected ground truth)
    hil.faults     --fault parsing, the TapBus proxy in front of the gateway, the second sender
    hil.trace      the recorder: trace file with simulated time, counts, E2E check
    hil.runner     one closed-loop run (virtual bus or socketcan with `vcas ecu` as a process)
    hil.report     report.json / report.png, Euro NCAP points
    hil.sweep      `vcas hil sweep euro-ncap|robustness`: suites, results.jsonl, resume, totals
    hil.sweep_engines  where a sweep's runs execute: this process, a process pool, or Ray
    hil.sweep_plots    summary.png: Euro NCAP impact-speed and robustness noise-cell heat maps

May import everything (vcas, actuation, firmware_sim, dbc); nothing imports hil.
"""
