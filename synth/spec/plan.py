"""The frames a spec asks for, in order: ``(scene, frame)`` pairs by arithmetic."""

from __future__ import annotations

import operator


class FramePlan:
    """The frames a run covers, in order: the first ``n`` of the set, (scene, frame) by
    arithmetic - a sequence (``len``, indexing, iteration) that is never built as a list, so a
    plan of a million frames costs no more memory than one of two."""

    def __init__(self, frames_per_scene: int, n: int):
        self.F, self.n = frames_per_scene, n

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, g: int) -> tuple[int, int]:
        g = operator.index(g)            # numpy integers too (the contact sheet indexes with them)
        if g < 0:
            g += self.n
        if not 0 <= g < self.n:
            raise IndexError(g)
        return g // self.F, g % self.F

    def __iter__(self):
        return (divmod(g, self.F) for g in range(self.n))


def plan_frames(spec, frames: int | None) -> FramePlan:
    F = spec.dataset.frames_per_scene
    total = spec.dataset.scenes * F
    n = total if frames is None else min(frames, total)
    return FramePlan(F, n)
