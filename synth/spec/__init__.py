"""Scene specs: schema, loading and validation."""

from synth.spec.load import content_fingerprint, load_spec, parse_spec, with_overrides
from synth.spec.schema import Spec

__all__ = ["Spec", "load_spec", "parse_spec", "with_overrides", "content_fingerprint"]
