"""The ``octopilot`` command line.

Each subcommand lives in its own module of this package and exposes ``register(subparsers)``,
which adds its parser and sets ``func`` (``args -> int`` exit code). Every
:class:`~octopilot.errors.OctopilotError` becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import NoReturn

from ..errors import OctopilotError

__all__ = ["main", "build_parser"]

# Subcommand modules, in the order `octopilot --help` lists them.
_COMMANDS = ("demo", "convert", "info", "check", "plan", "bench", "report", "fly", "explore",
             "sim")


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:  # one line, exit 2, like every other bad input
        self.exit(2, f"octopilot: error: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    from .. import __version__

    parser = _Parser(prog="octopilot", description="Collision-free UAV paths on OctoMaps.")
    parser.add_argument("--version", action="version", version=f"octopilot {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in _COMMANDS:
        importlib.import_module(f"{__name__}.{name}").register(sub)
    return parser


def _glue_negative_values(argv: list[str]) -> list[str]:
    """``--bounds -20,20,...`` would read as an unknown option: glue it to ``--bounds=-20,...``.

    argparse takes any token starting with ``-`` for an option; coordinates often do.
    """
    out: list[str] = []
    i = 0
    while i < len(argv):
        tok = argv[i]
        nxt = argv[i + 1] if i + 1 < len(argv) else None
        if (tok.startswith("--") and "=" not in tok and nxt is not None and nxt.startswith("-")
                and len(nxt) > 1 and (nxt[1].isdigit() or nxt[1] == ".")):
            out.append(f"{tok}={nxt}")
            i += 2
            continue
        out.append(tok)
        i += 1
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(_glue_negative_values(list(sys.argv[1:] if argv is None else argv)))
    if not getattr(args, "func", None):
        parser.print_help(sys.stderr)
        return 2
    try:
        return int(args.func(args) or 0)
    except OctopilotError as exc:
        print(f"octopilot: error: {exc}", file=sys.stderr)
        return 2
    except OSError as exc:  # a file system refusal not anticipated by a command
        where = f": {exc.filename}" if exc.filename else ""
        print(f"octopilot: error: {exc.strerror or exc}{where}", file=sys.stderr)
        return 2
    except MemoryError:
        print("octopilot: error: out of memory (use smaller bounds, a coarser resolution or "
              "fewer runs)", file=sys.stderr)
        return 2
    except UnicodeDecodeError as exc:
        print(f"octopilot: error: a file that should be text is not UTF-8 ({exc.reason})",
              file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("octopilot: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:
        return 0
