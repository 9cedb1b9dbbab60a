"""The closed-loop HIL bench: the whole V-CAS chain tested without a car.

    hil.scenarios  Euro NCAP CCRs/CCRm/CCRb and false-activation cases, as data with units
    hil.world      ego/target kinematics (1 ms step) and the vehicle's CAN node
    hil.sensors    objects sensor: 3D box -> calibrated rig -> Detections (noise, dropout, latency)
    hil.render     synthetic camera frames (road, target rear, tail lamps) for --sensor render
    hil.oracle     the detector used on rendered frames (projected ground truth)
    hil.camera     --sensor camera: real car photos composited on a real road, for a real detector
    hil.detection_quality  recall / precision / IoU by range bin against the ground truth
    hil.faults     --fault parsing, the TapBus proxy in front of the gateway, the second sender
    hil.trace      the recorder: trace file with simulated time, counts, E2E check
    hil.clock      the one clock: a scheduler that steps nodes from due event to due event
    hil.nodes      the bench's nodes and RATES, the one table of their periods and order
    hil.bus        the one place the bus is chosen (in-process virtual, or socketcan + `vcas ecu`)
    hil.timeline   what a run saw: bus events and the report.png series
    hil.runner     one closed-loop run: builds the nodes and runs them on the clock
    hil.report     report.json / report.png, Euro NCAP points
    hil.sweep      `vcas hil sweep euro-ncap|robustness`: suites, results.jsonl, resume, totals
    hil.sweep_engines  where a sweep's runs execute: this process, a process pool, or Ray
    hil.sweep_plots    summary.png: Euro NCAP impact-speed and robustness noise-cell heat maps

May import everything (vcas, actuation, firmware_sim, dbc); nothing imports hil.
"""
