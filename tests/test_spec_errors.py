"""Bad input: one clear line naming the file and the field, exit code 2, nothing written."""

from __future__ import annotations

import json

import pytest

from conftest import REPO, synth, write_spec

BAD = [
    ({"objects": [{"count": 1}, {"count": 1}, {"count": 0}]}, "objects[2].count: must be >= 1"),
    ({"bogus": 1}, "bogus: unknown field"),
    ({"dataset": {"scenes": 0}}, "dataset.scenes: input should be greater than or equal to 1"),
    ({"dataset": {"frames_per_scene": "many"}}, "dataset.frames_per_scene: input should be a valid integer"),
    ({"camera_motion": {"distance": [1.5, 0.7]}}, "camera_motion.distance: low must be <= high"),
    ({"camera": {"distortion": [0.1, 0.2, 0.3]}}, "camera.distortion: needs 0, 4, 5 or 8 coefficients"),
    ({"camera": {"preset": "custom"}}, "camera: preset 'custom' needs fx, fy, cx, cy"),
    ({"lighting": {"preset": "bright"}}, "lighting.preset: input should be 'normal', 'dim' or 'dark'"),
    ({"placement": {"mode": "floating"}}, "placement.mode: input should be 'free', 'tabletop' or 'physics'"),
    ({"objects": [{"assets": ["cheez-it_box", "no_such_thing"]}]}, "objects[0].assets[1]: unknown asset 'no_such_thing'"),
    ({"objects": [{"assets": ["mustard"], "count": 2}]}, "objects[0].count: at most 1 distinct assets"),
    ({"background": {"environment": ["mars"]}}, "background.environment[0]: unknown map 'mars'"),
    ({"background": {"textures": ["/nonexistent/folder"]}}, "background.textures[0]: folder not found"),
    ({"asset_folders": ["/nonexistent/models"]}, "/nonexistent/models: asset folder not found"),
    ({"backend": "povray"}, "backend: unknown renderer 'povray'"),
    ({"sensor": "kinect_v9"}, "sensor.name: unknown sensor 'kinect_v9'"),
]


@pytest.mark.parametrize("over,message", BAD, ids=[m.split(":")[0] for _, m in BAD])
def test_bad_spec_one_line_exit_2_nothing_written(tmp_path, over, message):
    spec = write_spec(tmp_path / "bad.yaml", over)
    out = tmp_path / "out"
    for cmd in (["validate", spec], ["generate", spec, "--out", out, "--quiet"]):
        p = synth(*cmd, check=False)
        assert p.returncode == 2, p.stderr
        lines = p.stderr.strip().splitlines()
        assert len(lines) == 1, p.stderr
        assert lines[0].startswith("synth: error: bad.yaml: ") or lines[0].startswith("synth: error: /nonexistent")
        assert message in lines[0], lines[0]
        assert "Traceback" not in p.stderr
    assert not out.exists()


def test_malformed_yaml_and_missing_file(tmp_path):
    bad = tmp_path / "broken.yaml"
    bad.write_text("dataset: {scenes: 2\nobjects: [\n")
    p = synth("validate", bad, check=False)
    assert p.returncode == 2 and p.stderr.count("\n") == 1
    assert "broken.yaml: line" in p.stderr
    p = synth("generate", tmp_path / "nope.yaml", "--out", tmp_path / "o", check=False)
    assert p.returncode == 2 and "nope.yaml: spec file not found" in p.stderr
    assert not (tmp_path / "o").exists()
    notmap = tmp_path / "list.yaml"
    notmap.write_text("- 1\n- 2\n")
    p = synth("validate", notmap, check=False)
    assert p.returncode == 2 and "list.yaml: <root>: a spec must be a mapping" in p.stderr


def test_bundled_specs_validate_and_schema_exports():
    for name in ("demo.yaml", "dttd_synthetic.yaml"):
        p = synth("validate", REPO / "scene_specs" / name)
        assert f"{name}: ok" in p.stdout
    p = synth("validate", REPO / "scene_specs" / "dttd_synthetic.yaml")
    assert "20000 frames, 1280x720 distorted, 10 assets" in p.stdout
    schema = json.loads(synth("schema").stdout)
    assert schema["additionalProperties"] is False
    assert {"dataset", "camera", "sensor", "objects", "placement", "camera_motion", "background", "lighting",
            "outputs"} <= set(schema["properties"])


def test_bad_cli_values(tmp_path, small_spec):
    p = synth("generate", small_spec, "--out", tmp_path / "o", "--frames", "0", check=False)
    assert p.returncode == 2 and "--frames: must be >= 1" in p.stderr
    assert not (tmp_path / "o").exists()
    p = synth("generate", small_spec, "--out", tmp_path / "o", "--backend", "nope", check=False)
    assert p.returncode == 2 and "backend: unknown renderer 'nope'" in p.stderr


def test_spec_reference_is_current():
    """synth/spec/README.md is the generated field reference; regenerate with
    `synth schema --markdown --out synth/spec/README.md`."""
    from synth.spec.reference import markdown
    assert (REPO / "synth" / "spec" / "README.md").read_text() == markdown()
    assert "| `objects[].count` |" in markdown() and "| `placement.mix.cluttered` |" in markdown()
