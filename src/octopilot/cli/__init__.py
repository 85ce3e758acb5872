"""The ``octopilot`` command line.

Each subcommand lives in its own module of this package and exposes ``register(subparsers)``,
which adds its parser and sets ``func`` (``args -> int`` exit code). Every
:class:`~octopilot.errors.OctopilotError` becomes one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import atexit
import importlib
import os
import sys
from collections.abc import Sequence
from typing import NoReturn

from ..errors import OctopilotError

__all__ = ["main", "console", "build_parser"]

# Subcommand modules, in the order `octopilot --help` lists them.
_COMMANDS = ("demo", "convert", "info", "check", "plan", "bench", "report", "fly", "explore",
             "sim")


#: commands whose process ends at once when they are done (see :func:`console`): they write
#: only through files they close themselves
_QUICK_EXIT = frozenset({"plan", "check", "info"})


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


def console() -> NoReturn:
    """The ``octopilot`` console script and ``python -m octopilot``: :func:`main`, made quick to
    start and to end.

    * numba's first kernel (compiled or loaded) imports ``numba.np.arraymath``, whose import
      probes for BLAS by importing ``scipy.linalg`` (0.15-0.22 s of a 1.3 s warm ``plan`` on
      this machine). Its only use of the answer is to let ``np.convolve``-like inner products
      call BLAS; octopilot's kernels have none, so here the probe is let fail (the module is
      imported with ``scipy.linalg.cython_blas`` hidden, then unhidden: ``np.dot`` in a kernel
      still finds BLAS, which it looks up on its own when it compiles).
    * A quick command (:data:`_QUICK_EXIT`) ends, after the exit handlers and a flush, without
      the interpreter's teardown of its modules (0.2 s after a ``plan``: numba's and LLVM's
      objects).
    """
    _import_arraymath_without_blas_probe()
    argv = sys.argv[1:]
    code = main(argv)
    if _command_of(argv) in _QUICK_EXIT:
        atexit._run_exitfuncs()
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(code)
    sys.exit(code)


def _import_arraymath_without_blas_probe() -> None:
    name = "scipy.linalg.cython_blas"
    if "numba.np.arraymath" in sys.modules or name in sys.modules:
        return
    sys.modules[name] = None  # type: ignore[assignment] - makes its import raise ImportError
    try:
        import numba.np.arraymath  # noqa: F401
    finally:
        if sys.modules.get(name, 0) is None:
            del sys.modules[name]


def _command_of(argv: Sequence[str]) -> str | None:
    return next((a for a in argv if not a.startswith("-")), None)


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
