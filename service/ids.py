"""The one owner of the graph's deterministic ids: how each is formatted, parsed and sorted.

- an object: ``ObjectId`` -> ``"{map_id}:O{seq}"``, ``seq`` the map's object counter (``MapState.next_object_seq``);
- a segment: ``SegmentId`` -> ``"{map_id}:F{frame_idx}:S{j}"``, the ``j``-th segment of frame ``frame_idx``;
- a frame node: ``FrameUid`` -> ``"{map_id}:F{frame_idx}"``, the key of ``(:Frame {uid})``.

A map id never contains ``:`` (``MapStore.ensure_map`` refuses one), so every id splits unambiguously. Records
carry ids as ``str`` (what the graph stores and the API shows); code that needs the parts parses them here.
Sort keys order ids numerically (``O2`` before ``O10``) and put text of another form first, ordered as text.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from service.errors import InvalidInput

_OBJECT = re.compile(r"([^:]+):O(\d+)")
_SEGMENT = re.compile(r"([^:]+):F(\d+):S(\d+)")
_FRAME = re.compile(r"([^:]+):F(\d+)")


@dataclass(frozen=True)
class ObjectId:
    """The ``seq``-th object of map ``map_id``."""

    map_id: str
    seq: int

    def __str__(self) -> str:
        return f"{self.map_id}:O{self.seq}"

    @classmethod
    def parse(cls, text: object, map_id: str | None = None) -> ObjectId:
        """The parts of ``"{map_id}:O{seq}"``.

        Raises:
            InvalidInput: ``text`` is not an object id (of ``map_id``, when given).
        """
        found = cls.find(text, map_id)
        if found is None:
            form = f"'{map_id}:O<seq>'" if map_id is not None else "'<map_id>:O<seq>'"
            raise InvalidInput(f"object id {text!r} is not of the form {form}")
        return found

    @classmethod
    def find(cls, text: object, map_id: str | None = None) -> ObjectId | None:
        """Like :meth:`parse`, but None for text of another form (or of another map)."""
        m = _OBJECT.fullmatch(text) if isinstance(text, str) else None
        if m is None or (map_id is not None and m.group(1) != map_id):
            return None
        return cls(m.group(1), int(m.group(2)))

    @staticmethod
    def sort_key(text: str) -> tuple[int, str]:
        """Objects by sequence number; ids of another form first."""
        m = _OBJECT.fullmatch(text)
        return (int(m.group(2)) if m else -1, text)


@dataclass(frozen=True)
class FrameUid:
    """The ``:Frame`` node of frame ``frame_idx`` of map ``map_id``."""

    map_id: str
    frame_idx: int

    def __str__(self) -> str:
        return f"{self.map_id}:F{self.frame_idx}"

    @classmethod
    def parse(cls, text: object) -> FrameUid:
        """The parts of ``"{map_id}:F{frame_idx}"``.

        Raises:
            InvalidInput: ``text`` is not a frame uid.
        """
        m = _FRAME.fullmatch(text) if isinstance(text, str) else None
        if m is None:
            raise InvalidInput(f"frame uid {text!r} is not of the form '<map_id>:F<frame>'")
        return cls(m.group(1), int(m.group(2)))


@dataclass(frozen=True)
class SegmentId:
    """The ``j``-th segment of frame ``frame_idx`` of map ``map_id``."""

    map_id: str
    frame_idx: int
    j: int

    def __str__(self) -> str:
        return f"{self.map_id}:F{self.frame_idx}:S{self.j}"

    @property
    def frame_uid(self) -> FrameUid:
        return FrameUid(self.map_id, self.frame_idx)

    @classmethod
    def parse(cls, text: object, map_id: str | None = None, frame_idx: int | None = None) -> SegmentId:
        """The parts of ``"{map_id}:F{frame_idx}:S{j}"``.

        Raises:
            InvalidInput: ``text`` is not a segment id (of ``map_id`` and ``frame_idx``, when given).
        """
        m = _SEGMENT.fullmatch(text) if isinstance(text, str) else None
        if (
            m is None
            or (map_id is not None and m.group(1) != map_id)
            or (frame_idx is not None and int(m.group(2)) != frame_idx)
        ):
            prefix = (
                f"{FrameUid(map_id, frame_idx)}:S" if map_id is not None and frame_idx is not None else None
            )
            form = f"'{prefix}<j>'" if prefix else "'<map_id>:F<frame>:S<j>'"
            raise InvalidInput(f"segment id {text!r} is not of the form {form}")
        return cls(m.group(1), int(m.group(2)), int(m.group(3)))

    @staticmethod
    def sort_key(text: str) -> tuple[int, int, str]:
        """Segments by frame, then index in the frame; ids of another form first."""
        m = _SEGMENT.fullmatch(text)
        return (int(m.group(2)), int(m.group(3)), text) if m else (-1, -1, text)


def object_id(map_id: str, seq: int) -> str:
    """``str(ObjectId(map_id, seq))``."""
    return f"{map_id}:O{seq}"


def segment_id(map_id: str, frame_idx: int, j: int) -> str:
    """``str(SegmentId(map_id, frame_idx, j))``."""
    return f"{map_id}:F{frame_idx}:S{j}"


def frame_uid(map_id: str, frame_idx: int) -> str:
    """``str(FrameUid(map_id, frame_idx))``."""
    return f"{map_id}:F{frame_idx}"


def object_seq(text: str) -> int:
    """The sequence number of an object id. Raises InvalidInput for text of another form."""
    return ObjectId.parse(text).seq
