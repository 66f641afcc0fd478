"""The ``orca-torch`` command line.

Each sub-command lives in the module that owns its work and registers itself through a
``register(subparsers)`` function; this file only wires them together, importing each one
lazily so that ``orca-torch --help`` stays fast and an optional extra that is not installed
only breaks the sub-command that needs it.
"""

from __future__ import annotations

import argparse
import importlib
import sys

# sub-command name -> module defining ``register(subparsers)``
_SUBCOMMANDS = {
    "quickstart": "orca_torch.quickstart",
    "demos": "orca_torch.tasks.cli",
    "train": "orca_torch.training.cli",
    "plot": "orca_torch.plot",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="orca-torch",
        description="ORCA rewards for imitation from a single temporally misaligned demonstration.",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, module_name in _SUBCOMMANDS.items():
        try:
            module = importlib.import_module(module_name)
        except ImportError as err:  # an optional extra is missing: keep the rest usable
            sub = subparsers.add_parser(name, help=f"(unavailable: {err})")
            sub.set_defaults(_unavailable=str(err))
            continue
        module.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if getattr(args, "_unavailable", None):
        parser.error(f"'{args.command}' cannot run here: {args._unavailable}")
    if not hasattr(args, "func"):
        parser.print_help()
        return 0
    result = args.func(args)
    return int(result or 0)


if __name__ == "__main__":
    sys.exit(main())
