"""Where the runs of a sweep execute: in this process, in a pool of worker processes, or on Ray.

Where this sits: under :func:`hil.sweep.run_sweep`, which plans the runs, streams their rows into
``results.jsonl`` and writes the summary. An engine is given the jobs (plain data), the order to
start them in and ``on_row(index, row)``, called in this process as each run finishes; it knows
nothing about suites or rows.

``serial`` (``--jobs 1``): one run after the other in this process.

``pool`` (the default): ``jobs`` forked worker processes, each with its own pipe; a worker takes
one job at a time. The workers ignore SIGINT, the parent owns the interrupt: on Ctrl-C it kills
the workers at once (a run in flight is lost, it has no result), starts nothing more and raises
:class:`KeyboardInterrupt` to the caller, who writes the summary of what finished. From the first
Ctrl-C on, a second one ends the process at once (exit 130) instead of waiting for that summary:
every finished row is already in ``results.jsonl``. A worker that dies (killed, a crash in C code)
costs its run an ``error`` row and is replaced.

``ray``: the same jobs as Ray tasks (one CPU each). Without ``address`` a local Ray is started with
``jobs`` CPUs, bound to 127.0.0.1 only (see :func:`_init_ray`), no dashboard, no usage statistics,
and shut down afterwards; with ``address`` the sweep connects to that cluster and nowhere else
(the cluster's nodes need this project installed, importable as ``hil``; each run's files,
``runs/<id>/``, are written on the node that ran it, under the same path, while its row comes
back here). Ctrl-C cancels every task not finished.
"""
from __future__ import annotations

import logging
import multiprocessing
import multiprocessing.connection
import os
import signal
import sys
import threading
from collections import deque
from typing import Callable

from vcas.errors import UserError

__all__ = ["ENGINES", "execute"]

ENGINES = ("pool", "ray")

OnRow = Callable[[int, dict], None]


def execute(work: Callable[[tuple], dict], jobs_list: list[tuple], order: list[int],
            on_row: OnRow, *, engine: str = "pool", jobs: int = 2,
            address: str | None = None) -> None:
    """Run ``work(jobs_list[i])`` for every i in ``order``; ``on_row(i, row)`` as each ends."""
    if engine not in ENGINES:
        raise UserError(f"--engine must be one of {', '.join(ENGINES)}, got '{engine}'")
    if not order:  # everything resumed: no Ray to start, no workers to fork
        return
    if engine == "ray":
        _run_ray(work, jobs_list, order, on_row, jobs=jobs, address=address)
    elif jobs <= 1 or len(order) <= 1:
        with _urgent_second_interrupt():
            for i in order:
                on_row(i, work(jobs_list[i]))
    else:
        _run_pool(work, jobs_list, order, on_row, jobs)


# -- interrupts ----------------------------------------------------------------------------------
class _urgent_second_interrupt:
    """From the first Ctrl-C on (the KeyboardInterrupt leaving this block), a second one kills the
    given worker processes and ends the process at once with exit status 130."""

    def __init__(self, procs: list | None = None) -> None:
        self.procs = procs if procs is not None else []

    def __enter__(self):
        return self

    def __exit__(self, tp, exc, tb):
        if tp is not None and issubclass(tp, KeyboardInterrupt) and \
                threading.current_thread() is threading.main_thread():
            procs = self.procs

            def now(signum, frame):  # noqa: ARG001
                for p in procs:
                    _kill(p)
                sys.stderr.write("\ninterrupted again: stopped without a summary; every finished "
                                 "run is in results.jsonl (--resume goes on from there)\n")
                sys.stderr.flush()
                os._exit(130)

            signal.signal(signal.SIGINT, now)
        return False


def _kill(proc) -> None:
    try:
        if proc.is_alive():
            proc.kill()
    except (OSError, ValueError, AttributeError):
        pass


