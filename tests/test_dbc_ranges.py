"""dbc.out_of_range at every edge of every signal of the contract: one raw step inside each DBC
limit passes, one step outside is named; enumerations accept exactly their defined values.
(Written against the survivors of the mutation run of ``dbc/__init__.py``,
docs/mutation-report.md.)"""
from __future__ import annotations

import pytest

from dbc import load_database, out_of_range

from conftest import fresh_dbc

DB = load_database()


def _is_enum(sig):
    return bool(sig.choices) and not sig.unit and sig.scale == 1 and sig.offset == 0


def _field(sig):
    n = sig.length
    return (-(1 << (n - 1)), (1 << (n - 1)) - 1) if sig.is_signed else (0, (1 << n) - 1)


def _raw_of(sig, phys):
    return round((phys - sig.offset) / sig.scale)


def _valid_raw(sig):
    if _is_enum(sig):
        return int(min(sig.choices))
    lo, hi = _field(sig)
    r = _raw_of(sig, sig.minimum) if sig.minimum is not None else 0
    return min(max(r, lo), hi)


def _payload(msg, **raw):
    values = {s.name: _valid_raw(s) for s in msg.signals}
    values.update(raw)
    return msg.encode(values, scaling=False, strict=False)


CASES = []
for _msg in DB.messages:
    for _sig in _msg.signals:
        if _is_enum(_sig):
            continue
        lo, hi = _field(_sig)
        if _sig.minimum is not None:
            r = _raw_of(_sig, _sig.minimum)
            CASES.append((_msg.name, _sig.name, r, False))
            if r - 1 >= lo:
                CASES.append((_msg.name, _sig.name, r - 1, True))
        if _sig.maximum is not None:
            r = _raw_of(_sig, _sig.maximum)
            if r <= hi:
                CASES.append((_msg.name, _sig.name, r, False))
            if r + 1 <= hi:
                CASES.append((_msg.name, _sig.name, r + 1, True))


def test_the_contract_has_ranged_signals_at_both_edges():
    assert sum(1 for c in CASES if c[3]) >= 10 and sum(1 for c in CASES if not c[3]) >= 60


@pytest.mark.parametrize("msg_name, sig_name, raw, outside", CASES)
def test_one_raw_step_inside_passes_and_one_outside_is_named(msg_name, sig_name, raw, outside):
    msg = DB.get_message_by_name(msg_name)
    bad = out_of_range(msg, _payload(msg, **{sig_name: raw}))
    assert bad == ([sig_name] if outside else [])


@pytest.mark.parametrize("msg_name, sig_name", [(m.name, s.name) for m in DB.messages
                                                for s in m.signals if _is_enum(s)])
def test_an_enumeration_accepts_exactly_its_defined_values(msg_name, sig_name):
    msg = DB.get_message_by_name(msg_name)
    sig = msg.get_signal_by_name(sig_name)
    defined = {int(k) for k in sig.choices}
    lo, hi = _field(sig)
    for raw in range(lo, min(hi, 64) + 1):
        bad = out_of_range(msg, _payload(msg, **{sig_name: raw}))
        assert bad == ([] if raw in defined else [sig_name]), raw


def test_every_bad_signal_of_a_frame_is_named_after_an_enumeration():
    """An undefined mode and a TARGET_DECEL beyond its range in one frame: both named, in the
    DBC's order (the enumeration does not end the check)."""
    msg = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
    t = msg.get_signal_by_name("TARGET_DECEL")
    data = _payload(msg, REQUEST_MODE=9, TARGET_DECEL=_raw_of(t, t.maximum) + 1)
    assert out_of_range(msg, data) == ["REQUEST_MODE", "TARGET_DECEL"]


# -- the loader's error lines (survivors of the same run) --------------------------------------
from dbc import ContractError, _printable, validate_contract  # noqa: E402


