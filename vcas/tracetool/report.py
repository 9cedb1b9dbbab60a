"""Human-readable rendering of a :class:`~vcas.tracetool.inspector.TraceReport` (the default
output of ``vcas trace inspect``; ``--json`` prints ``report.to_dict()`` instead).

A contract message missing from a V-CAS trace gets a table row of its own (0 frames, result
``MISSING``): a violation belongs where the reader looks for the message, not only in the
"not in the trace" line, which lists the absent messages that are no violation.

Times in the table are seconds from the first frame of the trace; the JSON keeps the log's
absolute times.
"""
from __future__ import annotations

import os

from .inspector import TraceReport

__all__ = ["format_report"]

_KIND_LABEL = {"crc": "CRC error", "repeated": "repeated counter", "wrong_sequence": "wrong sequence"}


def _f(x, fmt="{:.3f}", none="-"):
    return none if x is None else fmt.format(x)


def _rel(report: TraceReport, t):
    if t is None or report.start_s is None:
        return None
    return t - report.start_s


def _result(m) -> str:
    parts = []
    for v in m.cycle["violations"]:
        parts.append(f"cycle-{v}")
    if m.gaps and m.gaps["count"]:
        parts.append(f"gaps:{m.gaps['count']}")
    if m.e2e:
        for key, label in (("crc_errors", "crc"), ("repeated", "repeated"),
                           ("wrong_sequence", "sequence")):
            if m.e2e[key]:
                parts.append(f"{label}:{m.e2e[key]}")
        if m.e2e["second_sender_suspected"]:
            parts.append("2nd-sender?")
    if m.dlc["mismatches"]:
        parts.append(f"dlc:{m.dlc['mismatches']}")
    return " ".join(parts) or "ok"


def _shown_path(path: str) -> str:
    """A path as a person reads it: relative to the working directory when it lies below it
    (the JSON report keeps it absolute)."""
    try:
        rel = os.path.relpath(path)
    except ValueError:  # another drive (Windows)
        return path
    return path if rel.startswith("..") else rel


MAX_TIMING_ROWS = 60


def _mask(payload: dict) -> str:
    """Bytes that ever changed: ``x`` per changing byte, ``.`` per constant one (byte 0 first)."""
    n = max(payload["dlc_values"]) if payload["dlc_values"] else 0
    ch = set(payload["changing_bytes"])
    return "".join("x" if i in ch else "." for i in range(n)) or "-"


def _timing_table(r: TraceReport, multi_channel: bool) -> list[str]:
    """Timing and payloads of every id, known or unknown (the "statistics window")."""
    rows = []
    items = [(str(m.channel), m.extended, m.id, m.id_hex, m.name, m.count, m.timing, m.payload,
              m.channel) for m in r.messages]
    items += [(str(u["channel"]), u["extended"], u["id"], u["id_hex"], "?", u["count"],
               u["timing"], u["payload"], u["channel"]) for u in r.unknown_ids]
    items.sort(key=lambda x: x[:3])
    for _c, _e, _i, id_hex, name, count, t, pl, channel in items[:MAX_TIMING_ROWS]:
        nominal = "-"
        if t["nominal_cycle_ms"]:
            nominal = f"{t['nominal_cycle_ms']:g}" + ("" if t["nominal_from"] == "dbc" else "?")
        lg = t["largest_gap"]
        largest = f"{lg['duration_ms']:.1f} @ {_f(_rel(r, lg['start_s']))}" if lg else "-"
        distinct = f"{pl['distinct']}{'+' if pl['distinct_capped'] else ''}"
        rows.append(([str(channel)] if multi_channel else []) + [
            id_hex, name, str(count), nominal, _f(t["mean_ms"]), _f(t["median_ms"]),
            _f(t["p5_ms"]), _f(t["p95_ms"]), _f(t["p99_ms"]), largest,
            "-" if t["gaps"] is None else str(t["gaps"]),
            ",".join(str(d) for d in pl["dlc_values"]) or "-", distinct, _mask(pl)])
    if not rows:
        return []
    head = (["channel"] if multi_channel else []) + [
        "id", "message", "frames", "cycle", "mean", "median", "p5", "p95", "p99",
        "largest gap @ s", "gaps", "dlc", "payloads", "changing bytes"]
    right = {"frames", "cycle", "mean", "median", "p5", "p95", "p99", "gaps", "payloads"}
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]

    def fmt(cells):
        return "  ".join(c.rjust(w) if h in right else c.ljust(w)
                         for c, w, h in zip(cells, widths, head)).rstrip()

    out = ["", "timing per id (ms; cycle from the DBC, or ? = guessed from the median; "
           "gaps = intervals over (gap cycles + 0.5) x cycle; changing bytes: x changes, "
           ". constant, byte 0 first)", fmt(head)]
    out.extend(fmt(row) for row in rows)
    if len(items) > MAX_TIMING_ROWS:
        out.append(f"  ... {len(items) - MAX_TIMING_ROWS} more id(s) (all in --json)")
    return out


