"""JSON Schema (draft 2020-12) of the ``vcas trace inspect --json`` document, id
``vcas.trace.inspect/2`` (2 added ``timing`` and ``payload`` per id, known or unknown, and
``bus_load`` per channel). The tests validate every report they produce against it; print it with
``python -m vcas.tracetool.schema``. Times ``*_s`` are the log's own timestamps (seconds, absolute
for candump/BLF/CSV/TRC logs), durations ``*_ms`` milliseconds, ``line`` the line number in a
text log (frame number in a BLF).
"""
from __future__ import annotations

import json

__all__ = ["INSPECT_SCHEMA"]

_num = {"type": "number"}
_int = {"type": "integer", "minimum": 0}
_num_or_null = {"type": ["number", "null"]}
_str_or_null = {"type": ["string", "null"]}
_line = {"type": ["integer", "null"], "minimum": 0}
_SECOC_KINDS = ("forged", "replayed", "stale", "wrong_key", "unpaired", "out_of_window",
                "malformed")


def _obj(props: dict, required: list | None = None) -> dict:
    return {"type": "object", "properties": props,
            "required": list(props) if required is None else required,
            "additionalProperties": False}


_gap = _obj({"start_s": _num, "end_s": _num, "duration_ms": _num, "missing_frames_est": _int,
             "line": _line, "from_trace_start": {"type": "boolean"},
             "to_trace_end": {"type": "boolean"}})
_e2e_example = _obj({"kind": {"enum": ["crc", "repeated", "wrong_sequence"]},
                     "t_s": _num_or_null, "line": _line, "counter": _int,
                     "previous_counter": _int}, ["kind", "t_s", "line", "counter"])
_timing = _obj({
    "intervals": _int, "mean_ms": _num_or_null, "median_ms": _num_or_null,
    "p5_ms": _num_or_null, "p95_ms": _num_or_null, "p99_ms": _num_or_null,
    "min_ms": _num_or_null, "max_ms": _num_or_null,
    "largest_gap": {"oneOf": [{"type": "null"}, _obj({
        "duration_ms": _num, "start_s": _num, "end_s": _num, "line": _line})]},
    "nominal_cycle_ms": _num_or_null,
    "nominal_from": {"enum": ["dbc", "guessed", None]},
    "gap_threshold_ms": _num_or_null,
    "gaps": {"type": ["integer", "null"], "minimum": 0},
    "timestamps_backwards": _int,
})
_payload = _obj({
    "dlc_values": {"type": "array", "items": _int},
    "distinct": _int, "distinct_capped": {"type": "boolean"},
    "changing_bytes": {"type": "array", "items": _int},
    "changing_bytes_mask": _int,
})
_window = _obj({"peak_pct": _num_or_null, "peak_start_s": _num_or_null, "peak_bits": _int})
_bus_load = _obj({
    "channel": _str_or_null, "bitrate_bps": _int,
    "bitrate_from": {"enum": ["option", "dbc", "assumed"]},
    "frames": _int, "bits": _int, "duration_s": _num, "mean_pct": _num_or_null,
    "windows": _obj({"10ms": _window, "100ms": _window, "1s": _window}),
})
_message = _obj({
    "channel": _str_or_null,
    "id": _int,
    "id_hex": {"type": "string", "pattern": "^0x[0-9A-F]+$"},
    "extended": {"type": "boolean"},
    "name": {"type": "string"},
    "dbc": {"type": "string"},
    "count": _int,
    "expected_cycle_ms": _num_or_null,
    "first_s": _num_or_null,
    "last_s": _num_or_null,
    "cycle": _obj({"intervals": _int, "mean_ms": _num_or_null, "p99_ms": _num_or_null,
                   "min_ms": _num_or_null, "max_ms": _num_or_null, "timestamps_backwards": _int,
                   "violations": {"type": "array", "items": {"enum": ["mean", "p99"]}}}),
    "gaps": {"oneOf": [{"type": "null"},
                       _obj({"threshold_ms": _num, "count": _int,
                             "examples": {"type": "array", "items": _gap}})]},
    "e2e": {"oneOf": [{"type": "null"},
                      _obj({"checked": _int, "crc_errors": _int, "repeated": _int,
                            "wrong_sequence": _int, "lost_frames": _int, "interleaved": _int,
                            "second_sender_suspected": {"type": "boolean"},
                            "examples": {"type": "array", "items": _e2e_example}})]},
    "dlc": _obj({"expected": _int, "mismatches": _int,
                 "examples": {"type": "array",
                              "items": _obj({"t_s": _num_or_null, "line": _line, "dlc": _int})}}),
    "timing": _timing,
    "payload": _payload,
    "violation_count": _int,
})
_change = _obj({"t_s": _num, "line": _line, "from": _str_or_null, "to": {"type": "string"},
                "target_decel_mps2": _num}, ["t_s", "line", "from", "to"])