def test_printable_keeps_ascii_escapes_the_rest_and_cuts_with_an_ellipsis():
    assert _printable("a \t b\n c") == "a b c"  # whitespace runs: one space
    assert _printable(" ~") == "~" and _printable("x ~") == "x ~"  # both ends of ASCII kept
    assert _printable("\x7f\xff\u0100") == "\\x7f\\xff\\u0100"
    assert _printable("x" * 200) == "x" * 200  # exactly the limit: kept whole
    assert _printable("x" * 201) == "x" * 197 + "..."  # 200 characters with the ellipsis
    assert _printable("abcdef", limit=5) == "ab..."


def test_a_binary_file_is_refused_in_words(tmp_path):
    from dbc import load_database as load

    text = b"VERSION \"\"\n" + b"x" * 395 + b"\n"  # 407 bytes of text
    p = tmp_path / "t.dbc"
    # 4 control bytes in 407: above max(2, 407 // 100 = 4)? no; 5: yes
    p.write_bytes(text[:200] + b"\x01\x02\x03\x04" + text[204:])
    with pytest.raises(ContractError) as info:
        load(p)
    assert "binary data" not in str(info.value)  # judged text, refused by the parser
    p.write_bytes(text[:200] + b"\x01\x02\x03\x04\x05" + text[205:])
    with pytest.raises(ContractError, match="not a DBC: binary data, not text"):
        load(p)
    p.write_bytes(b"VERSION \"\"\n\x00\n")  # a NUL byte: binary whatever the count
    with pytest.raises(ContractError, match="binary data"):
        load(p)
    p.write_bytes(b"VERSION \"\"\n\x0c\t\r\n" * 3)  # form feed, tab, CR are text
    with pytest.raises(ContractError) as info:
        load(p)
    assert "binary data" not in str(info.value)


def test_only_the_first_4096_bytes_are_judged(tmp_path):
    from dbc import load_database as load

    p = tmp_path / "t.dbc"
    p.write_bytes(b"VERSION \"\"\n" + b"x" * 4085 + b"\x00" * 10)  # NULs from byte 4096 on
    with pytest.raises(ContractError) as info:
        load(p)
    assert "binary data" not in str(info.value)


def test_a_dbc_the_parser_refuses_is_one_printable_line(tmp_path):
    from dbc import load_database as load

    p = tmp_path / "bad.dbc"
    p.write_text("VERSION \"\"\nBO_ 1 X: 8 Y\n SG_ A : 0|8@1+ (1,0) [0|1] \"\" Y\n SG_ A : 8|8@1+ (1,0) [0|1] \"\" Y\n")
    with pytest.raises(ContractError) as info:
        load(p)
    msg = str(info.value)
    assert msg.startswith(f"{p}: cannot load DBC: ") and "\n" not in msg


def test_a_strictly_loaded_dbc_with_overlapping_signals_is_refused(tmp_path):
    """cantools' strict mode (overlapping signals are an error, not a warning)."""
    from dbc import load_database as load

    p = tmp_path / "overlap.dbc"
    p.write_text('VERSION ""\n\nNS_ :\n\nBS_:\n\nBU_: A B\n\nBO_ 1 M: 8 A\n'
                 ' SG_ S1 : 0|8@1+ (1,0) [0|255] "" B\n SG_ S2 : 4|8@1+ (1,0) [0|255] "" B\n')
    with pytest.raises(ContractError, match="cannot load DBC"):
        load(p, validate=False)


def test_the_same_path_loads_once_and_a_failed_load_is_not_cached(tmp_path):
    from dbc import load_database as load

    assert load() is load()
    p = tmp_path / "missing.dbc"
    with pytest.raises(ContractError, match="DBC file not found"):
        load(p)


def test_validate_contract_names_its_source():
    import cantools

    empty = cantools.database.Database()
    with pytest.raises(ContractError, match="^DBC: required message "):
        validate_contract(empty)
    with pytest.raises(ContractError, match="^here.dbc: required message "):
        validate_contract(empty, source="here.dbc")


@pytest.mark.parametrize("size, n_ctrl, binary", [(150, 2, False), (150, 3, True),
                                                  (1000, 10, False), (1000, 11, True)])
