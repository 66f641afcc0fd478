"""The ``orca-torch`` command line.

Each sub-command lives in the module that owns its work and registers itself through a
``register(subparsers)`` function; this file only wires them together, importing each one
lazily so that ``orca-torch --help`` stays fast and an optional extra that is not installed
only breaks the sub-command that needs it.

Errors are one or two lines, without a traceback: exit code 2 for bad arguments (argparse's
and the ``ValueError`` / ``TypeError`` of a sub-command's own checks, raised as
:class:`UsageError`), 1 for failures while running. ``--debug`` (or ``ORCA_TORCH_DEBUG=1``)
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

__all__ = ["UsageError", "build_parser", "main"]

# sub-command name -> module defining ``register(subparsers)``
_SUBCOMMANDS = {
    "quickstart": "orca_torch.quickstart",
    "demos": "orca_torch.tasks.cli",
    "train": "orca_torch.training.cli",
    "plot": "orca_torch.plot",
}


class UsageError(Exception):
    """Bad arguments found after parsing (exit code 2)."""


class _Parser(argparse.ArgumentParser):
    """argparse with a two-line error: the message, then where to read the usage."""

    def error(self, message: str):  # noqa: D401 - argparse's signature
        self.exit(2, f"{self.prog}: error: {message}\n(see '{self.prog} --help')\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="orca-torch",
        description="ORCA rewards for imitation from a single temporally misaligned demonstration.",
    )
    parser.add_argument("--debug", action="store_true",
                        help="show tracebacks on errors (also ORCA_TORCH_DEBUG=1)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name, module_name in _SUBCOMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:  # an optional extra is missing: keep the rest usable
            sub = subparsers.add_parser(name, help=f"(unavailable: {err})")
            sub.set_defaults(_unavailable=str(err))
            continue
        module.register(subparsers)
    return parser


def _one_line(err: BaseException) -> str:
    text = str(err) if str(err) else type(err).__name__
    if isinstance(err, KeyError) and text.startswith(("'", '"')) and text.endswith(("'", '"')):
        text = text[1:-1]
    return " ".join(text.split())


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    debug = args.debug or os.environ.get("ORCA_TORCH_DEBUG", "") not in ("", "0")
    if getattr(args, "_unavailable", None):
        parser.error(f"'{args.command}' cannot run here: {args._unavailable}")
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
        print(f"{prog}: {type(err).__name__}: {_one_line(err)}\n(rerun with --debug for the "
              f"traceback)", file=sys.stderr)
        return 1
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
