"""Random access and iteration for sources that read frame ``i`` from an opened file."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import AbstractContextManager
from typing import Any

from inseg_log.frame import Frame


class IndexedFileSource:
    """Mixin: ``frame(i)`` and ``iter()`` from ``_open()`` (a context manager giving a reader)
    and ``_load(reader, i)``; the subclass defines those two and ``__len__``."""

    def __len__(self) -> int:  # pragma: no cover - defined by the subclass
        raise NotImplementedError

    def _open(self) -> AbstractContextManager[Any]:  # pragma: no cover - subclass
        raise NotImplementedError

    def _load(self, reader: Any, i: int) -> Frame:  # pragma: no cover - subclass
        raise NotImplementedError

    def frame(self, i: int) -> Frame:
        """The ``i``-th frame (0-based; negative indices count from the end)."""
        n = len(self)
        if not -n <= i < n:
            raise IndexError(f"frame {i} out of range for a sequence of {n} frames")
        with self._open() as reader:
            return self._load(reader, i % n)

    def __iter__(self) -> Iterator[Frame]:
        with self._open() as reader:
            for i in range(len(self)):
                yield self._load(reader, i)
