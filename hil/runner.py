"""The closed-loop HIL runner: world -> sensor -> real perception -> real actuation -> CAN -> ECU
-> CAN -> world, on one simulated clock.

Where this sits: the top of the bench. :func:`run` builds the bus (:mod:`hil.bus`, the one place
virtual and SocketCAN differ), the recorder and the nodes (:mod:`hil.nodes`, whose rates and
order live in one table, ``hil.nodes.RATES``), and one :class:`hil.clock.Scheduler` steps them
from due event to due event. The world integrates the ego at its fixed step (1 ms) between
events with the deceleration the vehicle last read from the bus, or the PWM brake module's if
larger (:mod:`hil.pwm_brake`, ``--bench pwm_brake``), capped by the tyres. Per run::

    camera @30 fps --latency--> perception (PerceptionBackend -> Supervisor.update) --+
    gateway @10 ms (Supervisor.tick: requests, heartbeat)  ---------- CAN ------------+
    ecu @10 ms + 5 ms phase (EcuNode(BrakeEcu), or a `vcas ecu` process on socketcan) |
    vehicle @10 ms (VEHICLE_DYNAMICS)                                                 |
    bus-read after every instant with a frame: vehicle <- BRAKE_ECU_STATUS (ACTUAL_DECEL),
      recorder -> trace (simulated time stamps), counts, E2E check
    sampler @10 ms (report.png series); world @1 ms (ego motion, contact, the run's end)

Every node has its own bus object, each wrapped in a counting :class:`hil.faults.TapBus`; the
loop is closed only through frames on the bus. On a virtual bus every bus object keeps the
simulated time its sender stamped (the ECU's request-rate check uses them). With ``socketcan``
the ECU is a separate ``vcas ecu`` process on the wall clock, so the run is paced in real time
and trace stamps are kernel time minus the start of the run.

Order within one instant t: the order of ``hil.nodes.RATES`` (fault schedule; camera capture;
perception of the frames whose latency has elapsed; gateway tick; second sender; delayed frames
released; ECU tick; vehicle dynamics; bus read; PWM brake module; sampler), then the world's
outcome check and its step to the next tick.

When a run ends: ``after_contact_s`` after a contact; a false-activation case
(``expect_brake=False``) otherwise at ``duration_s``. An AEB test (``expect_brake``) ends
``settle_s`` after its outcome is decided (the ego stopped, or in CCRm it was braked to the
target's speed), or at ``duration_s`` if that comes first; but if the ego is still closing on the
target at ``duration_s`` the run goes on until the outcome is decided, at most ``overrun_max_s``
more, and is reported ``decided: false`` when cut there. ``duration_s`` is the nominal length: a
hard stop only for false-activation cases (and for AEB runs no longer closing).

After that the gateway shuts down and the tail runs (world frozen, outcome measured): every other
node keeps its cycle until the recording stops, ``tail_s`` later, or with a ``delay`` fault once
the frames still held are on the bus, plus ``tail_s``; the bus is read on every tick of the tail.
The report.png series are sampled to the end of the recording.

Ctrl-C (SIGINT) ends a run cleanly: the trace is flushed and closed with every frame recorded up
to then, the gateway shut down, the ECU process stopped, and :class:`RunInterrupted` (a
``KeyboardInterrupt``) says when; no report is written.
"""
from __future__ import annotations

import dataclasses
import json
import logging
import math
import signal
import threading
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from dbc import load_database
from dbc.secoc_link import KINDS
from hil import nodes as N
from hil.bus import BenchError, BusSpec, open_bench_bus, parse_bus
from hil.camera import CameraConfig, shared_problem
from hil.clock import Pacer, Scheduler, SimClock
from hil.attackers import Attacker
from hil.faults import FaultPlan, RogueSender, TapBus
from hil.pwm_brake import PWM_BRAKE_MODES, BrakeChannels, PwmBrakeModule, PwmBrakeParams
from hil.report import build_report, write_plot
from hil.scenarios import Scenario
from hil.sensors import SensorConfig
from hil.timeline import Events, Timeline
from hil.trace import Recorder, trace_name_problem
from hil.world import VehicleNode, World
from vcas.errors import UserError

__all__ = ["BenchConfig", "BenchError", "BusSpec", "RunInterrupted", "RunOptions", "SimClock",
           "check_out_dir", "make_out_dir", "parse_bus", "run"]

