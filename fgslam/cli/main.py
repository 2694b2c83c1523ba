"""``fgslam`` entry point: sub-commands, logging, and the mapping of errors to one line and exit code 2."""

from __future__ import annotations

import argparse
import importlib
import logging
import signal
import sys

from fgslam import __version__
from fgslam.errors import FgslamError

#: sub-command modules of :mod:`fgslam.cli`; each has ``add_parser(subparsers)`` and ``run(args) -> int``
COMMANDS = ("simulate", "chirps", "info", "validate", "detect", "run", "import_util", "compare", "sweep", "bench",
            "online")

EXIT_USER_ERROR = 2
log = logging.getLogger("fgslam")


class _Parser(argparse.ArgumentParser):
    """Argument errors as one line (and exit code 2), pointing to ``--help`` instead of printing usage."""

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="fgslam",
        description="Acoustic SLAM: map loudspeakers and track one microphone from chirp arrival times.",
        epilog="Run 'fgslam COMMAND --help' for the options of a command. Units are SI (m, s, Hz) unless named.")
    parser.add_argument("--version", action="version", version=f"fgslam {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("-q", "--quiet", action="store_true", help="only warnings and errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in COMMANDS:
        try:
            module = importlib.import_module(f"fgslam.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name == f"fgslam.cli.{name}":
                continue  # command not part of this build
            raise
        module.add_parser(sub)
    for command in sub.choices.values():  # also after the command: 'fgslam run DS -q'
        command.add_argument("-v", "--verbose", action="count", default=argparse.SUPPRESS,
                             help="more log output (-vv for debug)")
        command.add_argument("-q", "--quiet", action="store_true", default=argparse.SUPPRESS,
                             help="only warnings and errors")
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    level = logging.WARNING if args.quiet else (logging.DEBUG if args.verbose > 1 else logging.INFO)
    logging.basicConfig(level=level, format="%(message)s" if args.verbose == 0 else "%(levelname)s %(name)s: %(message)s")
    # a process manager's SIGTERM ends a run as Ctrl-C does: no half-written results folder, and the online
    # mode writes what it has
    previous = signal.getsignal(signal.SIGTERM)
    try:
        signal.signal(signal.SIGTERM, _interrupt)
        handled = True
    except ValueError:  # not the main thread (main() called from a worker): signals left alone
        handled = False
    try:
        return int(args.func(args) or 0)
    except FgslamError as exc:
        print(f"fgslam {args.command}: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except OSError as exc:  # a path the system refused (an output folder that is a file, no permission, ...)
        where = " -> ".join(str(f) for f in (exc.filename, exc.filename2) if f is not None)
        print(f"fgslam {args.command}: error: {where + ': ' if where else ''}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print(f"fgslam {args.command}: interrupted", file=sys.stderr)
        return 130
    finally:
        if handled:
            signal.signal(signal.SIGTERM, previous if previous is not None else signal.SIG_DFL)


def _interrupt(signum, frame) -> None:
    """SIGTERM handled by whatever handles SIGINT now (the online mode: stop between two blocks)."""
    handler = signal.getsignal(signal.SIGINT)
    if callable(handler):
        handler(signal.SIGINT, frame)
    else:
        raise KeyboardInterrupt


if __name__ == "__main__":
    sys.exit(main())