def _bus_load_table(r: TraceReport) -> list[str]:
    if not r.bus_load:
        return []
    out = ["", "bus load (bits per frame with their stuff bits; peak = fullest aligned window, at s)"]
    head = ["channel", "bitrate", "frames", "mean", "peak 10 ms", "peak 100 ms", "peak 1 s"]
    rows = []
    for b in r.bus_load:
        src = {"option": "--bitrate", "dbc": "DBC", "assumed": "assumed"}[b["bitrate_from"]]
        cells = [str(b["channel"]), f"{b['bitrate_bps'] / 1000:g} kbit/s ({src})", str(b["frames"]),
                 _f(b["mean_pct"], "{:.2f} %")]
        for name in ("10ms", "100ms", "1s"):
            w = b["windows"][name]
            cells.append("-" if w["peak_pct"] is None else
                         f"{w['peak_pct']:.2f} % @ {_f(_rel(r, w['peak_start_s']))}")
        rows.append(cells)
    widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
    out.append("  ".join(h.ljust(w) for h, w in zip(head, widths)).rstrip())
    out.extend("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows)
    for b in r.bus_load:
        if b["mean_pct"] is not None:
            out.append(f"  {str(b['channel'])}: |{_bar(b['mean_pct'], b['windows']['10ms']['peak_pct'])}| "
                       f"0..100 % (# mean, + up to the 10 ms peak)")
    return out


def _bar(mean_pct: float, peak_pct: float | None, width: int = 50) -> str:
    """``#`` up to the mean load, ``+`` on to the 10 ms peak, on a 0..100 % scale."""
    n = max(0, min(width, round(mean_pct / 100.0 * width)))
    k = max(n, min(width, round((peak_pct or 0) / 100.0 * width)))
    return "#" * n + "+" * (k - n) + " " * (width - k)


#: SecOC failures listed in the text report (the JSON lists up to 200)
TEXT_SECOC_LISTED = 20


def format_report(report: TraceReport) -> str:
    r = report
    out: list[str] = []
    dur = r.duration_s
    shown = "- (standard input)" if r.file == "-" else r.file
    out.append(f"trace  {shown}  ({r.format}, {r.frames} frames"
               + (f", {dur:.3f} s" if dur is not None else ", no timestamps") + ")")
    out.append("dbc    " + ", ".join(_shown_path(d) for d in r.dbc))
    out.append("")
    multi_channel = len({m.channel for m in r.messages} | {u["channel"] for u in r.unknown_ids}) > 1
    head = (["channel"] if multi_channel else []) + [
        "id", "message", "frames", "cycle", "mean ms", "p99 ms", "max ms", "gaps", "crc", "rep",
        "seq", "lost", "dlc", "result"]
    rows = []
    for m in r.messages:
        e = m.e2e or {}
        row = ([str(m.channel)] if multi_channel else []) + [
            m.id_hex, m.name, str(m.count),
            f"{m.expected_cycle_ms:g} ms" if m.expected_cycle_ms else "-",
            _f(m.cycle["mean_ms"]), _f(m.cycle["p99_ms"]), _f(m.cycle["max_ms"]),
            str(m.gaps["count"]) if m.gaps else "-",
            str(e.get("crc_errors", "-")), str(e.get("repeated", "-")),
            str(e.get("wrong_sequence", "-")), str(e.get("lost_frames", "-")),
            str(m.dlc["mismatches"]), _result(m)]
        rows.append(((str(m.channel), m.extended, m.id), row))
    for mm in r.missing_messages:
        cycle = f"{mm['expected_cycle_ms']:g} ms" if mm["expected_cycle_ms"] else "-"
        # on one channel in id order among the others; with several, after them (no channel)
        key = ("\uffff" if multi_channel else str(next(iter(r.messages)).channel),
               mm["extended"], mm["id"])
        rows.append((key, (["-"] if multi_channel else []) + [
            mm["id_hex"], mm["name"], "0", cycle] + ["-"] * 9 + ["MISSING"]))
    rows = [row for _, row in sorted(rows, key=lambda x: x[0])]
    if rows:
        widths = [max(len(h), *(len(row[i]) for row in rows)) for i, h in enumerate(head)]
        right = {"frames", "mean ms", "p99 ms", "max ms", "gaps", "crc", "rep", "seq", "lost", "dlc"}
        def fmt(cells):
            return "  ".join(c.rjust(w) if h in right else c.ljust(w)
                             for c, w, h in zip(cells, widths, head)).rstrip()
        out.append(fmt(head))
        out.extend(fmt(row) for row in rows)
    else:
        out.append("no frame of any DBC message in this trace")
    missing = {mm["name"] for mm in r.missing_messages}
    absent = [name for name in r.absent_messages if name not in missing]
    if absent:
        out.append(f"not in the trace: {', '.join(absent)}")

    if r.unknown_ids or r.unknown_pooled_frames:
        note = "violation (--strict-unknown)" if r.violations["unknown_ids"] else "not a violation"
        out.append("")
        out.append(f"unknown ids: {len(r.unknown_ids)} id(s), {r.unknown_frames} frame(s) ({note})")
    out.extend(_timing_table(r, multi_channel))
    out.extend(_bus_load_table(r))
    if r.error_frames or r.remote_frames:
        out.append(f"error frames: {r.error_frames}, remote frames: {r.remote_frames}")
    if r.corrupt_lines:
        out.append("")
        out.append(f"corrupt lines: {r.corrupt_lines}")
        for c in r.corrupt_examples:
            out.append(f"  line {c['line']}: {c['reason']}")

    details = []
    for mm in r.missing_messages:
        details.append(f"  {mm['id_hex']} {mm['name']}: missing: no frame in the trace "
                       f"(a V-CAS contract message)")
    for m in r.messages:
        for g in (m.gaps or {}).get("examples", []):
            end = "trace end" if g["to_trace_end"] else f"{_f(_rel(r, g['end_s']))} s"
            start = "trace start" if g["from_trace_start"] else f"{_f(_rel(r, g['start_s']))} s"
            where = f", line {g['line']}" if g["line"] else ""
            details.append(f"  {m.id_hex} {m.name}: gap {start} -> {end} "
                           f"({g['duration_ms']:.1f} ms, ~{g['missing_frames_est']} frames missing{where})")
        for ex in (m.e2e or {}).get("examples", []):
            prev = f" after {ex['previous_counter']}" if "previous_counter" in ex else ""
            details.append(f"  {m.id_hex} {m.name}: {_KIND_LABEL[ex['kind']]} at "
                           f"{_f(_rel(r, ex['t_s']))} s, line {ex['line']} (counter {ex['counter']}{prev})")
        for ex in m.dlc["examples"]:
            details.append(f"  {m.id_hex} {m.name}: DLC {ex['dlc']} instead of {m.dlc['expected']} at "
                           f"{_f(_rel(r, ex['t_s']))} s, line {ex['line']}")
        if m.cycle["violations"]:
            details.append(f"  {m.id_hex} {m.name}: cycle {', '.join(m.cycle['violations'])}: mean "
                           f"{_f(m.cycle['mean_ms'])} ms, p99 {_f(m.cycle['p99_ms'])} ms for "
                           f"{m.expected_cycle_ms:g} ms")

    if r.timeline is not None:
        tl = r.timeline
        out.append("")
        out.append("brake timeline (s from trace start)")
        changes = ([(c["t_s"], "REQUEST_MODE", c) for c in tl["mode_changes"]]
                   + [(c["t_s"], "ECU_STATE", c) for c in tl["ecu_state_changes"]])
        for t, what, c in sorted(changes, key=lambda x: x[0]):
            tgt = c.get("target_decel_mps2")
            tgt_s = f"  target {tgt:.2f} m/s^2" if tgt else ""
            frm = f"{c['from']} -> " if c["from"] is not None else "initial "
            out.append(f"  {_f(_rel(r, t)):>10}  {what:<12} {frm}{c['to']}{tgt_s}")
        for e in tl["brake_requests"]:
            lat = e["ecu_active_latency_s"]
            if lat is None:
                act = "ECU never ACTIVE"
            elif lat < 0:
                act = f"ECU already ACTIVE ({-lat * 1000:.1f} ms before)"
            else:
                act = f"ECU ACTIVE after {lat * 1000:.1f} ms"
            tgt = e["target_decel_mps2"]
            dec = (f"90 % of {tgt:.2f} m/s^2 after {e['decel_latency_s'] * 1000:.1f} ms"
                   if e["decel_latency_s"] is not None else f"90 % of {tgt:.2f} m/s^2 not reached")
            peak = _f(e["peak_actual_decel_mps2"], "{:.2f}")
            end = (f"until {_f(_rel(r, e['t_end_s']))} s ({e['ended_by']})" if e["t_end_s"] is not None
                   else "until the trace end")
            out.append(f"  brake request {'>'.join(e['modes'])} at {_f(_rel(r, e['t_request_s']))} s "
                       f"{end}: {act}, {dec}, peak {peak} m/s^2")
        dropped = {k: v for k, v in tl["dropped"].items() if v}
        if dropped:
            out.append(f"  (not listed beyond the cap: {dropped})")

    sec = r.secoc
    if sec is not None:
        out.append("")
        out.append(f"SecOC (key id {sec['key_id']}): {sec['frames']} frames of "
                   f"{', '.join(sec['messages'])} and their authenticators; "
                   f"{sec['authenticated']} authenticated, {sec['synced']} syncs, "
                   f"{sec['unverified']} unverified before the first sync, "
                   f"{sec['failures']} failures")
        shown = sec["listed"][:TEXT_SECOC_LISTED]
        for f in shown:
            details.append(f"  {f['id_hex']} {f['name']} at {f['t_s']:.6f} s: secoc {f['kind']}: "
                           f"{f['why']}")
        if sec["failures"] > len(shown):
            details.append(f"  ... {sec['failures'] - len(shown)} more SecOC failures (--json "
                           f"lists {len(sec['listed'])})")
    for w in r.warnings:
        out.append(f"warning: {w}")
    out.append("")
    nonzero = {k: v for k, v in r.violations.items() if v}
    if nonzero:
        out.append(f"violations: {r.violation_count} (" + ", ".join(f"{k} {v}" for k, v in nonzero.items()) + ")")
        out.extend(details)
    else:
        out.append("violations: none")
    return "\n".join(out)
