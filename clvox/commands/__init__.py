"""The ``clvox`` command-line tool, built on the public API.

Each subcommand is a module of this package with ``register(subparsers)``, which adds its parser
and sets ``run(args) -> int`` as its default. Errors about input print one line
(``clvox <command>: <reason>``; a bad option ``clvox <command>: error: argument ...``) and exit
with status 2; other failures exit with status 1. Warnings (a reader's about an odd file, say)
print one line each, ``clvox: warning: <message>``, without Python's source line.
"""
from __future__ import annotations

import argparse
import importlib
import sys
import warnings

from ..errors import ClvoxError, InputError

SUBCOMMANDS = ["info", "prep", "preview", "render", "compare-gl", "view"]

DESCRIPTION = """\
clvox voxelizes yarn-level cloth with OpenCL (paper: sparse GPU voxelization of yarn-level cloth).
It reads yarn centerlines, sweeps a twisted cross-section slice along each yarn, and writes
a page-table sparse voxel grid for Mitsuba 3, or a quick Kajiya-Kay preview image.

Run `clvox <command> --help` for each command's options."""


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (the usage is in ``--help``); subcommand parsers inherit it."""

    def error(self, message: str):
        self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def show_warning(message, category, filename, lineno, file=None, line=None) -> None:
    """``warnings.showwarning`` of the command-line tool: ``clvox: warning: <message>``, one line."""
    stream = file if file is not None else sys.stderr
    clear = "\r\033[K" if getattr(stream, "isatty", lambda: False)() else ""  # off a progress bar's line
    stream.write(f"{clear}clvox: warning: {' '.join(str(message).split())}\n")
    stream.flush()


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="clvox", description=DESCRIPTION, formatter_class=argparse.RawDescriptionHelpFormatter)
    from .. import __version__

    parser.add_argument("--version", action="version", version=f"clvox {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="<command>")
    for name in SUBCOMMANDS:
        importlib.import_module(f".{name.replace('-', '_')}", __name__).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "run", None):
        parser.print_help()
        return 2
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("default")
            warnings.showwarning = show_warning
            return int(args.run(args) or 0)
    except InputError as exc:
        print(f"clvox {args.command}: {exc}", file=sys.stderr)
        return 2
    except ClvoxError as exc:
        print(f"clvox {args.command}: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"clvox {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