log = logging.getLogger(__name__)

SENSORS = ("objects", "render", "camera")
SCORERS = ("ttc", "paper")


class RunInterrupted(KeyboardInterrupt):
    """Ctrl-C during a run: the trace is closed and readable up to ``t_s``."""

    def __init__(self, t_s: float, trace: Path | None) -> None:
        super().__init__(f"interrupted at t={t_s:.3f} s (simulated)")
        self.t_s = t_s
        self.trace = trace


@dataclass(frozen=True, slots=True)
class BenchConfig:
    """Bench timing and models (``--bench key=value``). Units in the names."""

    step_s: float = 0.001  # world integration step (fixed)
    # Supervisor.tick period: 100 Hz, the rate the gateway runs at on the Jetson; the requester
    # sends its 10 ms frames from it, so a faster tick changes nothing on the bus but costs time
    supervisor_tick_s: float = 0.01
    ecu_tick_s: float = 0.01  # the ECU firmware task period (its status cycle is 10 ms)
    # the ECU task is not synchronised with the gateway: it runs this far after the gateway's
    # 10 ms grid, so a request waits on average half a cycle, as on a real bus
    ecu_phase_s: float = 0.005
    sample_period_s: float = 0.01  # timeline resolution of report.png
    settle_s: float = 0.5  # keep running this long once the outcome is decided
    after_contact_s: float = 0.1  # keep running this long after a contact
    overrun_max_s: float = 30.0  # AEB tests: follow an undecided run this far past duration_s
    tail_s: float = 0.01  # after the supervisor shut down: one more ECU status cycle
    vehicle_hold_s: float = 0.1  # plant: last ACTUAL_DECEL kept this long without status
    ecu_start_timeout_s: float = 5.0  # socketcan: wait this long for the ECU process
    realtime_max_lag_s: float = 0.004  # paced runs: fall at most this far behind, then slip
    realtime_sleep_min_s: float = 0.001  # paced runs: sleep only when this far ahead (syscalls)
    socketcan_poll_s: float = 0.002  # socketcan: vehicle and recorder read their sockets this often
    # SecOC on the brake bus (hil.secoc_bench): the gateway, the ECU and the vehicle authenticate
    # their protected frames with the bench's TEST-ONLY key; files in OUT/secoc/
    secoc: bool = False
    # the brake module on the gateway's PWM line, the second actuator (hil.pwm_brake):
    # backup = applies only while the supervisor says the CAN path is degraded; both; none
    pwm_brake: str = "backup"
    pwm_brake_dead_time_s: float = 0.05  # the module's own dead time
    pwm_brake_tau_s: float = 0.15  # its first-order lag
    pwm_brake_min_duty_pct: float = 50.0  # below this duty the module brakes nothing
    pwm_brake_max_decel_mps2: float = 10.0  # deceleration at 100 % duty (linear in the duty)
    tyre_limit_mps2: float = 10.0  # ego: max(CAN, PWM) is capped here (= the ECU's saturation)
    sensor: SensorConfig = field(default_factory=SensorConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)  # --sensor camera (hil.camera)

    def __post_init__(self) -> None:
        if not 1e-4 <= self.step_s <= 0.005:
            raise ValueError("step_s must lie in 0.0001..0.005")
        for k in ("supervisor_tick_s", "ecu_tick_s", "socketcan_poll_s"):
            v = getattr(self, k)
            if not self.step_s - 1e-12 <= v <= 0.01 + 1e-12:
                raise ValueError(f"{k} must lie in step_s..0.01 (>= 100 Hz)")
        if not 0 <= self.ecu_phase_s < self.ecu_tick_s:
            raise ValueError("ecu_phase_s must lie in 0..ecu_tick_s")
        for k in ("sample_period_s", "settle_s", "after_contact_s", "overrun_max_s", "tail_s",
                  "vehicle_hold_s",
                  "ecu_start_timeout_s", "realtime_max_lag_s", "realtime_sleep_min_s"):
            if not (math.isfinite(getattr(self, k)) and getattr(self, k) >= 0):
                raise ValueError(f"{k} must be >= 0")
        if self.pwm_brake not in PWM_BRAKE_MODES:
            raise ValueError(f"pwm_brake must be one of {', '.join(PWM_BRAKE_MODES)}, "
                             f"got '{self.pwm_brake}'")
        self.pwm_brake_params()  # its range checks
        if not (math.isfinite(self.tyre_limit_mps2) and 0 < self.tyre_limit_mps2 <= 20):
            raise ValueError("tyre_limit_mps2 must lie in (0, 20] m/s^2")

    def pwm_brake_params(self) -> PwmBrakeParams:
        return PwmBrakeParams(self.pwm_brake_dead_time_s, self.pwm_brake_tau_s,
                              self.pwm_brake_min_duty_pct, self.pwm_brake_max_decel_mps2)


