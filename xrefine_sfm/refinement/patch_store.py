"""A compact on-disk store of uint8 patches, so that refining millions of keypoints needs little memory.

Patches are cut image by image but consumed track by track, so they have to wait somewhere. The store is
an unnamed temporary file (the OS deletes it even if the process is killed). Writes are scattered (one
image's keypoints belong to many tracks) and go through ``pwrite``, which maps nothing; reads are of
contiguous slot ranges through a short-lived memory map. Only one inference chunk is ever resident, so
memory stays bounded while the page cache keeps the data fast.
"""

from __future__ import annotations

import mmap
import os
import tempfile

import numpy as np

from ..network.model import PATCH_SIZE


class PatchStore:
    """``num`` slots of ``[channels, 11, 11]`` uint8 patches; ``write`` any slots, ``read`` a slot range."""

    def __init__(self, num: int, channels: int = 3, directory: str | None = None):
        self.num, self.shape = num, (channels, PATCH_SIZE, PATCH_SIZE)
        self.itemsize = channels * PATCH_SIZE * PATCH_SIZE
        self._file = tempfile.TemporaryFile(dir=directory)
        self._file.truncate(max(num * self.itemsize, 1))  # sparse: no disk used until written

    def write(self, slots: np.ndarray, patches: np.ndarray) -> None:
        """Store ``patches`` [n, C, 11, 11] uint8 at ``slots`` [n] (thread-safe for disjoint slots)."""
        rows = np.ascontiguousarray(patches, np.uint8).reshape(len(slots), self.itemsize)
        fd = self._file.fileno()
        for offset, row in zip((np.asarray(slots, np.int64) * self.itemsize).tolist(), rows):
            os.pwrite(fd, row, offset)

    def read(self, start: int, stop: int) -> np.ndarray:
        """A copy of slots ``start:stop`` as ``[stop - start, C, 11, 11]`` uint8."""
        return self._view(start, stop).copy()

    def close(self) -> None:
        self._file.close()

    def __enter__(self) -> PatchStore:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _view(self, start: int, stop: int) -> np.ndarray:
        # The array holds the only reference to its map, which is unmapped as soon as the array is dropped.
        begin = start * self.itemsize
        aligned = begin - begin % mmap.ALLOCATIONGRANULARITY
        mapping = mmap.mmap(self._file.fileno(), stop * self.itemsize - aligned, offset=aligned)
        return np.frombuffer(
            mapping, np.uint8, count=(stop - start) * self.itemsize, offset=begin - aligned
        ).reshape(stop - start, *self.shape)
