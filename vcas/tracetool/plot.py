"""``vcas trace plot``: chosen signals of a log over time, drawn with matplotlib (Agg, no display).

Signals are named ``MESSAGE.SIGNAL``; several joined by commas share one panel
(``--signal VCAS_BRAKE_REQUEST.TARGET_DECEL,BRAKE_ECU_STATUS.ACTUAL_DECEL``). For vcas traces the
default is four panels: CONFIDENCE, REQUEST_MODE, TARGET_DECEL with ACTUAL_DECEL, EGO_SPEED.
Signals with a value table are drawn as steps with the value names on the axis. Frames with a
wrong DLC or (for E2E messages) a wrong CRC are not plotted; they are counted in the result.
The x axis is seconds from the first frame of the log.

Only the plotted samples are kept in memory (16 bytes per sample and signal). ``--bus-load``
adds a panel with the load of each channel (:mod:`vcas.tracetool.busload`: 10 ms windows as a
thin line, 100 ms and 1 s windows as steps, the mean dotted; 8 bytes per 10 ms window); alone,
without ``--signal``, it needs no DBC messages at all.
"""
from __future__ import annotations

import os
from array import array
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from dbc import e2e as e2e_mod

from .busload import LoadMeter, frame_bits
from .codec import E2EChecker, SignalExtractor
from .dbcs import DbcSet, frame_key
from .errors import TraceError
from .readers import open_trace

__all__ = ["DEFAULT_VCAS_PANELS", "PlotResult", "parse_panels", "plot_trace"]

DEFAULT_VCAS_PANELS = (
    "VCAS_BRAKE_REQUEST.CONFIDENCE",
    "VCAS_BRAKE_REQUEST.REQUEST_MODE",
    "VCAS_BRAKE_REQUEST.TARGET_DECEL,BRAKE_ECU_STATUS.ACTUAL_DECEL",
    "VEHICLE_DYNAMICS.EGO_SPEED",
)


@dataclass(frozen=True, slots=True)
class PlotResult:
    out: str
    panels: tuple[tuple[str, ...], ...]
    samples: dict = field(default_factory=dict)  # "MSG.SIGNAL" -> samples plotted
    frames_read: int = 0
    frames_skipped: int = 0  # wrong DLC or CRC
    corrupt_summary: str = ""
    bus_load: dict = field(default_factory=dict)  # channel -> {bitrate_bps, bitrate_from, mean_pct, windows}


def parse_panels(dbcs: DbcSet, specs: Sequence[str] | None) -> list[list[tuple]]:
    """``--signal`` values -> panels of (message, signal). TraceError naming the first bad one."""
    if not specs:
        if not dbcs.is_vcas:
            raise TraceError("no --signal given and the DBC has no vcas messages: name what to "
                             "plot with --signal MESSAGE.SIGNAL")
        specs = [p for p in DEFAULT_VCAS_PANELS
                 if all(dbcs.message_by_name(s.split(".")[0]) is not None for s in p.split(","))]
    panels = []
    for spec in specs:
        panel = []
        for item in spec.split(","):
            item = item.strip()
            msg_name, dot, sig_name = item.partition(".")
            if not dot or not msg_name or not sig_name:
                raise TraceError(f"--signal {item!r}: expected MESSAGE.SIGNAL, e.g. "
                                 f"VCAS_BRAKE_REQUEST.TARGET_DECEL")
            msg = dbcs.message(msg_name)
            if msg is None:
                raise TraceError(f"--signal {item}: no message {msg_name} in the DBC")
            names = [s.name for s in msg.signals]
            if sig_name not in names:
                raise TraceError(f"--signal {item}: message {msg.name} has no signal {sig_name} "
                                 f"(it has: {', '.join(names)})")
            panel.append((msg, msg.get_signal_by_name(sig_name)))
        panels.append(panel)
    return panels


