"""The ``pvbench`` command line.

Sub-commands are registered in :data:`pvbench.commands.COMMANDS` and imported
only when used. A :class:`~pvbench.errors.PvbenchError` is printed as a single
line ``pvbench <cmd>: error: ...`` with exit status 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from pvbench import __version__
from pvbench.commands import COMMANDS
from pvbench.errors import PvbenchError


def build_parser(argv: Sequence[str] = ()) -> argparse.ArgumentParser:
    """The parser of ``pvbench``; only the command named in ``argv`` (the
    arguments after the program name) declares its own arguments."""
    parser = argparse.ArgumentParser(
        prog="pvbench",
        description="Synthetic data and benchmarks for PVNet-style 6D pose estimation.",
    )
    parser.add_argument("--version", action="version", version=f"pvbench {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    # The command is the first token that is not an option; only its module is
    # imported to declare its arguments, so `pvbench --help` stays fast.
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        if name == chosen:
            importlib.import_module(module).add_arguments(p)
        p.set_defaults(_module=module)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run ``pvbench`` on ``argv`` (default: ``sys.argv[1:]``); the exit status."""
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    args._argv = argv  # the command line as given (`train --ddp N` relaunches it under torchrun)
    if isinstance(getattr(args, "backend", None), str):  # a command that renders: its GL probe overlaps the imports
        from pvbench.render.backends import prefetch

        prefetch(args.backend)
    module = importlib.import_module(args._module)
    try:
        return int(module.run(args) or 0)
    except PvbenchError as exc:
        print(f"pvbench {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into `head` and the like
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        print(f"pvbench {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
