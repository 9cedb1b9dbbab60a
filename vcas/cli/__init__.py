"""The ``vcas`` command line. Each subcommand lives in its own module with ``add_subparser``.

User mistakes (:class:`vcas.errors.UserError`, a bus that will not open, a missing file) are
printed as one line ``vcas <command>: error: ...`` with a non-zero exit status, never a traceback.
A reader that goes away (``vcas config show | head -2``) ends every command quietly, exit 0.
"""
from __future__ import annotations

import argparse
import importlib
import os
import sys

from vcas import __version__
from vcas.errors import UserError

#: subcommand -> module defining ``add_subparser(subparsers)``; imported lazily per command.
COMMANDS: dict[str, str] = {
    "run": "vcas.cli.run",
    "brakelight": "vcas.cli.brakelight",
    "ecu": "vcas.cli.ecu",
    "doctor": "vcas.cli.doctor",
    "hil": "vcas.cli.hil",
    "trace": "vcas.cli.trace",
    "config": "vcas.cli.config",
    "keys": "vcas.cli.keys",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="vcas",
        description="V-CAS: real-time vehicle anti-collision system (perception, actuation, HIL).",
    )
    parser.add_argument("--version", action="version", version=f"vcas {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module in COMMANDS.items():
        try:
            mod = importlib.import_module(module)
        except ModuleNotFoundError as exc:
            if exc.name == module:  # subcommand not installed in this build
                continue
            raise
        mod.add_subparser(sub)
    return parser


def _one_line(exc: BaseException) -> str:
    text = str(exc).strip() or type(exc).__name__
    return text.splitlines()[0]


def _stdout_gone() -> int:
    """The reader of stdout went away (``| head``): nothing more can be said, and Python's own
    flush at exit must not fail either, so stdout is pointed at /dev/null. Exit 0, as ``yes |
    head`` in a ``set -o pipefail`` script would want from a command whose output was enough."""
    try:
        fd = sys.stdout.fileno()
    except (AttributeError, OSError, ValueError):  # replaced stdout (tests): nothing to redirect
        return 0
    devnull = os.open(os.devnull, os.O_WRONLY)
    os.dup2(devnull, fd)
    os.close(devnull)
    return 0


def main(argv: list[str] | None = None) -> int:
    try:
        rc = _run(argv)
        sys.stdout.flush()  # here, not at interpreter exit: a reader gone must be caught
        return rc
    except BrokenPipeError:
        return _stdout_gone()
    except SystemExit:  # --help, --version, usage errors: their text is still buffered
        try:
            sys.stdout.flush()
        except BrokenPipeError:
            _stdout_gone()
        raise


def _run(argv: list[str] | None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    prog = f"vcas {args.command}"
    try:
        rc = args.func(args)
    except (BrokenPipeError, SystemExit):
        raise
    except KeyboardInterrupt:
        return 130
    except UserError as exc:
        print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
        return exc.exit_code
    except (FileNotFoundError, PermissionError, IsADirectoryError) as exc:
        name = getattr(exc, "filename", None)
        msg = f"{exc.strerror}: {name}" if name else _one_line(exc)
        print(f"{prog}: error: {msg}", file=sys.stderr)
        return 2
    except Exception as exc:
        # a DBC that does not load or breaks the contract ([can] dbc_path): the user's file.
        # Only a loaded dbc package can have raised one, so look it up instead of importing it.
        contract = sys.modules.get("dbc")
        if contract is not None and isinstance(exc, contract.ContractError):
            print(f"{prog}: error: {_one_line(exc)}", file=sys.stderr)
            return 2
        raise
    return int(rc or 0)


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
