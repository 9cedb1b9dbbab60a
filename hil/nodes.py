"""The bench's nodes and the one table of their rates.

Where this sits: between :mod:`hil.runner` (which builds one of each and hands them to the
:class:`hil.clock.Scheduler`) and the real code each node drives (perception, the gateway's
supervisor, the brake ECU, the vehicle's CAN node, the recorder). Each node does one thing when
it fires and says whether it touched the bus.

:data:`RATES` is the one place the bench's rates and its order within one instant live; the
README's node table is printed from it (``python -m hil.nodes``). A period names the setting it
comes from; ``event`` nodes are woken by another node (a capture wakes perception when its
latency has passed, a held frame wakes the delay line when it is due, any frame on the bus wakes
the readers).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from hil.sensors import LatencyLine, ObjectsSensor, SensorConfig
from vcas.types import Detections

__all__ = ["RATES", "Rate", "node_table", "periods"]


@dataclass(frozen=True, slots=True)
class Rate:
    node: str
    order: int  # within one instant: small first
    period: str  # "bench.<key>" | "sensor.<key>" (a rate in Hz) | "dbc:<MESSAGE>" | "event: ..."
    phase: str  # "" | "bench.<key>"
    reads: str
    sends: str


#: Every node of the bench, in the order they fire within one instant (a node fires at most once
#: per tick). This order decides which frame is first on the bus, and so the bytes of a trace.
RATES: tuple[Rate, ...] = (
    Rate("fault-schedule", 0, "event: at each timed fault (ecu-silent)", "", "--fault",
         "mutes the brake ECU"),
    Rate("camera", 1, "sensor.fps_hz", "",
         "world: ego and target", "a frame (objects: boxes; render, camera: 3 images) into the latency line"),
    Rate("perception", 2, "event: capture + sensor.latency_s", "",
         "delivered frames", "PerceptionBackend.update -> Supervisor.update (risk): PWM duty, "
         "immediate VCAS_BRAKE_REQUEST"),
    Rate("gateway", 3, "bench.supervisor_tick_s", "",
         "BRAKE_ECU_STATUS, VEHICLE_DYNAMICS (ego speed for perception) (in Supervisor.tick)",
         "VCAS_BRAKE_REQUEST, VCAS_HEARTBEAT (10 ms)"),
    Rate("second-sender", 4, "event: 10 ms from the fault's time + 5 ms", "",
         "--fault second-sender", "VCAS_BRAKE_REQUEST (NONE, its own counter)"),
    Rate("attacker", 5, "event: any frame sent in this instant (flood: also bench.step_s)", "",
         "--fault forge-*/replay/flood: every frame", "forged / replayed VCAS_BRAKE_REQUEST, "
         "VEHICLE_DYNAMICS (and forged authenticators with SecOC)"),
    Rate("delay-line", 6, "event: when a held gateway frame is due", "",
         "--fault delay", "the gateway's held frames"),
    Rate("ecu", 7, "bench.ecu_tick_s", "bench.ecu_phase_s",
         "VCAS_BRAKE_REQUEST, VEHICLE_DYNAMICS", "BRAKE_ECU_STATUS"),
    Rate("vehicle", 8, "dbc:VEHICLE_DYNAMICS", "",
         "world: ego speed and acceleration", "VEHICLE_DYNAMICS"),
    Rate("bus-read", 9, "event: any frame sent in this instant (socketcan: also bench.socketcan_poll_s)",
         "", "BRAKE_ECU_STATUS (vehicle: ACTUAL_DECEL), every frame (recorder)",
         "ego deceleration; trace file, E2E check, timeline events"),
    Rate("pwm-brake", 10, "event: any instant a node touched the bus (the gateway's steps)", "",
         "the PWM pin's duty, Supervisor.status.can_degraded (bench.pwm_brake: backup/both)",
         "the PWM brake module's demand (hil.pwm_brake)"),
    Rate("sampler", 11, "bench.sample_period_s", "",
         "world, risk, bus events, both brake channels", "report.png series"),
    Rate("world", 12, "bench.step_s", "",
         "ego deceleration: max(bus-read, pwm-brake), tyre-capped",
         "ego and target motion, contact; the run's end"),
)

ORDER = {r.node: r.order for r in RATES}


def periods(bench, db) -> dict[str, tuple[float | None, float]]:
    """Node -> (period in seconds or None for event nodes, phase in seconds), from :data:`RATES`
    resolved against a :class:`hil.runner.BenchConfig` and the DBC."""
    def value(spec: str) -> float | None:
        if not spec or spec.startswith("event"):
            return None
        if spec.startswith("dbc:"):
            return db.get_message_by_name(spec[4:]).cycle_time / 1000.0
        where, _, key = spec.partition(".")
        if where == "sensor":
            return 1.0 / getattr(bench.sensor, key)
        return float(getattr(bench, key))

    return {r.node: (value(r.period), value(r.phase) or 0.0) for r in RATES}


def node_table(bench=None, db=None) -> str:
    """The README's node table (Markdown), with the default periods."""
    if bench is None:
        from hil.runner import BenchConfig

        bench = BenchConfig()
    if db is None:
        from dbc import load_database

        db = load_database()
    per = periods(bench, db)
    rows = ["| # | node | period | reads | sends |", "|---|---|---|---|---|"]
    for r in RATES:
        p, ph = per[r.node]
        when = r.period if p is None else f"{p * 1000:g} ms (`{r.period}`)"
        if ph:
            when += f", phase {ph * 1000:g} ms (`{r.phase}`)"
        rows.append(f"| {r.order} | {r.node} | {when} | {r.reads} | {r.sends} |")
    return "\n".join(rows)