@dataclass(frozen=True, slots=True)
class RunOptions:
    scenario: Scenario
    out_dir: Path
    scorer: str = "ttc"
    sensor: str = "objects"
    bus: BusSpec = BusSpec()
    faults: FaultPlan = FaultPlan()
    realtime: bool = False
    plot: bool = True
    trace_name: str = "trace.log"
    app_config: object | None = None  # vcas.config.AppConfig (risk, policy, supervisor, ...)
    bench: BenchConfig = field(default_factory=BenchConfig)

    def __post_init__(self) -> None:
        if self.scorer not in SCORERS:
            raise UserError(f"--scorer must be one of {', '.join(SCORERS)}, got '{self.scorer}'")
        if self.sensor not in SENSORS:
            raise UserError(f"--sensor must be one of {', '.join(SENSORS)}, got '{self.sensor}'")



# -- the run -----------------------------------------------------------------------------------
def run(opts: RunOptions) -> dict:
    """Run one scenario closed-loop; write trace, report.json and (optionally) report.png.

    Returns the report dict. Raises :class:`vcas.errors.UserError` for bad set-ups (one line),
    :class:`RunInterrupted` on Ctrl-C (the trace closed, no report).
    """
    wall0 = time.perf_counter()
    app, db = _check(opts)
    out = Path(opts.out_dir)
    make_out_dir(out)
    b = _Bench(opts, app, db, out)
    try:
        b.build()
        sched, bench = b.sched, opts.bench
        # the nodes, in the order they fire within one instant (hil.nodes.RATES)
        b.faults = N.FaultSchedule(sched, b.bus, b.ecu_node, opts.faults.by_name("ecu-silent"))
        b.camera = N.Camera(opts.sensor, b.rig, bench.sensor, opts.faults, app.cameras, sched,
                            b.world, bench.camera, app.detector)
        b.perception = N.Perception(b.camera, b.backend, b.supervisor,
                                    (bench.sensor.tile_width_px, bench.sensor.tile_height_px))
        b.gateway = b.every(N.Gateway(b.supervisor))
        b.rogue = N.SecondSender(sched, b.rogue_sender) if b.rogue_sender is not None else None
        b.attack = N.AttackerNode(sched, b.attacker) if b.attacker is not None else None
        b.delay = N.DelayLine(sched, b.gw_bus) if b.delayed else None
        b.ecu = b.every(N.EcuTask(b.ecu_node)) if b.ecu_node is not None else None
        b.dynamics = b.every(N.Vehicle(b.vehicle, b.world, opts.scenario.accel_pedal_pct))
        b.bus_read = N.BusRead(b.vehicle, b.recorder)
        sched.on_activity(b.bus_read)
        b.pwm_brake = N.PwmBrake(b.brakes.module, b.supervisor, b.pwm, bench.pwm_brake) \
            if b.brakes.module is not None else None
        if b.pwm_brake is not None:  # the pin and the supervisor's decision, after each step
            sched.on_activity(b.pwm_brake)
        if b.bus.realtime:  # other processes send on their own clock: read the sockets too
            b.every(b.bus_read, period="bench.socketcan_poll_s")
        b.sampler = b.every(N.Sampler(b.timeline, b.world, b.perception, b.events, b.bus_read,
                                      b.pwm, b.brakes))
        b.start()
        k_end = b.closed_loop()
        b.tail(k_end)
        report = b.report(wall0)
        if opts.plot:
            write_plot(out / "report.png", b.timeline, report)
            report["plot"] = str(out / "report.png")
        (out / "report.json").write_text(json.dumps(report, indent=2, default=_json_default)
                                         + "\n")
        return report
    except KeyboardInterrupt:
        t = b.clock.now
        b.close()
        raise RunInterrupted(t, b.recorder.path if b.recorder is not None else None) from None
    finally:
        b.close()


