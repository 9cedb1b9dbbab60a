"""`vcas keys new/show` and the `vcas doctor` SecOC key check."""
from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from actuation.can_requester import CanConfig
from dbc.secoc import load_key_file
from vcas.cli import main
from vcas.cli.doctor import check_secoc_key, run_checks

REPO = Path(__file__).resolve().parents[1]


def test_new_writes_a_matching_pair_readable_by_the_owner_only(tmp_path, capsys):
    out = tmp_path / "keys"
    assert main(["keys", "new", "--out-dir", str(out)]) == 0
    gw, ecu = load_key_file(out / "gateway.key"), load_key_file(out / "ecu.key")
    assert gw.current == ecu.current and gw.current.key_id == 1
    assert (gw.role, ecu.role) == ("gateway", "ecu")
    for name in ("gateway.key", "ecu.key"):
        assert (out / name).stat().st_mode & 0o777 == 0o600
    assert out.stat().st_mode & 0o777 == 0o700
    text = capsys.readouterr().out
    assert gw.current.key.hex() not in text and "fingerprint" in text
    # a second pair never overwrites the first
    assert main(["keys", "new", "--out-dir", str(out)]) == 2
    assert "exists; not overwriting" in capsys.readouterr().err
    assert load_key_file(out / "gateway.key") == gw


def test_two_pairs_have_different_keys(tmp_path):
    main(["keys", "new", "--out-dir", str(tmp_path / "a")])
    main(["keys", "new", "--out-dir", str(tmp_path / "b")])
    assert load_key_file(tmp_path / "a" / "ecu.key").current.key != \
        load_key_file(tmp_path / "b" / "ecu.key").current.key


def test_rotation_keeps_the_old_key_for_the_window(tmp_path, capsys):
    main(["keys", "new", "--out-dir", str(tmp_path / "old"), "--key-id", "15"])
    old = load_key_file(tmp_path / "old" / "ecu.key")
    before = time.time()
    assert main(["keys", "new", "--out-dir", str(tmp_path / "new"), "--rotate-from",
                 str(tmp_path / "old" / "gateway.key"), "--rotation-window-h", "2"]) == 0
    new = load_key_file(tmp_path / "new" / "ecu.key")
    assert new.current.key_id == 0  # 15 + 1 wraps within the 4-bit KEY_ID
    (prev,) = new.previous
    assert prev.key == old.current.key and prev.key_id == 15
    assert before + 7200 - 2 <= prev.accept_until <= time.time() + 7200
    assert set(new.accepted(before + 3600)) == {0, 15}
    assert set(new.accepted(before + 7300)) == {0}
    assert "stays accepted until" in capsys.readouterr().out


@pytest.mark.parametrize("argv, message", [
    (["--key-id", "16"], "--key-id must lie in 0..15"),
    (["--rotation-window-h", "3"], "--rotation-window-h needs --rotate-from"),
    (["--rotate-from", "/nonexistent/x.key"], "SecOC key file not found"),
])
def test_bad_arguments_are_one_line(tmp_path, capsys, argv, message):
    assert main(["keys", "new", "--out-dir", str(tmp_path / "k"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1 and err.startswith("vcas keys: error:")
    assert not (tmp_path / "k" / "gateway.key").exists()


def test_show_refuses_a_world_readable_key_in_one_line(tmp_path):
    main(["keys", "new", "--out-dir", str(tmp_path)])
    key = tmp_path / "ecu.key"
    key.chmod(0o644)
    r = subprocess.run([sys.executable, "-c", "import sys; from vcas.cli import main; sys.exit(main())",
                        "keys", "show", str(key)],
                       capture_output=True, text=True, timeout=60, cwd=REPO,
                       env=dict(os.environ, PYTHONPATH=str(REPO)))
    assert r.returncode == 2 and r.stdout == ""
    assert r.stderr.strip().splitlines() == [
        f"vcas keys: error: SecOC key file {key} is accessible by group or others (mode 0644); "
        f"run: chmod 600 {key}"]


def test_show_prints_ids_not_the_key(tmp_path, capsys):
    main(["keys", "new", "--out-dir", str(tmp_path)])
    capsys.readouterr()
    assert main(["keys", "show", str(tmp_path / "gateway.key")]) == 0
    out = capsys.readouterr().out
    assert "role gateway, key id 1, fingerprint" in out
    assert load_key_file(tmp_path / "gateway.key").current.key.hex() not in out


# -- doctor ------------------------------------------------------------------------------------
def test_doctor_fails_on_a_world_readable_key_and_passes_on_0600(tmp_path):
    main(["keys", "new", "--out-dir", str(tmp_path)])
    key = tmp_path / "gateway.key"
    cfg = CanConfig(secoc=True, secoc_key_file=str(key))
    assert check_secoc_key(cfg).status == "OK"
    key.chmod(0o604)
    r = check_secoc_key(cfg)
    assert r.status == "FAIL" and "accessible by group or others" in r.detail
    assert "chmod 600" in r.detail and "vcas keys new" in r.fix
    assert check_secoc_key(CanConfig()).status == "SKIP"


def test_doctor_run_reports_the_key_check(tmp_path):
    main(["keys", "new", "--out-dir", str(tmp_path)])
    key = tmp_path / "gateway.key"
    key.chmod(0o644)
    conf = tmp_path / "vcas.toml"
    conf.write_text(f'[can]\nsecoc = true\nsecoc_key_file = "{key}"\n')
    (res,) = [r for r in run_checks(str(conf)) if r.name == "secoc"]
    assert res.status == "FAIL" and str(key) in res.detail


def test_secoc_on_without_a_key_file_is_a_config_error():
    with pytest.raises(ValueError, match="secoc = true needs secoc_key_file"):
        CanConfig(secoc=True)