# -- the nodes ---------------------------------------------------------------------------------
class _Node:
    name = ""

    def __init__(self) -> None:
        self.order = ORDER[self.name]


class FaultSchedule(_Node):
    """Timed faults that act on a node rather than on frames: ``ecu-silent`` mutes the ECU."""

    name = "fault-schedule"

    def __init__(self, sched, bench_bus, ecu_node, silent) -> None:
        super().__init__()
        self.bench_bus, self.ecu_node = bench_bus, ecu_node
        if silent is not None:
            sched.at(self, sched.due_tick(silent.at_s))

    def fire(self, tick, t):
        self.bench_bus.mute_ecu(self.ecu_node)
        return False


class Camera(_Node):
    """Capture -> (latency) -> delivered frame, with the faults that act on cameras."""

    name = "camera"

    def __init__(self, kind: str, rig, cfg: SensorConfig, faults, ingest_cfg, sched=None,
                 world=None, camera_cfg=None, detector_cfg=None) -> None:
        from vcas.ingest import FreezeDetector

        super().__init__()
        self.kind = kind
        self.cfg = cfg
        self.faults = faults
        self.sched, self.world = sched, world
        self.perception = None
        night = bool(world is not None and world.scenario.night)
        self.sensor = ObjectsSensor(cfg, rig, night=night)
        self.line = LatencyLine()
        self.index = 0
        self.n_cams = len(rig.cameras)
        self.period_s = 1.0 / cfg.fps_hz
        self.next_capture_s = 0.0
        self.freeze = [FreezeDetector(self.period_s, ingest_cfg.freeze_periods)
                       for _ in range(self.n_cams)]
        freeze = faults.by_name("camera-freeze")
        self.freeze_at = freeze.at_s if freeze is not None else None
        self._last = None  # last fresh capture (what a frozen camera repeats)
        self.renderer = None
        self.oracle = None
        if kind == "render":
            from hil.oracle import OracleDetector
            from hil.render import RenderConfig, SceneRenderer

            red = bool(world is not None and world.scenario.red_indicators)
            self.renderer = SceneRenderer(rig, RenderConfig(night=night, red_indicators=red))
            self.oracle = OracleDetector(self.sensor)
        self.detector = None
        if kind == "camera":  # photo-real frames read by a real detector (hil.camera)
            from hil.camera import CameraConfig, CameraSensor

            self.renderer = CameraSensor(rig, camera_cfg or CameraConfig(), cfg, night=night)
            self.detector = self.renderer.make_detector(detector_cfg)
        self.ranges: dict[int, float] = {}  # frame index -> target range (detection quality)
        self.detector_name = "oracle" if kind == "render" else \
            self.detector.describe() if self.detector is not None else "objects sensor model"
        if sched is not None:
            sched.at(self, sched.due_tick(0.0))

    def fire(self, tick, t):
        self.capture(t, self.world.ego, self.world.target, self.faults)
        self.next_capture_s += self.period_s
        sched = self.sched
        sched.at(self, sched.due_tick(self.next_capture_s, tick + 1))
        if self.perception is not None:
            sched.at(self.perception, sched.due_tick(t + self.cfg.latency_s, tick))
        return False

    def capture(self, t_s: float, ego, tgt, faults) -> None:
        """Sample the world now; the frame reaches perception after ``latency_s``."""
        self.index += 1
        frozen = self.freeze_at is not None and t_s >= self.freeze_at and self._last is not None
        if frozen:
            truths, images, d = self._last
            # the same boxes, delivered as a new frame (a frozen driver keeps stamping frames)
            dets = Detections(d.xyxy, d.score, d.class_id, d.class_name, d.camera_id, t_s,
                              self.index)
        else:
            truths = self.sensor.truth(ego, tgt)
            if self.renderer is not None:
                images = self.renderer.render(ego, tgt)
                if self.kind == "render":
                    # a live camera's frames are never bit-identical (sensor noise), the
                    # renderer's are wherever the view is still (a side camera's road and
                    # sky): the lowest bit of one corner pixel follows the frame index, so
                    # ingest's FreezeDetector tells a fresh frame from a frozen one as on a
                    # real camera (the camera sensor adds its own noise)
                    for img in images:
                        img[0, 0, 0] = (img[0, 0, 0] & 0xFE) | (self.index & 1)
            else:
                # objects mode has no pixels: a per-camera content tag stands in for the image,
                # new for every fresh frame and repeated by a frozen camera, so ingest's own
                # FreezeDetector decides staleness exactly as it does on real images
                i = self.index
                tag = np.array([[[i & 0xFF, (i >> 8) & 0xFF, (i >> 16) & 0xFF]]], np.uint8)
                images = [tag] * self.n_cams
            # the detector's answer is a property of the image: a repeated image repeats it
            dets = self.sensor.detections(truths, t_s, self.index) if self.detector is None \
                else Detections.empty(t_s, self.index)
            self._last = (truths, images, dets)
        if self.renderer is not None:  # pixels: perception scores the detector by range
            self.ranges[self.index] = math.hypot(max(tgt.x_m - ego.x_m, 0.0), tgt.y_m)
        dropout = faults.detector_dropout(t_s)
        self.line.put(t_s + self.cfg.latency_s, (t_s, self.index, truths, images, dets, dropout))

    def health(self, t_s: float, images) -> tuple[bool, ...]:
        ok = []
        for det, img in zip(self.freeze, images):
            det.on_frame(t_s, img)
            ok.append(not det.stale(t_s))
        return tuple(ok)


