"""The parts a loaded :class:`lamp_core.graph.TopoGraph` holds in place of plain lists and dicts, so a
served level keeps less in memory: its polylines as the file's one points array
(:class:`FlatPolylines`) and its sampling score terms read from the file when asked
(:class:`FileScores`)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Iterator, Mapping, Sequence, overload

import numpy as np

from .errors import BundleError


class FlatPolylines(Sequence[np.ndarray]):
    """A loaded graph's polylines as the one array they are row slices of: ``points [P, 3]`` and
    ``offsets [E + 1]`` (edge ``i`` is ``points[offsets[i]:offsets[i + 1]]``, a view made when asked).
    A list of E views held ~100 bytes of Python object each: 3.4 MB on a 32,000-edge city level."""

    def __init__(self, points: np.ndarray, offsets: np.ndarray):
        self.points, self.offsets = points, np.asarray(offsets, dtype=np.int64)

    def __len__(self) -> int:
        return len(self.offsets) - 1

    @overload
    def __getitem__(self, i: int) -> np.ndarray: ...

    @overload
    def __getitem__(self, i: slice) -> list[np.ndarray]: ...

    def __getitem__(self, i: int | slice) -> np.ndarray | list[np.ndarray]:
        if isinstance(i, slice):
            return [self[j] for j in range(*i.indices(len(self)))]
        j = int(i)
        if j < 0:
            j += len(self)
        if not 0 <= j < len(self):
            raise IndexError(f"polyline {i} outside [0, {len(self)})")
        return self.points[self.offsets[j]:self.offsets[j + 1]]

    def __iter__(self) -> Iterator[np.ndarray]:
        pts, off = self.points, self.offsets
        return (pts[a:b] for a, b in zip(off[:-1].tolist(), off[1:].tolist()))


class FileScores(Mapping[str, np.ndarray]):
    """A graph's score terms read from its ``.npz`` when asked, not held (validated when the graph
    was loaded; a bundle's files do not change once written). Each read is a float64 copy."""

    def __init__(self, path: str | os.PathLike, names: list[str]):
        self.path, self._names = Path(path), list(names)

    def __getitem__(self, name: str) -> np.ndarray:
        if name not in self._names:
            raise KeyError(name)
        try:
            with np.load(self.path, allow_pickle=False) as z:
                return np.asarray(z[f"score__{name}"], dtype=np.float64).reshape(-1)
        except Exception as e:  # noqa: BLE001 - removed or replaced under a loaded map
            raise BundleError(f"{self.path}: cannot read score '{name}': {e}") from e

    def __iter__(self) -> Iterator[str]:
        return iter(self._names)

    def __len__(self) -> int:
        return len(self._names)
