"""The receive side of :class:`actuation.can_requester.BrakeRequester`: the brake ECU's status,
the ego speed, foreign request frames.

:class:`_EcuMonitor`, a mixin of ``BrakeRequester``, owns

* ``BRAKE_ECU_STATUS`` through :class:`dbc.e2e.E2EReceiver` (tolerances from ``[can]``):
  feedback values only from frames the receiver declares usable, and the *lost* flag when no
  usable frame arrived for more than ``ecu_timeout_s`` (counted from ``start()`` before the
  first one), applied by :meth:`_EcuMonitor.poll` with the requester's own clock;
* ``VEHICLE_DYNAMICS`` (optional), E2E-checked the same way: :meth:`_EcuMonitor.ego_speed_mps`;
* request-id frames another node sent (:attr:`_EcuMonitor.foreign_requests`);
* with ``[can] secoc``: only frames whose authenticator verified reach the E2E receivers;
* the listener entry points ``on_message_received`` / ``on_error`` (python-can Notifier).

Its state is set up by ``_init_ecu_monitor`` (called from ``BrakeRequester.__init__``); it also
uses the requester's ``db``, ``config``, ``scheduling``, ``_request``, ``_counts``, ``_now``,
``_started_s`` and ``_log_error_once``.

Split out of :mod:`actuation.can_requester`.
"""
from __future__ import annotations

import logging
import math
import threading
import time

import can

from actuation.can_messages import DYNAMICS, ECU_STATES, REQUEST, STATUS, EcuFeedback, decode_status
from dbc.e2e import E2EReceiver, data_id_list

# one logger for the whole CAN path, named as before the split (log filters rely on it)
log = logging.getLogger("actuation.can_requester")

_DECODED_MAX = 64  # payloads remembered per message (a steady ECU repeats 16: one per COUNTER)


def _decoded(cache: dict, data: bytes, decode):
    """``decode()`` of payload ``data``, remembered: decoding depends on the bytes alone, and a
    steady sender repeats the same 16 payloads (one per E2E counter). The E2E check still runs
    on every frame; only what cantools makes of an accepted payload is reused. The result is
    shared: read it, do not change it. A payload that does not decode raises every time."""
    value = cache.get(data)
    if value is None:
        value = decode()
        if len(cache) >= _DECODED_MAX:
            cache.clear()
        cache[data] = value
    return value


