"""The ``needlenav`` command: parsing, progress, exit codes — nothing else.

Each subcommand lives in its own module ``needlenav.commands.<name>`` and provides
``register(subparsers)``, which adds its parser and sets ``func(args) -> int``. The
commands are the explicit list :data:`COMMANDS` below (in ``--help`` order): a reader sees
every command here, and a stray module in ``commands/`` is never picked up by accident.

Exit status: 0 success, 2 bad input (one line on stderr, nothing written), other codes
as each command documents (``plan``: 3 when no feasible path exists).
"""

from __future__ import annotations

import argparse
import os
import re
import sys

from . import __version__
from .commands import bench, estimate, loop, plan, report, scene, simulate, track
from .errors import BadInputError, NeedlenavError

EXIT_BAD_INPUT = 2

#: the subcommands, in ``--help`` order
COMMANDS = (scene, plan, simulate, estimate, track, loop, report, bench)

# A token such as "-38.5,21,57" is a value, not an option: argparse only knows plain
# negative numbers, so coordinate lists beginning with '-' would be rejected.
_NEGATIVE_VALUE = re.compile(r"^-(\d|\.\d)")


class _OneLineParser(argparse.ArgumentParser):
    """An ArgumentParser whose errors are a single line and exit status 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise BadInputError(f"{self.prog}: {message}")


def _join_negative_values(argv: list[str]) -> list[str]:
    """Turn ``--entry -38.5,21,57`` into ``--entry=-38.5,21,57``."""
    out: list[str] = []
    for token in argv:
        if out and _NEGATIVE_VALUE.match(token) and out[-1].startswith("--") and "=" not in out[-1]:
            out[-1] = f"{out[-1]}={token}"
        else:
            out.append(token)
    return out


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(
        prog="needlenav",
        description="Path planning and pose estimation for programmable bevel-tip steerable needles.",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog=(
            "examples:\n"
            "  needlenav scene mni --out mni_scene\n"
            "  needlenav plan --scene mni --entry -41,8,62 --target -13,14,9 --out plan_dir\n"
            "  needlenav simulate --model spbn --profile p1 --out sim\n"
            "  needlenav estimate --params sim/params.toml --log sim/log.csv --out est.csv\n"
        ),
    )
    parser.add_argument("--version", action="version", version=f"needlenav {__version__}")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_OneLineParser)
    for command in COMMANDS:
        command.register(subparsers)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Run the command line; returns the exit status (tests call this directly)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    try:
        parser = build_parser()
        args = parser.parse_args(_join_negative_values(argv))
        if not getattr(args, "func", None):
            parser.print_help(sys.stderr)
            return EXIT_BAD_INPUT
        return int(args.func(args))
    except BadInputError as exc:
        print(f"needlenav: error: {_one_line(exc)}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except NeedlenavError as exc:
        print(f"needlenav: error: {_one_line(exc)}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("needlenav: interrupted", file=sys.stderr)
        return 130
    except Exception as exc:  # no traceback reaches a user unless they ask for it
        if os.environ.get("NEEDLENAV_DEBUG"):
            raise
        print(f"needlenav: internal error: {type(exc).__name__}: {_one_line(exc)} "
              "(set NEEDLENAV_DEBUG=1 for a traceback)", file=sys.stderr)
        return 1


def _one_line(exc: BaseException) -> str:
    return " ".join(str(exc).split())


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
