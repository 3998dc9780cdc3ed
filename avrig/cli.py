"""``avrig`` entry point.

Each sub-command lives in its own module under ``avrig.commands`` with two functions:
``add_arguments(parser)`` and ``run(args) -> int``. The list below is the whole registry:
explicit, in the order the commands appear in ``avrig --help``. Command modules keep their
imports light at module level (heavy libraries are imported inside ``run``), so ``--help``
stays fast.

:func:`main` is the one boundary between the commands and the operator: our own errors
(``capture.errors.AvrigError``) and the operating system's (a missing file, a folder where a
file was wanted, no permission, a full disk) become one line, ``avrig COMMAND: what
happened. What to do next.``, and exit code 2; a closed pipe (``avrig inspect TAKE | head``)
ends quietly as Unix tools do; Ctrl-C is exit code 130. Any other exception is a bug of
avrig and keeps its traceback. A warning (a truncated take read up to its last complete
chunk) is one line too: ``avrig COMMAND: warning: ...``.
"""

from __future__ import annotations

import argparse
import errno
import importlib
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any, NoReturn

from capture.errors import AvrigError, one_line

# (command, module under avrig.commands, one-line help)
COMMANDS: tuple[tuple[str, str, str], ...] = (
    ("devices", "devices", "list OAK cameras, webcams, audio inputs and the simulator"),
    ("sim", "sim", "simulator tools: snapshot pictures, the default config"),
    ("record", "record", "record a take (RGB, depth, audio) into an MCAP file"),
    ("inspect", "inspect", "show a take's streams, gaps, drops, clocks and coverage"),
    ("export", "export", "export a take as an MP4 with the audio aligned"),
    ("recover", "recover", "rewrite a take that lost its end as a proper file"),
    ("enroll", "enroll", "enroll a subject: record the enrollment, build their rig"),
    ("label", "label", "label takes with blendshapes, head pose and landmarks"),
    ("dataset", "dataset", "build training shards from takes and their labels"),
    ("train", "train", "train the audiovisual network (modality dropout)"),
    ("eval", "eval", "evaluate a run on held-out subjects"),
    ("experiment", "experiment", "the paper's experiment on a simulated corpus"),
    ("live", "live", "run the model live: preview page, VMC, Live Link Face, CSV"),
    ("replay", "replay", "play a recorded take through the live path"),
    ("animate", "animate", "animate a video or sound file: CSV, JSON lines, labels, MP4"),
    ("demo", "demo", "the whole rig end to end on the simulator (no hardware needed)"),
)

EXIT_ERROR = 2
EXIT_INTERRUPTED = 130
EXIT_BROKEN_PIPE = 141  # 128 + SIGPIPE, what a shell reports for `yes | head`

# The next step for an OS error on a path the operator gave, by errno.
_OS_HINTS = {
    errno.ENOENT: "Check the path (`ls` it), or create what is missing.",
    errno.EISDIR: "Give a file, not a folder.",
    errno.ENOTDIR: "A part of the path is a file, not a folder: check the path.",
    errno.EACCES: "Check the file's permissions (`ls -l`), or choose another path.",
    errno.EPERM: "Check the file's permissions (`ls -l`), or choose another path.",
    errno.ENOSPC: "Free some disk space (`df -h`), or write to another disk.",
    errno.EROFS: "The file system is read-only: write somewhere else.",
    errno.EEXIST: "Remove it or choose another path.",
    errno.EADDRINUSE: "Another program uses that port: choose another one (0: any free port).",
}


class _Parser(argparse.ArgumentParser):
    """argparse, but an error raises :class:`_UsageError` instead of exiting, so ``main``
    returns the exit code (tests call ``main`` in-process)."""

    def error(self, message: str) -> NoReturn:
        raise _UsageError(self, message)


class _UsageError(Exception):
    def __init__(self, parser: argparse.ArgumentParser, message: str) -> None:
        super().__init__(message)
        self.parser = parser
        self.message = message


