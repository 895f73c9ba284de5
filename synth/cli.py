"""The `synth` command line.

Each sub-command lives beside the code it drives and registers itself through a
``register(subparsers)`` function; this module only assembles them and turns
:class:`synth.errors.SynthError` into one line on stderr and exit code 2.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from synth.errors import SynthError

# Modules that define sub-commands, in the order `synth --help` lists them.
COMMAND_MODULES = (
    "synth.commands",          # validate, schema, generate, status, preview, info
    "synth.meshfix.cli",       # repair, add-object
    "synth.calibrate.cli",       # sensor-report
    "synth.calibrate.fit",       # sensor-fit
    "synth.dataset.cli",       # export bop, export coco
    "synth.service.cli",       # serve, submit, jobs
    "synth.dataset.importers.cli",   # import, compare
    "synth.eval.cli",          # eval
    "synth.sweep_report",      # sweep-report
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="synth",
        description="Synthetic RGB-D scenes for 6-DoF object pose estimation and tracking.",
    )
    from synth import __version__
    parser.add_argument("--version", action="version", version=f"synth {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    sub.required = True
    for name in COMMAND_MODULES:
        try:
            module = importlib.import_module(name)
        except ModuleNotFoundError as exc:  # a part not installed in this checkout
            if exc.name and name.startswith(exc.name):
                continue
            raise
        module.register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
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