class _EcuMonitor:
    """Mixin of :class:`actuation.can_requester.BrakeRequester`: the receive side. See the
    module docstring."""

    def _init_ecu_monitor(self, db, config, st, req) -> None:
        """Receive-side state for status message ``st`` and request message ``req``."""
        self._secoc_rx_lock = threading.Lock()
        self._status_msg = st
        self._status_id = (st.frame_id, st.is_extended_frame)
        self._request_id = (req.frame_id, req.is_extended_frame)
        self._foreign: dict | None = None  # request-id frames this node did not send
        self._rx_lock = threading.Lock()
        self._receiver = E2EReceiver(st, config.e2e_config())
        # VEHICLE_DYNAMICS (optional: a DBC without it, or without its E2E ids, gives no ego
        # speed): E2E-checked like the status, with the same timeout; its EGO_SPEED goes to
        # perception (ego_speed_mps), nothing here acts on it. With [can] secoc only frames whose
        # authenticator verified reach it (GatewaySecOC.rx verifies VEHICLE_DYNAMICS too): an
        # unauthenticated speed must not shape a brake decision
        self._dyn_msg = self._dyn_id = self._dyn_receiver = None
        try:
            dyn = db.get_message_by_name(DYNAMICS)
            if data_id_list(dyn) is not None:
                self._dyn_msg, self._dyn_id = dyn, (dyn.frame_id, dyn.is_extended_frame)
                self._dyn_receiver = E2EReceiver(dyn, config.e2e_config())
        except (KeyError, ValueError):
            pass
        self._ego: tuple[float, float] | None = None  # (speed m/s, arrival) of the last usable frame
        self._fb = EcuFeedback()
        self._last_usable_s: float | None = None
        # payload -> decoded signals (status) / EGO_SPEED in km/h (dynamics), see _decoded
        self._status_decoded: dict[bytes, dict] = {}
        self._dyn_decoded: dict[bytes, float] = {}

    # -- receive side ----------------------------------------------------------------------
    def on_message_received(self, msg: can.Message) -> None:
        """Listener entry point (Notifier thread, or a caller feeding frames by hand)."""
        self._receive(msg, self._now(None))

    def on_error(self, exc: Exception) -> None:
        """Notifier: the bus failed while receiving. Count, log once, and slow the retry loop;
        the ECU timeout turns a dead bus into ``lost``."""
        self._counts["rx_errors"] += 1
        self._log_error_once("CAN receive failed", exc)
        if self.scheduling == "periodic":
            time.sleep(0.01)

    def _receive(self, msg: can.Message, now: float) -> None:
        if not msg.is_error_frame and (msg.arbitration_id, msg.is_extended_id) == self._request_id:
            self._on_foreign_request(msg, now)
        secoc = self._request.secoc
        if secoc is not None and not msg.is_error_frame:
            # [can] secoc: only authenticated status and dynamics frames reach the E2E receivers
            with self._secoc_rx_lock:
                msgs = secoc.rx.receive(now, [msg])
            for m in msgs:
                self._receive_verified(m, now)
            return
        self._receive_verified(msg, now)

    def _receive_verified(self, msg: can.Message, now: float) -> None:
        if not msg.is_error_frame and self._dyn_id is not None \
                and (msg.arbitration_id, msg.is_extended_id) == self._dyn_id:
            self._on_dynamics(bytes(msg.data) if not msg.is_remote_frame else b"", now)
            return
        if msg.is_error_frame or (msg.arbitration_id, msg.is_extended_id) != self._status_id:
            self._counts["other_rx"] += 1
            return
        data = bytes(msg.data) if not msg.is_remote_frame else b""
        with self._rx_lock:
            self._counts["status_rx"] += 1
            status = self._receiver.receive(data, now)
            if not self._receiver.usable:
                self._fb = self._snapshot(status.name, now)
                return
            try:
                d = _decoded(self._status_decoded, data, lambda: decode_status(self.db, data))
            except Exception:  # noqa: BLE001 - a CRC-valid frame cantools cannot decode
                self._fb = self._snapshot(status.name, now)
                return
            state = d["ECU_STATE"] if d["ECU_STATE"] in ECU_STATES else "UNKNOWN"
            reject = d["REJECT_REASON"] if isinstance(d["REJECT_REASON"], str) else f"RAW_{d['REJECT_REASON']}"
            self._counts["status_usable"] += 1
            self._last_usable_s = now
            self._fb = EcuFeedback(
                state=state,
                actual_decel_mps2=float(d["ACTUAL_DECEL"]),
                commanded_decel_mps2=float(d["COMMANDED_DECEL"]),
                brake_pressure_bar=float(d["BRAKE_PRESSURE"]),
                request_accepted=d["REQUEST_ACCEPTED"] in ("ACCEPTED", 1),
                reject_reason=reject,
                e2e_status=status.name,
                lost=False,
                timestamp_s=now,
                e2e_state=self._receiver.state.name,
                dtc=str(d.get("DTC", "NONE")),
                foreign_sender=d.get("FOREIGN_SENDER") in ("SEEN", 1),
            )
            echo_valid = d.get("REQUEST_ECHO_VALID") in ("VALID", 1)
            self.link_monitor.echo(int(d["REQUEST_COUNTER_ECHO"]) if echo_valid else None, now)

    def _on_dynamics(self, data: bytes, now: float) -> None:
        """VEHICLE_DYNAMICS: the ego speed of a frame the E2E receiver finds usable, else none."""
        with self._rx_lock:
            self._counts["dynamics_rx"] += 1
            self._dyn_receiver.receive(data, now)
            if not self._dyn_receiver.usable:
                self._ego = None
                return
            try:
                v_kmh = _decoded(self._dyn_decoded, data, lambda: float(
                    self._dyn_msg.decode(data, decode_choices=False)["EGO_SPEED"]))
            except Exception:  # noqa: BLE001 - a CRC-valid frame cantools cannot decode
                self._ego = None
                return
            self._ego = (v_kmh / 3.6, now) if math.isfinite(v_kmh) and v_kmh >= 0 else None

    def ego_speed_mps(self, now_s: float | None = None) -> float | None:
        """The ego's speed (m/s) from the last usable VEHICLE_DYNAMICS, None when there is none
        or it is older than ``ecu_timeout_s`` (requester clock; perception then works without
        it). Read only: nothing in the gateway acts on it."""
        now = self._now(now_s)
        with self._rx_lock:
            ego = self._ego
            if ego is None or not 0.0 <= now - ego[1] <= self.config.ecu_timeout_s:
                return None
            return ego[0]

    def _on_foreign_request(self, msg: can.Message, now: float) -> None:
        """A VCAS_BRAKE_REQUEST frame on the bus: a bus does not hand a node its own frames, so
        another node sent it. Recorded at once: how many, since when, the latest counter/mode."""
        data = bytes(msg.data)
        mode = counter = None
        if len(data) == self._request.message.length:
            try:
                d = self._request.message.decode(data, decode_choices=True)
                mode, counter = str(d["REQUEST_MODE"]), int(d["COUNTER"])
            except Exception:  # noqa: BLE001 - undecodable: still a foreign frame
                pass
        with self._rx_lock:
            rep = self._foreign
            if rep is None:
                rep = self._foreign = {"frames": 0, "first_s": now, "last_s": now,
                                       "counter": None, "mode": None}
                log.warning("foreign node on %s: a frame V-CAS did not send (counter %s, mode %s)",
                            REQUEST, counter, mode)
            rep["frames"] += 1
            rep["last_s"] = now
            rep["counter"], rep["mode"] = counter, mode

    @property
    def foreign_requests(self) -> dict | None:
        """Request-id frames another node sent (``frames``, ``first_s``, ``last_s`` on the
        requester clock, latest ``counter`` and ``mode``), None while there were none."""
        with self._rx_lock:
            return dict(self._foreign) if self._foreign is not None else None

    def _snapshot(self, e2e_status: str, now: float) -> EcuFeedback:
        """Previous values, new E2E status and loss flag. Caller holds ``self._rx_lock``."""
        fb = self._fb
        return EcuFeedback(fb.state, fb.actual_decel_mps2, fb.commanded_decel_mps2,
                           fb.brake_pressure_bar, fb.request_accepted, fb.reject_reason,
                           e2e_status, self._is_lost(now), fb.timestamp_s,
                           self._receiver.state.name, fb.dtc, fb.foreign_sender)

    def _is_lost(self, now: float) -> bool:
        ref = self._last_usable_s if self._last_usable_s is not None else self._started_s
        if ref is None:
            return False  # not started: nothing is expected yet
        return now - ref > self.config.ecu_timeout_s

    def poll(self, now_s: float | None = None) -> EcuFeedback:
        """The ECU feedback with the timeout applied at ``now_s`` (default: the requester's clock,
        in manual mode the latest tick time)."""
        now = self._now(now_s)
        with self._rx_lock:
            status = self._receiver.poll(now)
            name = status.name if status is not None else self._fb.e2e_status
            lost = self._is_lost(now)
            if lost != self._fb.lost or name != self._fb.e2e_status:
                if lost and not self._fb.lost:
                    log.info("brake ECU lost: no usable %s for %.3f s", STATUS, self.config.ecu_timeout_s)
                self._fb = self._snapshot(name, now)
            return self._fb

    @property
    def feedback(self) -> EcuFeedback:
        """Same as :meth:`poll` with the requester's clock."""
        return self.poll()
