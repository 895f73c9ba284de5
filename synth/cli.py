"""The `synth` command line.

Each sub-command lives beside the code it drives and registers itself through a
``register(subparsers)`` function; this module only assembles them (importing just the module of
the command being run) and turns :class:`synth.errors.SynthError` into one line on stderr and
exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from synth.errors import SynthError

# The sub-commands and the module that defines each, in the order `synth --help` lists them. Only
# the module of the command being run is imported (its imports are its own: `synth status` does not
# load numba for `sensor-fit`); `synth --help` and an unknown command import them all.
# tests/test_boundaries.py checks this table against what each module registers.
COMMANDS = {
    "validate": "synth.commands", "schema": "synth.commands", "generate": "synth.commands",
    "status": "synth.commands", "preview": "synth.commands", "check": "synth.commands",
    "info": "synth.commands", "warm": "synth.commands",
    "repair": "synth.meshfix.cli", "add-object": "synth.meshfix.cli",
    "sensor-report": "synth.calibrate.cli",
    "sensor-fit": "synth.calibrate.fit",
    "export": "synth.dataset.cli",
    "serve": "synth.service.cli", "submit": "synth.service.cli", "jobs": "synth.service.cli",
    "import": "synth.dataset.importers.cli", "compare": "synth.dataset.importers.cli",
    "eval": "synth.eval.cli",
    "sweep-report": "synth.sweep_report",
}
COMMAND_MODULES = tuple(dict.fromkeys(COMMANDS.values()))


def _command_in(argv: list[str]) -> str | None:
    """The sub-command named in ``argv`` (the first word that is not an option), if any."""
    for word in argv:
        if not word.startswith("-"):
            return word
        if word in ("-h", "--help", "--version"):
            return None
    return None


def build_parser(argv: list[str] | None = None) -> argparse.ArgumentParser:
    """The parser with every sub-command, or only the one ``argv`` names when it is a known one."""
    parser = argparse.ArgumentParser(
        prog="synth",
        description="Synthetic RGB-D scenes for 6-DoF object pose estimation and tracking.",
    )
    from synth import __version__
    parser.add_argument("--version", action="version", version=f"synth {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    command = _command_in(argv) if argv is not None else None
    modules = (COMMANDS[command],) if command in COMMANDS else COMMAND_MODULES
    for name in modules:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a part not installed in this checkout
            if exc.name and name.startswith(exc.name):
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = build_parser(argv)
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except SynthError as exc:
        print(f"synth: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt:
        print("synth: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
