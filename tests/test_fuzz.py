"""A hypothesis fuzzing pass over the readers of untrusted input (issue 26): the spec loader, the
capture manifest, the prediction (CSV/JSON), object-table, job-record, model-info and PNG readers.
Each may only accept or raise SynthError (one line for the user): any other exception is a crash.

A fixed budget (EXAMPLES per reader, no deadline: a loaded machine must not fail it) and a stored
example database (tests/data/hypothesis: failing examples found once are replayed first, always).
The suite reads it only, so runs do not churn it; ``SYNTH_FUZZ_SAVE=1`` lets a run record the
failures it finds there (commit them with the fix).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import pytest
import yaml

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.database import DirectoryBasedExampleDatabase, ReadOnlyDatabase  # noqa: E402

from conftest import SMALL  # noqa: E402
from synth.errors import SynthError  # noqa: E402

EXAMPLES = 60
DB = DirectoryBasedExampleDatabase(str(Path(__file__).parent / "data" / "hypothesis"))
DB = DB if os.environ.get("SYNTH_FUZZ_SAVE") == "1" else ReadOnlyDatabase(DB)
FUZZ = settings(max_examples=EXAMPLES, deadline=None, database=DB, derandomize=False,
                suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])

scalars = st.one_of(st.none(), st.booleans(), st.integers(-10 ** 30, 10 ** 30), st.floats(allow_nan=True),
                    st.text(max_size=12), st.sampled_from(["all", "none", "..", "/dev/zero", "1e309", "\x00"]))
json_like = st.recursive(scalars, lambda c: st.one_of(st.lists(c, max_size=4),
                                                      st.dictionaries(st.text(max_size=8), c, max_size=4)),
                         max_leaves=12)


def mutate(base: dict):
    """The small spec with one field (at any depth) replaced by an arbitrary value."""
    paths = []

    def walk(d, pre):
        for k, v in d.items():
            paths.append(pre + (k,))
            if isinstance(v, dict):
                walk(v, pre + (k,))
    walk(base, ())

    @st.composite
    def one(draw):
        import copy
        d = copy.deepcopy(base)
        path = draw(st.sampled_from(paths))
        target = d
        for k in path[:-1]:
            target = target[k]
        target[path[-1]] = draw(json_like)
        return d
    return one()


def only_synth_errors(fn, *a):
    try:
        fn(*a)
    except SynthError as exc:
        assert "\n" not in str(exc).strip() or "Traceback" not in str(exc), str(exc)


@FUZZ
@given(mutate(SMALL))
def test_fuzz_spec_fields(data):
    from synth.spec import parse_spec
    only_synth_errors(parse_spec, data, "fuzz.yaml")


@FUZZ
@given(st.text(max_size=300))
def test_fuzz_spec_text(text):
    from synth.spec import parse_spec
    from synth.spec.load import read_yaml

    def load(t):
        parse_spec(read_yaml(t, "fuzz.yaml"), "fuzz.yaml")
    only_synth_errors(load, text)


MANIFEST = {"version": 1, "scene": "s0",
            "camera": {"name": "cam", "intrinsic": [[500, 0, 320], [0, 500, 240], [0, 0, 1]], "distortion": []},
            "frames": {"list": "frames.csv", "depth_unit_mm": 1.0}, "mocap": {"file": "mocap.csv"},
            "time_offset": 0.0, "objects": [{"id": 1, "name": "a", "T_world_obj": np.eye(4).tolist()}]}


@FUZZ
@given(mutate(MANIFEST))
def test_fuzz_capture_manifest(tmp_path_factory, data):
    from synth.dataset.importers.capture import Manifest
    d = tmp_path_factory.mktemp("cap")
    try:
        (d / "capture.yaml").write_text(yaml.safe_dump(data))
    except (yaml.YAMLError, ValueError):
        return
    only_synth_errors(Manifest, d)


@FUZZ
@given(st.binary(max_size=400), st.sampled_from([".csv", ".json"]),
       st.sampled_from([b"", b"scene_id,im_id,obj_id,score,R,t,time\n"]))
def test_fuzz_predictions(tmp_path_factory, data, suffix, header):
    from synth.eval.evaluate import load_estimates
    p = tmp_path_factory.mktemp("pred") / f"p{suffix}"
    p.write_bytes(header + data if suffix == ".csv" else data)
    only_synth_errors(load_estimates, p)


@FUZZ
@given(st.lists(json_like, max_size=4))
def test_fuzz_prediction_rows(tmp_path_factory, rows):
    from synth.eval.evaluate import load_estimates
    p = tmp_path_factory.mktemp("pred") / "p.json"
    try:
        p.write_text(json.dumps(rows))
    except ValueError:
        return
    only_synth_errors(load_estimates, p)


@FUZZ
@given(st.binary(max_size=300))
def test_fuzz_object_table_and_job_record(tmp_path_factory, data):
    from synth.dataset.objects import read_object_ids
    from synth.service.records import read_record
    d = tmp_path_factory.mktemp("rec")
    (d / "objectids.csv").write_bytes(b"id,name\n" + data)
    only_synth_errors(read_object_ids, d / "objectids.csv")
    (d / "job.json").write_bytes(data)
    only_synth_errors(read_record, d / "job.json", "x")


@FUZZ
@given(json_like)
def test_fuzz_job_record_and_model_info_json(tmp_path_factory, value):
    from synth.assets.registry import read_model_info
    from synth.service.records import read_record
    d = tmp_path_factory.mktemp("js")
    try:
        text = json.dumps(value if not isinstance(value, dict) else {"id": "x", "spec_name": "s"} | value)
    except ValueError:
        return
    (d / "job.json").write_text(text)
    only_synth_errors(read_record, d / "job.json", "x")
    (d / "model_info.json").write_text(json.dumps(value))
    only_synth_errors(read_model_info, d / "model_info.json")


@FUZZ
@given(st.binary(max_size=200))
def test_fuzz_png_texture(tmp_path_factory, tail):
    from synth.assets.images import load_texture
    p = tmp_path_factory.mktemp("png") / "t.png"
    p.write_bytes(b"\x89PNG\r\n\x1a\n" + tail)
    only_synth_errors(load_texture.__wrapped__, p)
