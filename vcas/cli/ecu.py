"""``vcas ecu``: run the simulated brake ECU as a node on a CAN bus until stopped.

    vcas ecu -i socketcan -c vcan0 [-b BITRATE] [--config FILE] [--duration-s S] [--verbose]
             [--secoc-key ecu.key --freshness-file FILE]

``--config`` reads the bus from the ``[can]`` section of the gateway's TOML file (interface,
channel, bitrate_bps), so bench and gateway share one file; ``-i/-c/-b`` win over it.

Opens the bus the python-can way (``vcas.cli.busargs``), attaches :class:`firmware_sim.EcuNode`
and runs its 10 ms loop in the main thread. SIGTERM and SIGINT stop it cleanly: the loop ends,
one summary line is printed and the bus is shut down, exit status 0. A bus that cannot be
opened is one error line and a non-zero exit (``BusOpenError`` through the CLI main); a bus that
disappears while running is one error line and exit status 1.

``--secoc-key`` (an ``ecu.key`` of ``vcas keys new``) puts SecOC in front of the core and behind
it (:func:`firmware_sim.secoc_tx.ecu_secoc`): only authenticated requests and dynamics reach the
core, every status frame is followed by its authenticator. ``--freshness-file`` is the ECU's
freshness store and is required with it (a floor kept only in memory would accept a recorded
frame again after a restart). A bad key or store is one error line, exit status 2.
"""
from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import threading
import time

from vcas.cli.busargs import add_bus_arguments, open_bus_from_args
from vcas.errors import UserError

__all__ = ["add_subparser", "handler"]

PROG = "vcas ecu"


def add_subparser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "ecu",
        help="run the simulated brake ECU on a CAN bus",
        description="Simulated brake ECU: answers VCAS_BRAKE_REQUEST with BRAKE_ECU_STATUS every "
                    "10 ms (E2E protected), honouring requests only while armed by "
                    "VEHICLE_DYNAMICS. Stops on SIGTERM/SIGINT.",
    )
    add_bus_arguments(p)
    p.add_argument("--config", metavar="FILE", default=None,
                   help="vcas TOML config: the bus comes from its [can] section "
                        "(interface, channel, bitrate_bps) unless -i/-c/-b are given")
    p.add_argument("--duration-s", type=float, default=None, metavar="S",
                   help="stop after S seconds (default: run until SIGTERM/SIGINT)")
    p.add_argument("-v", "--verbose", action="store_true",
                   help="print every ECU state change")
    p.add_argument("--secoc-key", metavar="FILE", default=None,
                   help="SecOC: the ECU's key file (ecu.key of 'vcas keys new', mode 0600); only "
                        "authenticated VCAS_BRAKE_REQUEST / VEHICLE_DYNAMICS frames are used, "
                        "BRAKE_ECU_STATUS is sent with its authenticator")
    p.add_argument("--freshness-file", metavar="FILE", default=None,
                   help="SecOC: the ECU's freshness store (JSON, written ahead; required with "
                        "--secoc-key so no frame is accepted twice across restarts)")
    p.set_defaults(func=handler)
    return p


