"""The ``geoscaffold`` command line tool.

Subcommands (one module each, imported lazily so ``geoscaffold --help`` stays fast and lerobot is only
imported by the subcommands that need it):

- ``demo``   pi0.5 unpruned vs GeoScaffold vs FastV: latency per stage, action difference, coverage radius,
  kept-token pictures and a JSON of every number.
- ``radius`` coverage radius of every preset over a range of pruning ratios (table + plot).
- ``viz``    kept-token layouts of chosen presets at one ratio, on a grid or over image files.

Errors the user can fix (bad arguments, missing files, wrong checkpoints) are raised as
:class:`CLIError` and printed as one line ``geoscaffold: error: ...`` with exit code 2.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys

from geoscaffold_kernels.cli._common import CLIError

__all__ = ["CLIError", "build_parser", "main"]

# name -> (module, one-line help). Each module defines ``add_arguments(parser)`` and ``run(args) -> int``.
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "demo": (
        "demo",
        "run pi0.5 unpruned, with GeoScaffold and with FastV; print latency, action difference, coverage",
    ),
    "radius": ("radius", "coverage radius of every preset over pruning ratios (table + PNG plot)"),
    "viz": ("viz", "pictures of the kept tokens of chosen presets at one ratio"),
}


class _Parser(argparse.ArgumentParser):
    """ArgumentParser whose errors are one line (no usage dump) and go through :class:`CLIError`."""

    def error(self, message: str):
        raise CLIError(f"{message} (see '{self.prog} --help')", prog=self.prog)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="geoscaffold",
        description="GeoScaffold visual-token pruning for VLA policies: demos and pictures.",
        epilog="Run 'geoscaffold <command> --help' for the options of each command.",
    )
    from geoscaffold_kernels.cli._common import package_version

    parser.add_argument("-q", "--quiet", action="store_true", help="no progress bars")
    parser.add_argument("--version", action="version", version=f"geoscaffold-kernels {package_version()}")
    sub = parser.add_subparsers(dest="command", metavar="<command>", parser_class=_Parser)
    for name, (module, help_) in SUBCOMMANDS.items():
        mod = importlib.import_module(f"geoscaffold_kernels.cli.{module}")
        p = sub.add_parser(
            name,
            help=help_,
            description=(mod.__doc__ or help_).strip(),
            formatter_class=argparse.RawDescriptionHelpFormatter,
        )
        mod.add_arguments(p)
        p.add_argument(
            "-q", "--quiet", action="store_true", default=argparse.SUPPRESS, help="no progress bars"
        )
        p.set_defaults(_run=mod.run)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``geoscaffold`` console script. Returns the process exit code."""
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        args._argv = list(sys.argv[1:] if argv is None else argv)
        if getattr(args, "_run", None) is None:
            parser.print_help()
            return 2
        from geoscaffold_kernels.cli.progress import set_enabled

        set_enabled(not args.quiet)
        return int(args._run(args) or 0)
    except CLIError as e:
        print(f"{e.prog}: error: {e}", file=sys.stderr)
        return 2
    except BrokenPipeError:  # output piped into head & co.
        with contextlib.suppress(OSError):
            sys.stdout = open(os.devnull, "w")  # noqa: SIM115 - silences the flush at exit
        return 0
    except KeyboardInterrupt:
        print("geoscaffold: interrupted", file=sys.stderr)
        return 130
