"""The typed boundaries between stages, checked on the source: sensors never see a concrete backend."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
CONCRETE = ("synth.render.raster", "synth.render.pyrender_backend", "synth.render.blender", "moderngl.create_context")


def test_no_sensor_module_imports_a_backend_or_touches_its_private_state():
    for path in sorted((REPO / "synth" / "sensors").glob("*.py")):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.ImportFrom):
                assert not (node.module or "").startswith(CONCRETE[:3]), f"{path.name}: imports {node.module}"
            if isinstance(node, ast.Import):
                assert not any(a.name.startswith(CONCRETE[:3]) for a in node.names), path.name
            if isinstance(node, ast.Call) and getattr(node.func, "id", None) == "getattr":
                target = node.args[0]
                assert not (isinstance(target, ast.Name) and "render" in target.id), \
                    f"{path.name}:{node.lineno}: getattr on a renderer"
            if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and "render" in node.value.id:
                assert node.attr in ("render", "gl_context", "passes", "close", "name"), \
                    f"{path.name}:{node.lineno}: {node.value.id}.{node.attr} is not the backend interface"


def test_the_cli_command_table_is_what_each_module_registers():
    """`synth CMD` imports only CMD's module (start-up of a CLI call, a service job, a test subprocess):
    the table in synth/cli.py must name exactly the commands each module registers."""
    import argparse
    import importlib
    import subprocess
    import sys

    from synth.cli import COMMAND_MODULES, COMMANDS
    registered = {}
    for name in COMMAND_MODULES:
        parser = argparse.ArgumentParser()
        sub = parser.add_subparsers()
        importlib.import_module(name).register(sub)
        registered.update({command: name for command in sub.choices})
    assert registered == COMMANDS
    # the light commands do not pay for the heavy ones: `synth status --help` loads no numba
    probe = ("import sys, runpy; sys.argv = ['synth', 'status', '--help']\n"
             "try:\n    runpy.run_module('synth.cli', run_name='__main__')\nexcept SystemExit:\n    pass\n"
             "print(sorted(m for m in ('numba', 'scipy', 'synth.sensors') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout + out.stderr
