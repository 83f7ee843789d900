"""``lffsi`` command line: one sub-command per module in ``lffsi_jax.cli``.

Errors never reach the user as a traceback: the stages raise ``ValueError`` /
``FileNotFoundError`` with messages that name the file, key or view and what to try; anything
else (or a NumPy/JAX error raised inside a library call that a stage did not turn into a
message) is reported in one line naming where it happened, with exit code 1. ``LFFSI_DEBUG=1``
prints the traceback too.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
import traceback
from pathlib import Path

# sub-command name -> module in lffsi_jax.cli defining ``add_parser(subparsers)`` and ``run(args)``
COMMANDS = {
    "flow": "flow",
    "separate": "separate",
    "synth": "synth",
    "perspectives": "perspectives",
    "calibrate": "calibrate",
    "surface": "surface",
    "track": "track",
    "run": "run",
}

_PACKAGE = str(Path(__file__).resolve().parents[1])


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="lffsi",
        description="Single-camera light-field fluid-structure interaction diagnostics.",
    )
    from lffsi_jax._version import __version__

    parser.add_argument("--version", action="version", version=f"lffsi_jax {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for module in COMMANDS.values():
        importlib.import_module(f"lffsi_jax.cli.{module}").add_parser(sub)
    return parser


def _origin(err: BaseException) -> tuple[str | None, str | None]:
    """(innermost lffsi_jax frame as 'module:function', the foreign package raising, if any)."""
    ours = foreign = None
    for frame in traceback.extract_tb(err.__traceback__):
        if frame.filename.startswith(_PACKAGE):
            rel = Path(frame.filename).relative_to(_PACKAGE).with_suffix("")
            ours, foreign = f"lffsi_jax.{'.'.join(rel.parts)}:{frame.name}", None
        else:
            parts = Path(frame.filename).parts
            pkg = (
                parts[parts.index("site-packages") + 1]
                if "site-packages" in parts
                else Path(frame.filename).stem
            )
            foreign = foreign or pkg
    return ours, foreign


def report_error(command: str, err: BaseException) -> str:
    """The one-line message for an error that ended a command."""
    where, foreign = _origin(err)
    if isinstance(err, (ValueError, FileNotFoundError)) and foreign is None:
        return f"lffsi {command}: error: {err}"
    what = f"{type(err).__name__}: {err}"
    inside = f" inside {foreign}" if foreign else ""
    return (
        f"lffsi {command}: error: unexpected failure{inside} in {where or 'lffsi'} ({what}). This "
        "is a bug or an input the checks did not anticipate: please report it with the command "
        "line; LFFSI_DEBUG=1 prints the traceback"
    )


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    # JAX's CPU as one device per core (lffsi_jax._devices: the views of a frame and the windows
    # of a PIV pass then run on every core); JAX_NUM_CPU_DEVICES wins; no effect where JAX's
    # backend is up already (main called from a Python session)
    from lffsi_jax._devices import use_host_cores

    use_host_cores()
    module = importlib.import_module(f"lffsi_jax.cli.{COMMANDS[args.command]}")
    try:
        return int(module.run(args) or 0)
    except KeyboardInterrupt:
        print(
            f"lffsi {args.command}: interrupted; finished results are kept (rerun the same command "
            "to resume where supported)",
            file=sys.stderr,
        )
        return 130
    except Exception as err:  # the safety net: one line, never a traceback (unless asked for)
        if os.environ.get("LFFSI_DEBUG"):
            traceback.print_exc()
        print(report_error(args.command, err), file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
