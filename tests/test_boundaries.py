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
