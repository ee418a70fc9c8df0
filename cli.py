"""The command-line shell: the only module that prints, reads config files and sets exit codes.

Each command is a `<name>_main(argv)` function registered in `pyproject.toml`. Library errors
(`rig.errors.LeadError` and its subclasses) become one line on stderr and exit code 2; heavy
imports happen inside the commands so that `--help` is instant.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable, Sequence

EXIT_BAD_INPUT = 2
EXIT_INTERRUPTED = 130


def _run(body: Callable[[argparse.Namespace], int | None], parser: argparse.ArgumentParser, argv) -> int:
    """Parse, run, and turn the package's errors into a one-line message and exit code 2."""
    from rig.errors import LeadError

    args = parser.parse_args(argv)
    try:
        return int(body(args) or 0)
    except LeadError as err:
        print(f"{parser.prog}: error: {err}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except FileNotFoundError as err:
        print(f"{parser.prog}: error: no such file: {err.filename}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except IsADirectoryError as err:
        print(f"{parser.prog}: error: expected a file, got a directory: {err.filename}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except PermissionError as err:
        print(f"{parser.prog}: error: permission denied: {err.filename}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print(f"{parser.prog}: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


def _exit(code: int) -> None:
    sys.exit(code)


def _parser(prog: str, description: str) -> argparse.ArgumentParser:
    return argparse.ArgumentParser(
        prog=prog, description=description, formatter_class=argparse.RawDescriptionHelpFormatter
    )


def _version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("lead-toolkit")
    except PackageNotFoundError:
        return "unknown"


def _add_version(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--version", action="version", version=f"%(prog)s {_version()}")


def main_entry(main: Callable[[Sequence[str] | None], int]) -> Callable[[], None]:
    """Wrap a `<name>_main(argv)` as a console-script entry point."""
    return lambda: _exit(main(None))