class Perception(_Node):
    """Delivered frames -> camera health, (render: stitch + oracle detector), the real
    ``PerceptionBackend`` -> ``Supervisor.update``."""

    name = "perception"

    def __init__(self, camera: Camera, backend, supervisor, tile_size) -> None:
        super().__init__()
        self.camera, self.backend, self.supervisor = camera, backend, supervisor
        self.tile_size = tile_size
        camera.perception = self
        self.last_risk = None
        self.last_info: dict = {}
        self.frames = 0
        # detection quality wherever a detector reads pixels (hil.detection_quality)
        self.quality = None
        if camera.kind in ("render", "camera"):
            from hil.detection_quality import DetectionQuality

            self.quality = DetectionQuality(tile_size[0])

    def fire(self, tick, t):
        cam = self.camera
        busy = False
        for t_c, idx, _truths, images, dets, dropout in cam.line.pop_ready(t):
            ok = cam.health(t_c, images)
            self.supervisor.set_camera_health(ok)
            frame = None
            if cam.kind in ("render", "camera"):
                from vcas.ingest import stitch

                frame = stitch(images, self.tile_size, t_c, idx, ok=ok,
                               capture_timestamps_s=[t_c] * len(images))
                if cam.detector is not None:
                    dets = cam.detector.detect(frame)
                else:
                    cam.oracle.attach(idx, dets)
                    dets = cam.oracle.detect(frame)
                self.quality.add(_truths, dets, cam.ranges.pop(idx, math.inf), t_c)
            elif not all(ok):
                dets = dets[np.array([ok[c] for c in dets.camera_id], dtype=bool)] \
                    if len(dets) else dets
            if dropout:
                dets = Detections.empty(t_c, idx)
            result = self.backend.update(dets, t_c, frame)
            self.last_risk = result.risk
            self.last_info = result.info
            self.supervisor.update(result.risk, t)
            self.frames += 1
            busy = True
        return busy


class Gateway(_Node):
    """The gateway's 100 Hz task: ``Supervisor.tick`` (watchdog, heartbeat, requester cycle)."""

    name = "gateway"

    def __init__(self, supervisor) -> None:
        super().__init__()
        self.supervisor = supervisor

    def fire(self, tick, t):
        self.supervisor.tick(t)
        return True


