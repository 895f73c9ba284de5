"""Frame records and the unified (DTTD) layout: writer, reader, checks."""

from synth.dataset.layout import DTTDReader, DTTDWriter, FrameRecord

__all__ = ["FrameRecord", "DTTDWriter", "DTTDReader"]