def _check(opts: RunOptions):
    """User mistakes first, before anything is made or simulated; returns (AppConfig, DBC)."""
    opts.faults.check_schedule(opts.scenario.duration_s, opts.scenario.name)
    problem = trace_name_problem(opts.trace_name)
    if problem:
        raise UserError(f"--trace {problem}")
    if opts.sensor == "camera":
        problem = shared_problem(opts.bench.camera.shared_dir)
        if problem:
            raise UserError(problem)
    from vcas.config import AppConfig

    app = opts.app_config if opts.app_config is not None else AppConfig()
    # the gateway's contract: [can] dbc_path when the config names one (a DBC that breaks the
    # contract is one ContractError line before anything runs); the ECU keeps its own copy
    return app, load_database(app.can.dbc_path)


class _End:
    """When the closed loop stops (see the module docstring): checked on every world tick."""

    def __init__(self, scn: Scenario, bench: BenchConfig, world: World) -> None:
        self.scn, self.bench, self.world = scn, bench, world
        dt = bench.step_s
        self.dt = dt
        self.n_max = int(round(scn.duration_s / dt))
        # an AEB test is only over once decided: an ego the AEB left rolling towards the target
        # (this ego has no driver and does not coast) is followed past duration_s to contact or
        # stop, up to overrun_max_s
        self.n_cap = self.n_max + (int(round(bench.overrun_max_s / dt)) if scn.expect_brake else 0)
        self.stop_at: float | None = None  # set once the outcome is decided

    def running(self, k: int) -> bool:
        """Tick k still belongs to the run (checked before its instant)."""
        if k <= self.n_max:
            return True
        w = self.world
        return k <= self.n_cap and self.stop_at is None and w.ego.speed_mps > w.target.speed_mps

    def decided(self, t: float) -> bool:
        """After the instant at t: the outcome is known and its settling time is over."""
        if self.stop_at is None:
            w = self.world
            if w.collision:
                self.stop_at = t + self.bench.after_contact_s
            elif self.scn.expect_brake and _outcome_decided(self.scn, w):
                self.stop_at = t + self.bench.settle_s
        return self.stop_at is not None and t >= self.stop_at - 1e-9

    def is_decided(self) -> bool:
        """For the report: decided during the run, or by the state the run ended in (past
        duration_s a run also ends when the ego is no longer closing, which can be the very step
        in which it came to a stop, before :meth:`decided` saw it)."""
        if self.stop_at is not None or not self.scn.expect_brake:
            return True
        return self.world.collision or _outcome_decided(self.scn, self.world)