_brake = _obj({"t_request_s": _num, "line": _line,
               "modes": {"type": "array", "items": {"type": "string"}, "minItems": 1},
               "initial_target_decel_mps2": _num, "target_decel_mps2": _num,
               "ecu_active_latency_s": _num_or_null, "decel_latency_s": _num_or_null,
               "peak_actual_decel_mps2": _num_or_null, "t_end_s": _num_or_null,
               "ended_by": {"type": "string"}})

INSPECT_SCHEMA: dict = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "$id": "vcas.trace.inspect/2",
    "title": "vcas trace inspect report",
    **_obj({
        "schema": {"const": "vcas.trace.inspect/2"},
        "file": {"type": "string"},
        "format": {"enum": ["candump-L", "candump", "asc", "blf", "trc", "csv", "mf4"]},
        "dbc": {"type": "array", "items": {"type": "string"}, "minItems": 1},
        "frames": _int,
        "timestamps": {"type": "boolean"},
        "start_s": _num_or_null,
        "end_s": _num_or_null,
        "duration_s": _num_or_null,
        "p99_resolution_pct": _num,
        "config": _obj({"gap_cycles": _num, "mean_tolerance": _num, "p99_limit_cycles": _num,
                        "decel_fraction": _num, "tail_gaps": {"type": "boolean"},
                        "head_gaps": {"type": "boolean"},
                        "max_delta_counter": {"type": "integer", "minimum": 1, "maximum": 14},
                        "strict_unknown": {"type": "boolean"}}),
        "corrupt_lines": _obj({"count": _int, "examples": {"type": "array", "items": _obj(
            {"line": _int, "reason": {"type": "string"}, "text": {"type": "string"}})}}),
        "error_frames": _int,
        "remote_frames": _int,
        "messages": {"type": "array", "items": _message},
        "absent_messages": {"type": "array", "items": {"type": "string"}},
        # contract messages absent from a V-CAS trace (a violation each); also in absent_messages
        "missing_messages": {"type": "array", "items": _obj({
            "name": {"type": "string"}, "id": _int,
            "id_hex": {"type": "string", "pattern": "^0x[0-9A-F]+$"},
            "extended": {"type": "boolean"}, "dbc": {"type": "string"},
            "expected_cycle_ms": _num_or_null})},
        "unknown": _obj({"frames": _int, "pooled_frames": _int, "ids": {"type": "array", "items": _obj({
            "channel": _str_or_null, "id": _int, "id_hex": {"type": "string"},
            "extended": {"type": "boolean"}, "count": _int, "first_s": _num_or_null,
            "last_s": _num_or_null, "first_line": _line, "timing": _timing,
            "payload": _payload})}}),
        "bus_load": {"type": "array", "items": _bus_load},
        "timeline": {"oneOf": [{"type": "null"}, _obj({
            "mode_changes": {"type": "array", "items": _change},
            "ecu_state_changes": {"type": "array", "items": _change},
            "brake_requests": {"type": "array", "items": _brake},
            "dropped": _obj({"mode_changes": _int, "ecu_state_changes": _int,
                             "brake_requests": _int})})]},
        "violations": _obj({k: _int for k in ("cycle", "gaps", "e2e_crc", "e2e_repeated",
                                              "e2e_wrong_sequence", "dlc",
                                              "missing_messages", "corrupt_lines",
                                              "unknown_ids", "secoc")},
                           ["cycle", "gaps", "e2e_crc", "e2e_repeated", "e2e_wrong_sequence",
                            "dlc", "missing_messages", "corrupt_lines", "unknown_ids"]),
        "violation_count": _int,
        "warnings": {"type": "array", "items": {"type": "string"}},
        # --key only: every SecOC authenticator and freshness value verified
        "secoc": _obj({
            "key_id": _int, "messages": {"type": "array", "items": {"type": "string"}},
            "frames": _int, "authenticated": _int, "synced": _int, "unverified": _int,
            "failures": _int, "by_kind": _obj({k: _int for k in _SECOC_KINDS}),
            "listed": {"type": "array", "items": _obj({
                "id_hex": {"type": "string"}, "name": {"type": "string"}, "t_s": _num,
                "kind": {"enum": list(_SECOC_KINDS)}, "why": {"type": "string"}})}}),
    }),
}
INSPECT_SCHEMA["required"].remove("secoc")  # present only with --key

if __name__ == "__main__":  # pragma: no cover
    print(json.dumps(INSPECT_SCHEMA, indent=2))