def build_parser() -> argparse.ArgumentParser:
    from avrig import __version__

    parser = _Parser(
        prog="avrig",
        description="Studio rig for performance-driven audiovisual 3D talking faces.",
    )
    parser.add_argument("--version", action="version", version=f"avrig {__version__}")
    parser.add_argument("-v", "--verbose", action="store_true", help="log more detail")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    sub.required = True
    for name, module, help_text in COMMANDS:
        mod = importlib.import_module(f"avrig.commands.{module}")
        p = sub.add_parser(name, help=help_text, description=(mod.__doc__ or help_text).strip())
        mod.add_arguments(p)
        p.set_defaults(_run=mod.run)
        _remember_parsers(p)
    return parser


def _remember_parsers(parser: argparse.ArgumentParser) -> None:
    """Each (sub-)sub-command parser stores itself as ``args._parser``: the deepest one given
    wins, and its usage is the one an unknown option is reported with."""
    parser.set_defaults(_parser=parser)
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for sub in action.choices.values():
                _remember_parsers(sub)


def _deepest_parser(parser: argparse.ArgumentParser, args: argparse.Namespace) -> Any:
    """The parser of the (sub-)sub-command that was given: its usage is the one to show."""
    return getattr(args, "_parser", parser)


def os_error_line(e: OSError) -> str:
    """An OS error as one sentence with the path it concerns and the next step."""
    what = e.strerror or str(e)
    where = f" {e.filename}" if e.filename is not None else ""
    if e.filename2 is not None:
        where += f" -> {e.filename2}"
    hint = _OS_HINTS.get(e.errno or 0, "")
    return one_line(f"{what}:{where}" if where else what, hint or None)


def _parse(parser: argparse.ArgumentParser, argv: list[str] | None) -> argparse.Namespace:
    """Parse, with unknown options reported against the sub-command's usage, not avrig's."""
    args, extras = parser.parse_known_args(argv)
    if extras:
        _deepest_parser(parser, args).error(f"unrecognized arguments: {' '.join(extras)}")
    return args


def _silence_stdout() -> None:
    # The reader went away (`| head`): further writes, and the interpreter's flush at exit,
    # must not raise again (Python's documented recipe for SIGPIPE).
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # stdout is not a real file (tests capture it)
        pass


@contextmanager
def _one_line_warnings(name: str) -> Iterator[None]:
    """Warnings as ``avrig COMMAND: warning: ...`` on one line, not Python's two (the
    source file and line, then the line of code that warned), while the command runs."""
    import warnings

    def fmt(message: Warning | str, *_: object, **__: object) -> str:
        return f"{name}: warning: {one_line(str(message))}\n"

    saved = warnings.formatwarning
    warnings.formatwarning = fmt
    try:
        yield
    finally:
        warnings.formatwarning = saved


def main(argv: list[str] | None = None) -> int:
    # depthai looks up a telemetry host at import unless told not to; avrig never phones home.
    os.environ.setdefault("DEPTHAI_TELEMETRY", "0")
    import logging

    parser = build_parser()
    try:
        args = _parse(parser, argv)
    except _UsageError as e:
        e.parser.print_usage(sys.stderr)
        print(f"{e.parser.prog}: error: {e.message}", file=sys.stderr)
        return EXIT_ERROR
    except SystemExit as e:  # --help, --version
        return int(e.code or 0) if not isinstance(e.code, str) else EXIT_ERROR
    logging.basicConfig(
        level=logging.DEBUG if args.verbose else logging.INFO,
        format="%(levelname)s %(name)s: %(message)s",
    )
    name = f"avrig {args.command}"
    try:
        with _one_line_warnings(name):
            code = int(args._run(args) or 0)
            sys.stdout.flush()  # a closed pipe shows here, not in the interpreter's exit
        return code
    except BrokenPipeError:
        _silence_stdout()
        return EXIT_BROKEN_PIPE
    except AvrigError as e:
        print(f"{name}: {one_line(e.message, e.hint)}", file=sys.stderr)
        return EXIT_ERROR
    except OSError as e:
        print(f"{name}: {os_error_line(e)}", file=sys.stderr)
        return EXIT_ERROR
    except KeyboardInterrupt:
        print(f"{name}: interrupted.", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":
    sys.exit(main())