class _Bench:
    """The parts of one run and the three phases that use them: closed loop, tail, report."""

    def __init__(self, opts: RunOptions, app, db, out: Path) -> None:
        self.opts, self.app, self.db, self.out = opts, app, db, out
        self.bench = opts.bench
        self.clock = SimClock()
        self.bus = None
        self.recorder: Recorder | None = None
        self.supervisor = None
        self.ecu_node = None
        self.rogue_sender = None
        self.attacker: Attacker | None = None
        self.secoc = None  # hil.secoc_bench.BenchSecOC with --bench secoc=true
        self._fvms: list = []  # the nodes' freshness managers, closed at the end
        self.ecu_secoc = None
        self.closed = False
        self._rates = None

    def every(self, node, period: str | None = None):
        """Put ``node`` on the clock at its declared period and phase (``hil.nodes.RATES``)."""
        per, phase = self._rates[node.name]
        if period is not None:  # a second, conditional rate of the node (also in RATES)
            per = float(getattr(self.bench, period.partition(".")[2]))
        sched = self.sched
        n = sched.ticks(per)
        sched.every(node, n, int(round(phase / self.bench.step_s)) % n)
        return node

    def build(self) -> None:
        """The bus, the recorder, the gateway, the ECU, perception and the world."""
        opts, bench, db = self.opts, self.bench, self.db
        self._rates = N.periods(bench, db)
        self.bus = open_bench_bus(opts.bus, db, bench.ecu_start_timeout_s)
        self.realtime = opts.realtime or self.bus.realtime
        self.pacer = Pacer(bench.realtime_max_lag_s, bench.realtime_sleep_min_s) \
            if self.realtime else None
        self.sched = Scheduler(bench.step_s, self.clock, self.pacer)
        if bench.secoc:
            if not self.bus.in_process_ecu:
                raise UserError("--bench secoc=true: the bench's SecOC runs with the in-process "
                                "ECU only (virtual bus); on socketcan run `vcas ecu --secoc-key`")
            from hil.secoc_bench import provision

            self.secoc = provision(self.out)
        self._build_recorder()
        self._build_taps()
        self._build_gateway()
        self._build_perception()

    def _build_recorder(self) -> None:
        bus = self.bus
        self.recorder = Recorder(bus.open(), self.out / self.opts.trace_name, self.db,
                                 timestamp=bus.stamp, channel_name=bus.trace_channel)
        self.events = Events()
        self.timeline = Timeline()

    def _build_taps(self) -> None:
        opts, bus, clock, db = self.opts, self.bus, self.clock, self.db
        bus_faults = opts.faults.bus_faults
        self.delayed = any(f.name == "delay" for f in bus_faults)
        # on socketcan each node receives only what it reads (kernel filters, fewer system
        # calls): the gateway the ECU status and dynamics (the ego speed for perception), the
        # vehicle the ECU status, the ECU requests and dynamics
        status = ["BRAKE_ECU_STATUS", "VEHICLE_DYNAMICS"] + (
            ["BRAKE_ECU_STATUS_AUTH", "BRAKE_ECU_STATUS_SYNC", "VEHICLE_DYNAMICS_AUTH",
             "VEHICLE_DYNAMICS_SYNC"] if self.secoc is not None else [])
        self.gw_bus = bus.adopt(TapBus(bus.open(status), "gateway", clock=clock,
                                       db=db, faults=bus_faults, seed=self.bench.sensor.seed + 17))
        self.veh_bus = bus.adopt(TapBus(bus.open(["BRAKE_ECU_STATUS"]), "vehicle", clock=clock))
        self.taps = {"gateway": self.gw_bus, "vehicle": self.veh_bus}
        ss = opts.faults.by_name("second-sender")
        if ss is not None:
            rogue_bus = bus.adopt(TapBus(bus.open([]), "second-sender", clock=clock))
            self.taps["second-sender"] = rogue_bus
            self.rogue_sender = RogueSender(rogue_bus, db, ss.at_s)
        attack = opts.faults.attack
        if attack is not None:
            if not hasattr(bus, "open_sender"):
                raise UserError(f"--fault {attack.spec}: the attack faults run on the virtual bus "
                                f"only (the report must tell the attacker's frames from the "
                                f"gateway's)")
            att_bus = bus.adopt(TapBus(bus.open_sender("attacker"), "attacker", clock=clock))
            self.recorder.exclude_channel = f"{bus.channel}/attacker"
            self.taps["attacker"] = att_bus
            self.attacker = Attacker(att_bus, db, attack, seed=self.bench.sensor.seed + 29)
        if bus.in_process_ecu:
            from firmware_sim import BrakeEcu
            from firmware_sim.node import EcuNode

            ecu_bus = bus.adopt(TapBus(bus.open(["VCAS_BRAKE_REQUEST", "VEHICLE_DYNAMICS"]),
                                       "ecu", clock=clock))
            self.taps["ecu"] = ecu_bus
            rx = tx = None
            if self.secoc is not None:
                from firmware_sim.secoc_tx import ecu_secoc

                rx, tx = ecu_secoc(db, self.secoc.key_file, self.secoc.freshness["ecu"])
                self._fvms.append(rx.receiver.fvm)
                self.ecu_secoc = rx
            self.ecu_node = EcuNode(ecu_bus, BrakeEcu(db), clock=clock, rx_filter=rx,
                                    tx_filter=tx)

    def _build_gateway(self) -> None:
        """The real gateway code: policy, PWM (simulated pin), CAN requester, supervisor."""
        from actuation.can_requester import BrakeRequester
        from actuation.policy import BrakePolicy
        from actuation.pwm import SimulatedPwm
        from actuation.supervisor import Supervisor

        app, clock = self.app, self.clock
        sup_cfg = app.supervisor
        if "frame_rate_hz" not in app.raw("supervisor"):
            sup_cfg = replace(sup_cfg, frame_rate_hz=self.bench.sensor.fps_hz)
        can_cfg = app.can
        if self.secoc is not None:
            can_cfg = replace(can_cfg, secoc=True, secoc_key_file=str(self.secoc.key_file),
                              secoc_freshness_file=str(self.secoc.freshness["gateway"]))
        self.requester = BrakeRequester(self.gw_bus, can_cfg, db=self.db, clock=clock,
                                        scheduling="manual")
        if self.secoc is not None:
            self._fvms.append(self.requester._request.secoc.tx.fvm)  # noqa: SLF001
        self.pwm = SimulatedPwm(clock)
        self.supervisor = Supervisor(BrakePolicy(app.policy), self.pwm, self.requester, sup_cfg,
                                     clock)

    def _build_perception(self) -> None:
        """The real perception back end, the calibrated rig, the world and the vehicle node."""
        from vcas.backend import PerceptionBackend

        app, s = self.app, self.bench.sensor
        cam0 = app.calibration.cameras[0]
        self.rig = app.calibration.scaled(s.tile_width_px, s.tile_height_px) \
            if (cam0.width_px, cam0.height_px) != (s.tile_width_px, s.tile_height_px) \
            else app.calibration
        self.backend = PerceptionBackend.from_config(app, s.fps_hz, scorer=self.opts.scorer)
        if (cam0.width_px, cam0.height_px) != (s.tile_width_px, s.tile_height_px):
            # the sensor's tiles (--bench sensor.tile_width_px) are what perception sees: boxes
            # without a frame (objects) are read against the rig at that size, not [cameras]'
            b = self.backend
            self.backend = PerceptionBackend(self.rig, s.fps_hz, b.scorer, tracker=app.tracker,
                                             motion=app.motion, brakelight=app.brakelight,
                                             risk=app.risk, classes=app.detector)
        # the ego speed as a car gives it: VEHICLE_DYNAMICS on the bus, read by the gateway
        self.backend.ego_speed_source = self.supervisor.ego_speed_mps
        self.world = World(self.opts.scenario)
        self.end = _End(self.opts.scenario, self.bench, self.world)
        veh_secoc = None
        if self.secoc is not None:
            from dbc.freshness import FreshnessManager
            from dbc.secoc import load_key_file
            from dbc.secoc_link import SecOCTransmitter

            fvm = FreshnessManager(self.secoc.freshness["vehicle"])
            self._fvms.append(fvm)
            veh_secoc = SecOCTransmitter(self.db, load_key_file(self.secoc.key_file), fvm,
                                         ["VEHICLE_DYNAMICS"])
        self.vehicle = VehicleNode(self.veh_bus, self.db, hold_s=self.bench.vehicle_hold_s,
                                   secoc=veh_secoc)
        bench = self.bench
        module = PwmBrakeModule(bench.pwm_brake_params()) if bench.pwm_brake != "none" else None
        self.brakes = BrakeChannels(bench.pwm_brake, module, bench.tyre_limit_mps2)
        ev, rec = self.events, self.recorder
        rec.on_request = lambda t, sig: ev.on_request(t, sig, self.world)
        rec.on_status = ev.on_status
        rec.on_heartbeat = ev.on_heartbeat

    def start(self) -> None:
        self.bus.start(self.recorder)
        if self.pacer is not None:
            self.pacer.restart()
        self.loop_wall0 = time.perf_counter()
        self.loop_cpu0 = time.process_time()

    # -- phase 1: the closed loop -----------------------------------------------------------
    def closed_loop(self) -> int:
        """Every due instant, and the world between them; returns the last tick of the run."""
        sched, world, end, read = self.sched, self.world, self.end, self.bus_read
        applied = self.brakes.applied
        dt = self.bench.step_s
        k = 0
        nxt = sched.next_due()
        while True:
            if not end.running(k):
                k -= 1  # the world has already stepped past it, as it always did
                break
            if nxt == k:
                sched.run_instant(k)
                nxt = sched.next_due()
            if end.decided(k * dt):
                break
            # the ego brakes with both channels: max(CAN, PWM module), capped by the tyres
            world.step(dt, applied(k * dt, read.decel_mps2, dt))
            k += 1
        self.clock.now = self.t_end = k * dt
        self.loop_wall_s = time.perf_counter() - (self.pacer.start if self.pacer is not None
                                                  else self.loop_wall0)
        self.loop_cpu_s = time.process_time() - self.loop_cpu0
        return k

    # -- phase 2: the gateway shuts down, the others finish their cycle ----------------------
    def tail(self, k_end: int) -> None:
        """The outcome is measured at t_end (the world stands still from here). The gateway
        shuts down (its final NONE request); every other node keeps its cycle until the
        recording stops: one more ECU status cycle (tail_s), and with a delay fault until the
        frames the gateway's transmit path still holds are on the bus (and at the ECU), plus
        tail_s. So no stream of the trace ends early."""
        sched, t_end, dt = self.sched, self.t_end, self.bench.step_s
        sched.rebase(k_end, t_end)
        for node in (self.faults, self.camera, self.perception, self.gateway, self.rogue,
                     self.attack):
            if node is not None:
                sched.stop(node)
        if self.pacer is not None:
            self.pacer.may_slip = False  # paced like the loop: no burst of delayed frames
        self.supervisor.shutdown("end of run")
        release_end = self.gw_bus.release_end_s if self.delayed else None
        tail_end = max(t_end, release_end if release_end is not None else t_end) + self.bench.tail_s
        n_tail = max(1, int(round((tail_end - t_end) / dt)))
        sched.every(self.bus_read, 1, 0, start=k_end + 1)  # every tick of the tail
        for kk in range(k_end + 1, k_end + n_tail + 1):
            sched.run_instant(kk)
        self.t_rec = t_end + n_tail * dt  # the recording stops here
        # stop the ECU process, then record what it sent up to its last frame, and take its
        # own count of frames sent from its summary line
        self.ecu_tx = self.bus.stop(self.recorder, self.t_rec)
        self.recorder.drain(self.t_rec)
        self.recorder.close()
        # the plot ends with what the last frames said (the final NONE, the ECU's answer)
        self.timeline.sample_final(*self.sampler.args(self.t_rec))

    # -- phase 3: the report ------------------------------------------------------------------
    def report(self, wall0: float) -> dict:
        opts, db = self.opts, self.db
        sent = {name: dict(tap.sent) for name, tap in self.taps.items()}
        if not self.bus.in_process_ecu:
            status_id = db.get_message_by_name("BRAKE_ECU_STATUS").frame_id
            sent["ecu (vcas ecu process)"] = {status_id: self.ecu_tx} \
                if self.ecu_tx is not None else {}
        ecu_node = self.ecu_node
        report = build_report(
            scenario=opts.scenario, opts=opts, world=self.world, events=self.events,
            timeline=self.timeline, recorder=self.recorder, taps=self.taps,
            requester=self.requester, supervisor=self.supervisor, pwm=self.pwm,
            ecu=ecu_node.ecu if ecu_node is not None else None, ecu_node=ecu_node,
            db=db, t_end_s=self.t_end, frames_processed=self.perception.frames,
            wall_s=time.perf_counter() - wall0, loop_wall_s=self.loop_wall_s,
            loop_cpu_s=self.loop_cpu_s, channel=self.bus.channel, sent=sent,
            camera=self.camera, decided=self.end.is_decided())
        armed = self.gw_bus.armed()
        if self.attacker is not None:
            armed[self.attacker.fault.name] = self.attacker.start_s
            report["attack"] = self.attacker.stats()
            # what the attack did to the car: braked it where nothing should (a false brake), or
            # left it to collide where AEB must intervene (a lost AEB intervention)
            scn = opts.scenario
            report["attack"]["false_brake"] = (not scn.expect_brake
                                               and report["max_actual_decel_mps2"] > 0.5)
            report["attack"]["aeb_lost"] = bool(scn.expect_brake and report["collision"])
        if self.secoc is not None or self.attacker is not None:
            report["secoc"] = self.secoc_report()
        report["brake_channels"] = self.brakes.report(
            gateway_first_brake_t_s=next((t for t, d in self.pwm.trace if d > 0.0), None))
        report["state_changes"] = self.events.changes_named(db)
        # the gateway's round-trip monitor (actuation.link_monitor): request -> its echo
        lm = self.requester.link_monitor
        report["link_round_trip"] = {**lm.stats, "max_round_trip_s": round(
            lm.stats["max_round_trip_s"], 4), "threshold_s": lm.max_s, "late_at_end": lm.late}
        # a timed fault the run never reached, or @brake without a brake request
        report["faults_not_fired"] = opts.faults.not_fired(self.t_end, armed)
        report["realtime_slip_s"] = round(self.pacer.slipped_s, 4) if self.realtime else None
        report["detector"] = self.camera.detector_name
        if self.perception.quality is not None:  # a detector read pixels (hil.detection_quality)
            report["detection_quality"] = self.perception.quality.report()
        return report

    def secoc_report(self) -> dict:
        """SecOC's verdicts: the ECU's per kind (forged, replayed, ...), the gateway's on the
        ECU status and the vehicle dynamics (``gateway_rx``); ``enabled: false`` when the run
        had no SecOC."""
        if self.secoc is None:
            return {"enabled": False}
        ecu = self.ecu_secoc.counts
        return {"enabled": True, "key_file": str(self.secoc.key_file),
                "ecu": ecu, "ecu_rejected": sum(ecu[k] for k in KINDS),
                "gateway_rx": self.requester.stats.get("rx_secoc")}

    def close(self) -> None:
        """Fail safe and flush, whatever happened: the gateway's final NONE, the trace closed,
        the ECU process stopped, every bus shut down. A second Ctrl-C cannot cut this short."""
        if self.closed:
            return
        self.closed = True
        main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            if self.supervisor is not None and not self.supervisor.is_shut_down:
                try:  # PWM 0 and a final NONE, even after an interrupt inside a tick
                    self.supervisor.shutdown("aborted")
                except Exception:  # noqa: BLE001 - the trace and the buses still get closed
                    log.warning("gateway shutdown failed", exc_info=True)
            if self.recorder is not None and not self.recorder.closed:
                try:
                    self.recorder.drain(self.clock.now)  # what is on the bus goes in the trace
                except Exception:  # noqa: BLE001 - closing the trace matters more
                    log.debug("final drain failed", exc_info=True)
                self.recorder.close()
            if self.bus is not None:
                self.bus.close()
            for fvm in self._fvms:  # the freshness stores' last reservations on disk
                try:
                    fvm.close()
                except Exception:  # noqa: BLE001 - one store must not keep the others open
                    log.warning("closing a SecOC freshness store failed", exc_info=True)
        finally:
            if main:
                signal.signal(signal.SIGINT, old)