class _BelowWarning(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return record.levelno < logging.WARNING


def _attach_logging(verbose: bool):
    """Route the ECU's log lines to the terminal; returns an undo function."""
    logger = logging.getLogger("firmware_sim")
    saved = (logger.level, logger.propagate)
    fmt = logging.Formatter(f"{PROG}: %(message)s")
    err = logging.StreamHandler(sys.stderr)
    err.setLevel(logging.WARNING)
    err.setFormatter(fmt)
    handlers: list[logging.Handler] = [err]
    if verbose:
        out = logging.StreamHandler(sys.stdout)
        out.setLevel(logging.INFO)
        out.addFilter(_BelowWarning())
        out.setFormatter(fmt)
        handlers.append(out)
    logger.setLevel(logging.INFO if verbose else logging.WARNING)
    logger.propagate = False  # one line per event on the terminal, not a second copy via root
    for h in handlers:
        logger.addHandler(h)

    def undo() -> None:
        for h in handlers:
            logger.removeHandler(h)
        logger.setLevel(saved[0])
        logger.propagate = saved[1]

    return undo


class _SignalSafeStop:
    """The stop flag for the main-thread loop, set from a signal handler.

    Not a threading.Event: Event.set() takes the lock that Event.wait() holds around its wait, and
    a handler running in the main thread inside wait() then deadlocks (seen on vcan0: the ECU
    ignored SIGTERM). A plain flag plus a short sleep has no lock to take."""

    def __init__(self) -> None:
        self._flag = False

    def set(self) -> None:
        self._flag = True

    def is_set(self) -> bool:
        return self._flag

    def wait(self, timeout_s: float) -> bool:
        if not self._flag and timeout_s > 0:
            time.sleep(min(timeout_s, 0.05))
        return self._flag


def handler(args: argparse.Namespace) -> int:
    duration = args.duration_s
    if duration is not None and not (math.isfinite(duration) and duration > 0):
        raise UserError(f"--duration-s must be a positive number of seconds, got {duration}")

    from firmware_sim import BrakeEcu
    from firmware_sim.node import EcuNode

    from dbc import ContractError

    try:
        ecu = BrakeEcu()  # the DBC contract is checked before the bus is touched
    except ContractError as exc:
        raise UserError(str(exc)) from None
    rx_filter = tx_filter = None
    if args.freshness_file is not None and args.secoc_key is None:
        raise UserError("--freshness-file needs --secoc-key (SecOC is off without a key)")
    if args.secoc_key is not None:
        if args.freshness_file is None:
            raise UserError("--secoc-key needs --freshness-file: the ECU's freshness floor must "
                            "survive a restart, or a recorded frame is accepted again after it")
        from dbc.freshness import FreshnessError
        from dbc.secoc import KeyFileError
        from firmware_sim.secoc_tx import ecu_secoc

        try:
            rx_filter, tx_filter = ecu_secoc(ecu.db, args.secoc_key, args.freshness_file)
        except (KeyFileError, FreshnessError) as exc:
            raise UserError(str(exc).splitlines()[0]) from None
    can_config = None
    if args.config is not None:
        from vcas.config import load_app_config

        can_config = load_app_config(args.config).can  # one line on a bad file or key
    bus = open_bus_from_args(args, can_config)
    stop = _SignalSafeStop()
    previous: dict[int, object] = {}
    undo_logging = _attach_logging(bool(args.verbose))
    try:
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGTERM, signal.SIGINT):
                previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
        node = EcuNode(bus, ecu, rx_filter=rx_filter, tx_filter=tx_filter)
        req = ecu.db.get_message_by_name("VCAS_BRAKE_REQUEST")
        dyn = ecu.db.get_message_by_name("VEHICLE_DYNAMICS")
        status = ecu.db.get_message_by_name("BRAKE_ECU_STATUS")
        print(f"{PROG}: brake ECU on {getattr(bus, 'channel_info', bus)}: listening for "
              f"{req.name} 0x{req.frame_id:03X} and {dyn.name} 0x{dyn.frame_id:03X}, sending "
              f"{status.name} 0x{status.frame_id:03X} every {status.cycle_time} ms"
              + (f" for {duration:g} s" if duration else " until SIGTERM/SIGINT"), flush=True)
        if rx_filter is not None:
            ring = rx_filter.receiver.keys
            print(f"{PROG}: SecOC on: key id {ring.current.key_id} from {args.secoc_key}, "
                  f"freshness store {args.freshness_file}; unauthenticated frames are dropped "
                  f"and counted", flush=True)
        t0 = time.monotonic()
        node.run(stop, duration_s=duration)
        c = ecu.counters
        # with SecOC the node also sends authenticator and sync frames: count the status frames
        status_sent = (tx_filter.tx.frames_authenticated if tx_filter is not None
                       else node.stats['tx_frames'])
        rejects = {k: v for k, v in c.items()
                   if v and k not in ("ACCEPTED", "IGNORED", "RX_OVERFLOW", "MALFORMED")}
        print(f"{PROG}: stopped after {time.monotonic() - t0:.1f} s in state {ecu.state}: "
              f"{status_sent} status frames sent, {c['ACCEPTED']} requests honoured, "
              f"rejected {rejects or 'none'}", flush=True)
        if rx_filter is not None:
            sc = rx_filter.counts
            bad = {k: v for k, v in sc.items() if v and k not in ("accepted", "synced")}
            print(f"{PROG}: SecOC: {sc['accepted']} frames authenticated, {sc['synced']} syncs, "
                  f"rejected {bad or 'none'}", flush=True)
        if node.bus_lost is not None:
            print(f"{PROG}: error: CAN bus lost ({node.bus_lost})", file=sys.stderr, flush=True)
            return 1
        return 0
    finally:
        for sig, old in previous.items():
            signal.signal(sig, old)
        undo_logging()
        bus.shutdown()
        if rx_filter is not None:
            rx_filter.receiver.fvm.close()  # the store's last reservation on disk
