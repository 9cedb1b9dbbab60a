"""CAN trace tools behind ``vcas trace``: what was on the bus, was it healthy, what did the brake do.

Offline, after a bench run or a drive; not part of the real-time chain. Depends only on
:mod:`dbc` (the contract and E2E), python-can (log readers/writers), cantools, numpy and
matplotlib; never on ``actuation``, ``firmware_sim`` or ``hil``.

Data flow::

    log file --readers.open_trace--> TraceFrame stream --+--> inspector.inspect_trace -> TraceReport
    (candump -L / default, ASC,                          |        (report.format_report | to_dict JSON)
     BLF, TRC, CSV)                                      +--> decode.decode_lines -> text lines
                 dbcs.load_dbcs -> DbcSet ---------------+--> plot.plot_trace -> PNG
    (DBC, ARXML, KCD; several at once)                   +--> convert.convert_trace -> another log
    bus.recv (python-can) --> monitor.run_monitor --> Inspector.feed_one -> a live view

Per frame the inspector also keeps every id's timing (stats.IntervalStats) and payloads, and
each channel's bus load (busload.frame_bits, busload.LoadMeter).

Everything streams: memory does not grow with the length of the log (except ``plot``, which
keeps the plotted samples). ``-`` as a path reads a candump log from standard input.
"""
from .convert import ConvertResult, convert_trace, write_frames
from .dbcs import DbcSet, load_dbcs
from .decode import decode_lines
from .errors import TraceError
from .inspector import SCHEMA_ID, InspectConfig, TraceReport, inspect_trace
from .plot import PlotResult, plot_trace
from .readers import READ_SUFFIXES, TraceFrame, TraceReader, open_trace
from .report import format_report

__all__ = [
    "READ_SUFFIXES",
    "SCHEMA_ID",
    "ConvertResult",
    "DbcSet",
    "InspectConfig",
    "PlotResult",
    "TraceError",
    "TraceFrame",
    "TraceReader",
    "TraceReport",
    "convert_trace",
    "decode_lines",
    "format_report",
    "inspect_trace",
    "load_dbcs",
    "open_trace",
    "plot_trace",
    "write_frames",
]