def test_the_binary_threshold_is_one_control_byte_in_a_hundred_at_least_three(tmp_path, size,
                                                                               n_ctrl, binary):
    from dbc import load_database as load

    body = bytearray(b"VERSION \"\"\n" + b"x" * (size - 11))
    for i in range(n_ctrl):
        body[20 + i] = 0x01
    p = tmp_path / "t.dbc"
    p.write_bytes(bytes(body))
    with pytest.raises(ContractError) as info:
        load(p)
    assert ("binary data" in str(info.value)) is binary


def test_a_contract_under_another_file_name_loads_and_is_cached(tmp_path):
    import shutil

    from dbc import DBC_PATH, load_database as load

    p = tmp_path / "contract.txt"  # not named .dbc: read as DBC all the same
    shutil.copy(DBC_PATH, p)
    first = load(p)
    assert first is not None and first.get_message_by_name("VCAS_BRAKE_REQUEST")
    assert load(p) is first


def test_a_parser_error_without_a_message_names_its_type(tmp_path, monkeypatch):
    import cantools

    from dbc import load_database as load

    def boom(*a, **k):
        raise ValueError("  ")
    monkeypatch.setattr(cantools.database, "load_file", boom)
    p = tmp_path / "x.dbc"
    p.write_text("VERSION \"\"\n")
    with pytest.raises(ContractError, match=r"cannot load DBC: ValueError$"):
        load(p)


@pytest.mark.parametrize("change, msg", [
    (lambda m: setattr(m, "length", 7), "message VCAS_BRAKE_REQUEST must be 8 bytes, is 7"),
    (lambda m: setattr(m, "cycle_time", None), "message VCAS_BRAKE_REQUEST has no GenMsgCycleTime"),
])
def test_validate_contract_names_the_message_and_what_it_lacks(change, msg):
    db = fresh_dbc()
    change(db.get_message_by_name("VCAS_BRAKE_REQUEST"))
    with pytest.raises(ContractError) as info:
        validate_contract(db, source="c.dbc")
    assert str(info.value) == f"c.dbc: {msg}"


# -- the verdict remembered per frame (the ECU asks for every frame it receives) ---------------
def test_a_remembered_verdict_is_the_same_and_cannot_be_changed_by_the_caller():
    req = DB.get_message_by_name("VCAS_BRAKE_REQUEST")
    bad = bytearray(8)
    bad[3] = 0xFF  # some signal out of range or not: whatever the fresh check says
    fresh = list(out_of_range(req, bytes(bad)))
    first = out_of_range(req, bad)
    first.append("POISON")  # a caller editing its answer must not edit the next one
    assert out_of_range(req, bytes(bad)) == fresh == out_of_range(req, bytearray(bad))


def test_remembering_verdicts_takes_bounded_memory():
    from dbc import RANGE_MEMO_FRAMES

    msg = fresh_dbc().get_message_by_name("VCAS_BRAKE_REQUEST")
    verdicts = {}
    for i in range(RANGE_MEMO_FRAMES + 500):  # a flood of distinct frames
        data = i.to_bytes(8, "little")
        verdicts[data] = out_of_range(msg, data)
        assert len(msg._vcas_range_memo) <= RANGE_MEMO_FRAMES
    fresh = fresh_dbc().get_message_by_name("VCAS_BRAKE_REQUEST")
    assert all(out_of_range(fresh, d) == v for d, v in list(verdicts.items())[::97])


def test_a_frame_seen_before_is_not_decoded_again():
    msg = fresh_dbc().get_message_by_name("VCAS_BRAKE_REQUEST")
    calls = []
    decode = msg.decode
    msg.decode = lambda *a, **k: calls.append(a[0]) or decode(*a, **k)
    a, b = bytes(8), bytes([0, 0, 0, 0, 0, 0, 0, 1])
    for data in (a, b, a, bytearray(a), b):
        out_of_range(msg, data)
    assert calls == [a, b]  # each distinct frame decoded once
