"""Frame ranges `A-B` (inclusive, Blender's and Open Job Description's spelling) and their contiguous chunks."""

from __future__ import annotations

import dataclasses
import re
from collections.abc import Iterator

from ..errors import ExportError

MAX_FRAMES = 1_000_000  # a typo guard: a range this long is not one job
_RANGE = re.compile(r"^\s*(-?\d+)\s*(?:-\s*(-?\d+))?\s*$")


@dataclasses.dataclass(frozen=True)
class FrameRange:
    """Frames first..last, both included."""

    first: int
    last: int

    def __iter__(self) -> Iterator[int]:
        return iter(range(self.first, self.last + 1))

    def __len__(self) -> int:
        return self.last - self.first + 1

    def __str__(self) -> str:
        return f"{self.first}-{self.last}"

    @property
    def label(self) -> str:
        """`0001-0048`: the range in file names (frames zero-padded to 4 digits, as Blender's `####`)."""
        return f"{self.first:04d}-{self.last:04d}"


def parse_frames(text: str) -> FrameRange:
    """`"1-48"`, `"12"` (one frame) or `"-5-10"` (negative frames, as Blender allows) → FrameRange.

    Raises:
        ExportError: not of that form, first > last, or over a million frames.
    """
    m = _RANGE.match(str(text))
    if m is None:
        raise ExportError(
            f"frame range {text!r} is not of the form A-B (e.g. 1-48) or a single frame; give whole frame numbers"
        )
    first = int(m.group(1))
    last = int(m.group(2)) if m.group(2) is not None else first
    if first > last:
        raise ExportError(f"frame range {text!r} starts after it ends: give A-B with A <= B, e.g. {last}-{first}")
    if last - first + 1 > MAX_FRAMES:
        raise ExportError(f"frame range {text!r} holds {last - first + 1} frames, over {MAX_FRAMES}: split the job")
    return FrameRange(first, last)


def chunks(frames: FrameRange, size: int) -> list[FrameRange]:
    """Contiguous chunks of at most `size` frames, as Open Job Description's CONTIGUOUS task chunking makes them
    from `defaultTaskCount`: ceil(N / size) chunks, balanced (the first N mod that count are one frame longer)."""
    if size < 1:
        raise ExportError(f"chunk size must be a whole number >= 1, got {size}")
    count = -(-len(frames) // size)
    base, extra = divmod(len(frames), count)
    out, a = [], frames.first
    for k in range(count):
        b = a + base + (k < extra) - 1
        out.append(FrameRange(a, b))
        a = b + 1
    return out