# -- the process pool ----------------------------------------------------------------------------
def _worker_main(conn, work) -> None:
    """A pool worker: job in, row out, until the pipe closes or says None."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides what an interrupt means
    # the gateway's log lines of one run (a foreign sender seen, ...) would interleave with the
    # progress bar of every other run; each run's report.json records them (state_changes)
    logging.getLogger().addHandler(logging.NullHandler())
    while True:
        try:
            item = conn.recv()
        except (EOFError, OSError):
            return
        if item is None:
            return
        index, job = item
        conn.send((index, work(job)))


class _Worker:
    def __init__(self, ctx, work) -> None:
        self.conn, child = ctx.Pipe()
        # children inherit SIG_IGN from the moment they exist: a Ctrl-C between fork and the
        # worker's own signal() call must not kill it with a traceback
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) \
            if threading.current_thread() is threading.main_thread() else None
        try:
            self.proc = ctx.Process(target=_worker_main, args=(child, work), daemon=True)
            self.proc.start()
        finally:
            if old is not None:
                signal.signal(signal.SIGINT, old)
        child.close()
        self.index: int | None = None


def _run_pool(work, jobs_list, order, on_row: OnRow, jobs: int) -> None:
    # import the heavy modules once, before forking, so workers start warm
    import hil.runner  # noqa: F401
    import vcas.backend  # noqa: F401

    ctx = multiprocessing.get_context("fork" if sys.platform.startswith("linux") else "spawn")
    todo = deque(order)
    workers: list[_Worker] = []
    guard = _urgent_second_interrupt([])
    try:
        with guard:
            workers.extend(_Worker(ctx, work) for _ in range(min(jobs, len(order))))
            guard.procs.extend(w.proc for w in workers)
            _pool_loop(ctx, work, jobs_list, todo, workers, guard, on_row)
    except BaseException:
        for w in workers:
            _kill(w.proc)
        raise
    finally:
        for w in workers:
            try:
                w.conn.send(None)
            except (OSError, ValueError):
                pass
            w.conn.close()
        for w in workers:
            w.proc.join(timeout=2.0)
            _kill(w.proc)
            w.proc.join(timeout=1.0)


def _pool_loop(ctx, work, jobs_list, todo: deque, workers: list, guard, on_row: OnRow) -> None:
    while True:
        for w in workers:
            if w.index is None and todo:
                w.index = todo.popleft()
                w.conn.send((w.index, jobs_list[w.index]))
        busy = [w for w in workers if w.index is not None]
        if not busy:
            return
        ready = multiprocessing.connection.wait([w.conn for w in busy], timeout=0.5)
        for w in busy:
            if w.conn not in ready:
                continue
            try:
                index, row = w.conn.recv()
            except (EOFError, OSError):  # the worker died with this run
                w.proc.join(timeout=1.0)
                index, row = w.index, _died_row(jobs_list[w.index], w.proc)
                w.conn.close()
                workers[workers.index(w)] = fresh = _Worker(ctx, work)
                guard.procs.append(fresh.proc)
            w.index = None
            on_row(index, row)


def _died_row(job: tuple, proc) -> dict:
    from hil.sweep import error_row

    code = proc.exitcode
    why = f"signal {-code}" if code is not None and code < 0 else f"exit status {code}"
    return error_row(job, f"WorkerDied: the worker process ended ({why}) during this run")


# -- Ray -----------------------------------------------------------------------------------------
def _import_ray(local: bool):
    if local:
        # Ray resolves 127.0.0.1 to the machine's address (and binds its servers there) unless
        # clusters are switched off: then every Ray server listens on loopback only. Read when
        # ray is imported, so it goes into the environment first (Ray's own processes inherit it)
        os.environ["RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"] = "0"
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")  # no reports to anyone
    try:
        import ray
    except ImportError:
        raise UserError("--engine ray needs Ray, which is not installed: pip install -e '.[scale]' "
                        "(or use --engine pool)") from None
    if local:
        from ray._private import ray_constants

        ray_constants.ENABLE_RAY_CLUSTER = False  # when ray was imported before the line above
    return ray


def _init_ray(jobs: int, address: str | None):
    """(ray, started_here). A local Ray on loopback, or the cluster at ``address``."""
    ray = _import_ray(local=address is None)
    if ray.is_initialized():
        return ray, False
    try:
        if address is None:
            ray.init(_node_ip_address="127.0.0.1", include_dashboard=False, num_cpus=jobs,
                     log_to_driver=False, configure_logging=False)
        else:
            ray.init(address=address, log_to_driver=False, configure_logging=False)
    except (ConnectionError, RuntimeError, ValueError) as exc:
        where = f"the Ray cluster at {address}" if address else "a local Ray"
        raise UserError(f"--engine ray: cannot start or reach {where}: "
                        f"{str(exc).strip().splitlines()[0] if str(exc).strip() else exc!r}") \
            from None
    return ray, True


def _run_ray(work, jobs_list, order, on_row: OnRow, *, jobs: int, address: str | None) -> None:
    ray, started = _init_ray(jobs, address)
    task = ray.remote(num_cpus=1, max_retries=0)(work)
    refs: dict = {}
    try:
        with _urgent_second_interrupt():
            refs = {task.remote(jobs_list[i]): i for i in order}
            pending = list(refs)
            while pending:
                done, pending = ray.wait(pending, num_returns=1, timeout=0.5)
                for ref in done:
                    i = refs.pop(ref)
                    try:
                        row = ray.get(ref)
                    except Exception as exc:  # noqa: BLE001 - a lost task is that run's error
                        from hil.sweep import error_row

                        msg = str(exc).strip().splitlines()
                        row = error_row(jobs_list[i], f"{type(exc).__name__}: "
                                                      f"{msg[-1] if msg else ''}")
                    on_row(i, row)
    finally:
        for ref in refs:  # what did not finish (an interrupt)
            try:
                ray.cancel(ref, force=True)
            except Exception:  # noqa: BLE001 - best effort while stopping
                pass
        if started:
            ray.shutdown()
