"""The ``orca-torch`` command line.

Each sub-command lives in the module that owns its work and registers itself through a
``register(subparsers)`` function. This file wires them together and imports only the
module of the command being run, so ``orca-torch --help`` imports no torch and an optional
extra that is not installed only breaks the commands that need it, with the install line.

Errors are one or two lines, without a traceback: exit code 2 for bad arguments (argparse's
and the ``ValueError`` / ``TypeError`` of a sub-command's own checks, raised as
:class:`~orca_torch.errors.UsageError`), 1 for failures while running. ``--debug`` (or
``ORCA_TORCH_DEBUG=1``) shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from orca_torch.errors import UsageError, missing_extra

__all__ = ["UsageError", "build_parser", "main"]

# sub-command -> (module defining ``register(subparsers)``, the line ``--help`` shows)
_SUBCOMMANDS = {
    "quickstart": ("orca_torch.quickstart",
                   "ORCA vs the baselines on synthetic trajectories (no simulator, a second)"),
    "demos": ("orca_torch.tasks.cli", "collect, misalign and show demonstrations"),
    "encoder": ("orca_torch.training.encoder",
                "train a frame encoder on a task's own frames"),
    "train": ("orca_torch.training.cli", "train an agent to imitate one demo"),
    "protocol": ("orca_torch.training.cli",
                 "sweep tasks x rewards x seeds and report the statistics"),
    "plot": ("orca_torch.plot", "training curves and reward heatmaps of runs"),
}


class _Parser(argparse.ArgumentParser):
    """argparse with a two-line error: the message, then where to read the usage."""

    def error(self, message: str):  # noqa: D401 - argparse's signature
        self.exit(2, f"{self.prog}: error: {message}\n(see '{self.prog} --help')\n")


def _command_of(argv: Sequence[str]) -> str | None:
    """The sub-command named in ``argv`` (its first word that is not an option)."""
    return next((a for a in argv if not a.startswith("-")), None)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The parser, with the full arguments of the command named in ``argv`` only.

    The other commands get a placeholder that lists them in ``--help``; with ``argv=None``
    every command's module is imported (the whole parser, as documentation tools want it).
    """
    parser = _Parser(
        prog="orca-torch",
        description="ORCA rewards for imitation from a single temporally misaligned demonstration.",
    )
    parser.add_argument("--debug", action="store_true",
                        help="show tracebacks on errors (also ORCA_TORCH_DEBUG=1)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    wanted = list(_SUBCOMMANDS) if argv is None else [_command_of(argv)]
    for name in wanted:  # the modules of the commands run first (one may register several)
        if name not in _SUBCOMMANDS or name in subparsers.choices:
            continue
        module_name, help_line = _SUBCOMMANDS[name]
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:  # an optional extra is missing: say which
            reason = missing_extra(err) or f"cannot import {module_name} ({err})"
            _placeholder(subparsers, name, help_line, reason)
            continue
        module.register(subparsers)
    for name, (_, help_line) in _SUBCOMMANDS.items():  # the others, listed in --help
        if name not in subparsers.choices:
            _placeholder(subparsers, name, help_line, None)
    return parser


def _placeholder(subparsers, name: str, help_line: str, unavailable: str | None) -> None:
    sub = subparsers.add_parser(name, help=help_line, add_help=unavailable is None)
    sub.add_argument("rest", nargs=argparse.REMAINDER, help=argparse.SUPPRESS)
    sub.set_defaults(_unavailable=unavailable or "internal error: command not loaded")


def _one_line(err: BaseException) -> str:
    text = str(err) if str(err) else type(err).__name__
    if isinstance(err, KeyError) and text.startswith(("'", '"')) and text.endswith(("'", '"')):
        text = text[1:-1]
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    debug = args.debug or os.environ.get("ORCA_TORCH_DEBUG", "") not in ("", "0")
    if getattr(args, "_unavailable", None):
        print(f"orca-torch {args.command}: error: '{args.command}' {args._unavailable}",
              file=sys.stderr)
        return 2
    if not hasattr(args, "func"):
        parser.print_help()
        return 0
    prog = f"orca-torch {args.command}"
    try:
        result = args.func(args)
    except UsageError as err:
        if debug:
            raise
        print(f"{prog}: error: {_one_line(err)}\n(see '{prog} --help')", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted", file=sys.stderr)
        return 130
    except Exception as err:
        if debug:
            raise
        extra = missing_extra(err)
        if extra is not None:
            print(f"{prog}: error: '{args.command}' {extra}", file=sys.stderr)
            return 2
        print(f"{prog}: {type(err).__name__}: {_one_line(err)}\n(rerun with --debug for the "
              f"traceback)", file=sys.stderr)
        return 1
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