def check_out_dir(path: Path, option: str = "--out") -> None:
    """Refuse (:class:`vcas.errors.UserError`, one line) an output directory that cannot be one:
    the path, or a folder above it, is an existing file. Makes nothing."""
    path = Path(path)
    for p in (path, *path.parents):
        if p.exists():
            if not p.is_dir():
                what = "is a file" if p == path else f"cannot be made: {p} is a file"
                raise UserError(f"{option} {path}: {what}, not a directory")
            return


def make_out_dir(path: Path, option: str = "--out") -> None:
    """``mkdir -p`` with the user's mistakes as one-line :class:`vcas.errors.UserError`: a file
    in the way, no permission, a read-only file system (a folder that exists but takes no file
    is refused here too, before anything runs, not as a traceback from the trace writer)."""
    import tempfile

    check_out_dir(path, option)
    try:
        Path(path).mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise UserError(f"{option} {path}: {exc.strerror or exc}") from None


def _json_default(o):
    if isinstance(o, (np.floating, np.integer)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    if dataclasses.is_dataclass(o):
        return dataclasses.asdict(o)
    raise TypeError(type(o).__name__)


def _outcome_decided(scn: Scenario, world: World) -> bool:
    """An AEB test is over once the ego stopped, or (CCRm) it was braked to no more than the
    speed of a target that will not slow down any more: from then on the gap only grows."""
    ego, tgt = world.ego, world.target
    if ego.speed_mps <= 1e-3:
        return True
    target_done = scn.target_accel_mps2 >= 0 or (
        world.t_s > scn.target_accel_at_s and tgt.accel_mps2 == 0.0)
    braked = ego.speed_mps < scn.ego_speed_mps - 0.1
    return target_done and braked and ego.speed_mps <= tgt.speed_mps