class SecondSender(_Node):
    """The ``second-sender`` fault's node (:class:`hil.faults.RogueSender`) on its own clock."""

    name = "second-sender"

    def __init__(self, sched, rogue) -> None:
        super().__init__()
        self.sched, self.rogue = sched, rogue
        sched.at(self, sched.due_tick(rogue.next_s))

    def fire(self, tick, t):
        sent = self.rogue.tick(t)
        self.sched.at(self, self.sched.due_tick(self.rogue.next_s, tick + 1))
        return sent


class AttackerNode(_Node):
    """The attack faults' node (:class:`hil.attackers.Attacker`): woken by every instant with a
    frame on the bus, so it answers a genuine frame before the ECU's next cycle; a flood also
    fires on every step from its start."""

    name = "attacker"

    def __init__(self, sched, attacker) -> None:
        super().__init__()
        self.sched, self.attacker = sched, attacker
        sched.on_activity(self)
        if attacker.kind == "flood":
            sched.every(self, 1, 0, start=sched.due_tick(attacker.start_s or 0.0))

    def fire(self, tick, t):
        return self.attacker.fire(t)


class DelayLine(_Node):
    """The ``delay`` fault's held frames: on the bus when their time has come."""

    name = "delay-line"

    def __init__(self, sched, tap) -> None:
        super().__init__()
        self.sched, self.tap = sched, tap
        tap.on_hold = self.wake

    def wake(self, release_s: float) -> None:
        self.sched.at(self, self.sched.due_tick(release_s, self.sched.tick))

    def fire(self, tick, t):
        n = self.tap.pump(t)
        head = self.tap.next_release_s
        if head is not None:
            self.sched.at(self, self.sched.due_tick(head, tick + 1))
        return n > 0


class EcuTask(_Node):
    """The in-process brake ECU's firmware task (``EcuNode.tick``)."""

    name = "ecu"

    def __init__(self, ecu_node) -> None:
        super().__init__()
        self.ecu_node = ecu_node

    def fire(self, tick, t):
        self.ecu_node.tick(t)
        return True


class Vehicle(_Node):
    """The vehicle's CAN node publishing VEHICLE_DYNAMICS from the world."""

    name = "vehicle"

    def __init__(self, vehicle, world, accel_pedal_pct: float) -> None:
        super().__init__()
        self.vehicle, self.world, self.pedal = vehicle, world, accel_pedal_pct

    def fire(self, tick, t):
        ego = self.world.ego
        self.vehicle.publish(t, ego.speed_mps, ego.accel_mps2, accel_pedal_pct=self.pedal)
        return True


class BusRead(_Node):
    """The listeners: the vehicle reads BRAKE_ECU_STATUS (-> the deceleration the world
    applies), the recorder drains every frame into the trace."""

    name = "bus-read"

    def __init__(self, vehicle, recorder) -> None:
        super().__init__()
        self.vehicle, self.recorder = vehicle, recorder
        self.decel_mps2 = 0.0

    def fire(self, tick, t):
        self.decel_mps2 = self.vehicle.poll(t)
        self.recorder.drain(t)
        return False


class PwmBrake(_Node):
    """The brake module on the PWM line (:mod:`hil.pwm_brake`): after every instant in which the
    gateway stepped, it takes the pin's duty and, in ``backup``, whether the supervisor says the
    CAN path is degraded (its decision, read from its status, not made again here)."""

    name = "pwm-brake"

    def __init__(self, module, supervisor, pwm, mode: str) -> None:
        from hil.pwm_brake import is_armed

        super().__init__()
        self.module, self.supervisor, self.pwm, self.mode = module, supervisor, pwm, mode
        self._armed = is_armed

    def fire(self, tick, t):
        self.module.command(t, self.pwm.duty_pct,
                            self._armed(self.mode, self.supervisor.status.can_degraded))
        return False


class Sampler(_Node):
    """The report.png series, every ``sample_period_s``."""

    name = "sampler"

    def __init__(self, timeline, world, perception: Perception, events, bus_read: BusRead,
                 pwm, brakes=None) -> None:
        super().__init__()
        self.timeline, self.world, self.perception = timeline, world, perception
        self.events, self.bus_read, self.pwm = events, bus_read, pwm
        self.brakes = brakes

    def args(self, t):
        p = self.perception
        can = self.bus_read.decel_mps2
        pwm_decel = self.brakes.pwm_at(t) if self.brakes is not None else 0.0
        applied = self.brakes.applied_now(can, pwm_decel) if self.brakes is not None else can
        return (t, self.world, p.last_risk, self.events, can, self.pwm.duty_pct, p.last_info,
                pwm_decel, applied)

    def fire(self, tick, t):
        self.timeline.sample(*self.args(t))
        return False


if __name__ == "__main__":
    print(node_table())