def plot_trace(path: str | os.PathLike, dbcs: DbcSet, out: str | os.PathLike,
               signals: Sequence[str] | None = None, *, title: str | None = None,
               bus_load: bool = False, bitrates: tuple = ()) -> PlotResult:
    panels = [] if (bus_load and not signals) else parse_panels(dbcs, signals)
    out_p = Path(out)
    if not out_p.parent.is_dir():
        raise TraceError(f"{out_p}: directory {out_p.parent} does not exist")
    reader = open_trace(path)

    # per frame key: (message, extractor, checker, times, {signal: values})
    wanted: dict[int, list] = {}
    for panel in panels:
        for msg, sig in panel:
            key = frame_key(msg.frame_id, msg.is_extended_frame)
            entry = wanted.setdefault(key, [msg, [], None, array("d"), {}])
            if sig.name not in entry[1]:
                entry[1].append(sig.name)
    for entry in wanted.values():
        msg = entry[0]
        entry[1] = SignalExtractor(msg, entry[1])
        if e2e_mod.data_id_list(msg) is not None:
            entry[2] = E2EChecker(msg)
        entry[4] = {n: array("d") for n in entry[1].names}

    t0 = None
    skipped = 0
    meters: dict = {}  # channel -> LoadMeter (with --bus-load)
    keys_by_ch: dict = {}
    bits_cache: dict = {}
    for fr in reader:
        if fr.timestamp_s is None:
            raise TraceError(f"{reader.path}: the log has no timestamps (candump without -t): "
                             f"nothing to plot over")
        if t0 is None:
            t0 = fr.timestamp_s
        if bus_load and not fr.is_error_frame:
            m = meters.get(fr.channel)
            if m is None:
                m = meters[fr.channel] = LoadMeter(keep_series=True)
                keys_by_ch[fr.channel] = set()
            key = frame_key(fr.arbitration_id, fr.is_extended_id)
            keys_by_ch[fr.channel].add(key)
            ck = (key, fr.data, fr.is_remote_frame, fr.dlc)
            bits = bits_cache.get(ck)
            if bits is None:
                bits = frame_bits(fr.arbitration_id, fr.is_extended_id, fr.data,
                                  remote=fr.is_remote_frame, dlc=fr.dlc, fd=fr.is_fd)
                if len(bits_cache) > 65536:
                    bits_cache.clear()
                bits_cache[ck] = bits
            m.add(fr.timestamp_s, bits)
        if fr.is_error_frame or fr.is_remote_frame:
            continue
        entry = wanted.get(frame_key(fr.arbitration_id, fr.is_extended_id))
        if entry is None:
            continue
        msg, extract, checker, times, values = entry
        if len(fr.data) != msg.length or (checker is not None and not checker.check(fr.data)):
            skipped += 1
            continue
        times.append(fr.timestamp_s - t0)
        for name, v in zip(extract.names, extract(fr.data)):
            values[name].append(float(v) if v is not None else float("nan"))

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    n_axes = len(panels) + (1 if bus_load else 0)
    fig = Figure(figsize=(11, 2.3 * n_axes + 0.8), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(n_axes, 1, sharex=True, squeeze=False)[:, 0]
    samples: dict[str, int] = {}
    loads: dict = {}
    if bus_load:
        loads = _draw_bus_load(axes[-1], meters, keys_by_ch, dbcs, bitrates, t0)
    for ax, panel in zip(axes, panels):
        units = []
        for msg, sig in panel:
            entry = wanted[frame_key(msg.frame_id, msg.is_extended_frame)]
            t, y = entry[3], entry[4][sig.name]
            label = f"{msg.name}.{sig.name}"
            samples[label] = len(y)
            if sig.choices:
                ax.step(t, y, where="post", label=label)
                ticks = sorted(int(k) for k in sig.choices)
                ax.set_yticks(ticks, [str(sig.choices[k]) for k in ticks])
            else:
                ax.plot(t, y, label=label, linewidth=1.0)
            if sig.unit:
                units.append(sig.unit)
            if not len(y):
                ax.text(0.5, 0.5, f"{label}: no frames in this log", transform=ax.transAxes,
                        ha="center", va="center", color="gray")
        ax.set_ylabel(" / ".join(dict.fromkeys(units)) if units else "")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="upper left", fontsize="small")
    for ch, d in loads.items():
        samples[f"bus load {ch}"] = d["windows"]
    axes[-1].set_xlabel("time from the first frame [s]")
    fig.suptitle(title or f"{Path(path).name} ({reader.format})")
    try:
        fig.savefig(out_p, dpi=100)
    except (ValueError, OSError) as exc:
        raise TraceError(f"{out_p}: cannot save the plot: {str(exc).splitlines()[0]}") from None
    return PlotResult(str(out_p), tuple(tuple(f"{m.name}.{s.name}" for m, s in p) for p in panels)
                      + ((("bus load",),) if bus_load else ()),
                      samples, reader.frames, skipped, reader.summary(), loads)


def _draw_bus_load(ax, meters, keys_by_ch, dbcs, bitrates, t0) -> dict:
    """Bus load per channel in percent: 10 ms windows thin, 100 ms and 1 s windows as steps."""
    from .inspector import resolve_bitrate

    out = {}
    for ch in sorted(meters, key=str):
        m = meters[ch]
        m.finish()
        bps, source = resolve_bitrate(dbcs, bitrates, ch, keys_by_ch.get(ch, ()))
        series = list(m.series)
        if not series:
            continue
        start = m.first_w * 0.01 - t0
        pct = [100.0 * b / (0.01 * bps) for b in series]
        ts = [start + 0.01 * i for i in range(len(pct))]
        ax.plot(ts, pct, linewidth=0.5, alpha=0.5, label=f"{ch} 10 ms")
        for size, name in ((10, "100 ms"), (100, "1 s")):
            off = m.first_w % size  # windows aligned to the log's clock, as in inspect
            agg, tt = [], []
            i = 0
            while i < len(series):
                j = i + (size - off if i == 0 else size)
                chunk = series[i:j]
                agg.append(100.0 * sum(chunk) / (0.01 * size * bps))
                tt.append(start + 0.01 * i)
                i = j
            ax.step(tt, agg, where="post", linewidth=1.2, label=f"{ch} {name}")
        s = m.summary(bps)
        out[ch] = {"bitrate_bps": bps, "bitrate_from": source, "mean_pct": s["mean_pct"],
                   "windows": len(series)}
        ax.axhline(s["mean_pct"] or 0.0, color="gray", linestyle=":", linewidth=0.8)
    ax.set_ylabel("bus load %")
    ax.set_ylim(bottom=0)
    ax.grid(True, alpha=0.3)
    ax.legend(loc="upper left", fontsize="small")
    return out
