"""``vcas keys``: provision and inspect SecOC key files (:mod:`dbc.secoc`).

    vcas keys new --out-dir DIR [--key-id N] [--rotate-from FILE] [--rotation-window-h H]
    vcas keys show FILE

``new`` writes a matching pair, ``DIR/gateway.key`` (for the Jetson) and ``DIR/ecu.key`` (for the
brake ECU and the vehicle gateway), with mode 0600, from ``os.urandom``. It never overwrites a
file. With ``--rotate-from`` the new pair gets the next key id and keeps the old file's current
key as "previous", accepted by receivers for ``--rotation-window-h`` hours, so the nodes can be
updated one after the other without a gap. ``show`` prints a key file's ids, role, rotation
window and a fingerprint (first 8 hex digits of the CMAC of 16 zero bytes), never the key.
"""
from __future__ import annotations

import argparse
import os
import time
from pathlib import Path

from vcas.errors import UserError

__all__ = ["add_subparser", "fingerprint", "handler"]

PROG = "vcas keys"
ROLES = (("gateway", "gateway.key"), ("ecu", "ecu.key"))


def fingerprint(key: bytes) -> str:
    """Key check value: leading 8 hex digits of CMAC(key, 16 zero bytes); safe to print."""
    from dbc.secoc import cmac_aes128

    return cmac_aes128(key, bytes(16)).hex()[:8]


def _iso(t: float) -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(t))


def _new(args: argparse.Namespace) -> int:
    from dbc.secoc import KEY_ID_MAX, KeyFileError, KeyRing, SecOCKey, load_key_file, write_key_file

    out = Path(args.out_dir)
    if args.rotation_window_h is not None and not args.rotate_from:
        raise UserError("--rotation-window-h needs --rotate-from")
    window_h = 24.0 if args.rotation_window_h is None else args.rotation_window_h
    if not 0 < window_h <= 24 * 365:
        raise UserError(f"--rotation-window-h must lie in (0, 8760], got {window_h}")
    previous: tuple[SecOCKey, ...] = ()
    key_id = args.key_id
    if args.rotate_from:
        try:
            old = load_key_file(args.rotate_from)
        except KeyFileError as exc:
            raise UserError(str(exc)) from None
        until = time.time() + window_h * 3600.0
        previous = (SecOCKey(old.current.key_id, old.current.key, accept_until=until),)
        if key_id is None:
            key_id = (old.current.key_id + 1) % (KEY_ID_MAX + 1)
        if key_id == old.current.key_id:
            raise UserError(f"--key-id {key_id} is the id of the key being rotated out")
    key_id = 1 if key_id is None else key_id
    if not 0 <= key_id <= KEY_ID_MAX:
        raise UserError(f"--key-id must lie in 0..{KEY_ID_MAX} (the DBC's 4-bit KEY_ID)")
    for _, name in ROLES:  # check both before writing either
        if (out / name).exists():
            raise UserError(f"{out / name} exists; not overwriting a key file")
    try:
        out.mkdir(mode=0o700, parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"cannot create {out}: {exc.strerror}") from None
    key = os.urandom(16)
    for role, name in ROLES:
        try:
            write_key_file(out / name, KeyRing(SecOCKey(key_id, key), previous, role=role))
        except KeyFileError as exc:
            raise UserError(str(exc)) from None
        print(f"{PROG}: wrote {role} key {out / name} (key id {key_id}, fingerprint "
              f"{fingerprint(key)}, mode 0600)")
    for k in previous:
        print(f"{PROG}: previous key id {k.key_id} stays accepted until {_iso(k.accept_until)} "
              f"(rotation window {window_h:g} h)")
    print(f"{PROG}: install gateway.key on the Jetson and ecu.key on the brake ECU and the "
          f"vehicle gateway, then delete {out}")
    return 0


def _show(args: argparse.Namespace) -> int:
    from dbc.secoc import KeyFileError, load_key_file

    try:
        ring = load_key_file(args.file)
    except KeyFileError as exc:
        raise UserError(str(exc)) from None
    print(f"{args.file}: role {ring.role or '(none)'}, key id {ring.current.key_id}, "
          f"fingerprint {fingerprint(ring.current.key)}")
    now = time.time()
    for k in ring.previous:
        state = "accepted" if k.accept_until > now else "expired"
        print(f"  previous key id {k.key_id}, fingerprint {fingerprint(k.key)}: {state} until "
              f"{_iso(k.accept_until)}")
    return 0


def add_subparser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "keys", help="provision and inspect SecOC key files (gateway/ECU pair, rotation)",
        description="Provision and inspect the SecOC keys that authenticate brake requests, "
                    "vehicle dynamics and ECU status on the bus.")
    sub = p.add_subparsers(dest="keys_command", metavar="ACTION", required=True)
    n = sub.add_parser("new", help="write a new gateway/ECU key pair (mode 0600)",
                       description="Write DIR/gateway.key and DIR/ecu.key holding one new random "
                                   "AES-128 key; never overwrites.")
    n.add_argument("--out-dir", required=True, metavar="DIR",
                   help="directory for gateway.key and ecu.key (created with mode 0700)")
    n.add_argument("--key-id", type=int, default=None, metavar="N",
                   help="key id 0..15 sent in every authenticator frame (default 1, or the "
                        "rotated key's id + 1)")
    n.add_argument("--rotate-from", metavar="FILE", default=None,
                   help="current key file: its key stays accepted during the rotation window")
    n.add_argument("--rotation-window-h", type=float, default=None, metavar="H",
                   help="hours the rotated-out key stays accepted (default 24; needs "
                        "--rotate-from)")
    n.set_defaults(func=_new)
    s = sub.add_parser("show", help="print a key file's ids, role and fingerprints (not the key)",
                       description="Check a key file (permissions, format) and print its ids.")
    s.add_argument("file", metavar="FILE", help="key file written by vcas keys new")
    s.set_defaults(func=_show)
    return p


def handler(args: argparse.Namespace) -> int:
    return args.func(args)
