"""Camera images read when they are needed: an EuRoC/ASL folder holds thousands of PNG files
(a 752x480 image is 360 kB in memory: 1.3 GB for the 3682 of EuRoC MH_01), and the frontends use
each image once, in order. ``LazyImages`` is the list ``Flight.images`` expects: ``len``, index,
iteration, and ``take(idx)`` for ``Flight.subset``.

Every image is decoded as 8-bit grey (colour converted, 16-bit PNGs keep their top byte) and must
have the calibration's size; a file that cannot be decoded or has another size is a one-line
FlightError naming the file.
"""
from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from frontends.core.errors import FlightError

__all__ = ["LazyImages", "to_grey"]


def to_grey(im: np.ndarray, where: str) -> np.ndarray:
    """A decoded image -> (H, W) uint8 grey."""
    if im.ndim == 3:
        code = {3: cv2.COLOR_BGR2GRAY, 4: cv2.COLOR_BGRA2GRAY}.get(im.shape[2])
        if code is None:
            raise FlightError(f"{where}: image with {im.shape[2]} channels (1, 3 or 4 expected)")
        im = cv2.cvtColor(im, code)
    if im.dtype == np.uint16:
        im = (im >> 8).astype(np.uint8)
    elif im.dtype != np.uint8:
        raise FlightError(f"{where}: pixel type {im.dtype} is not 8 or 16-bit")
    return im


class LazyImages(Sequence):
    """Image files decoded on access. ``size`` = (width, height) every image must have."""

    def __init__(self, files, size: tuple[int, int]):
        self.files = [str(f) for f in files]
        self.size = (int(size[0]), int(size[1]))

    def __len__(self) -> int:
        return len(self.files)

    def __getitem__(self, k):
        if isinstance(k, slice):
            return LazyImages(self.files[k], self.size)
        f = self.files[k]
        im = cv2.imread(f, cv2.IMREAD_UNCHANGED)
        if im is None:
            raise FlightError(f"{f}: image: cannot be decoded (not an image file, or truncated)")
        im = to_grey(im, f)
        if (im.shape[1], im.shape[0]) != self.size:
            raise FlightError(f"{f}: image: size {im.shape[1]}x{im.shape[0]}, the calibration says "
                              f"{self.size[0]}x{self.size[1]}")
        return im

    def take(self, idx) -> "LazyImages":
        return LazyImages([self.files[int(i)] for i in idx], self.size)
