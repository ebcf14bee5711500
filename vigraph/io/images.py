"""Image loading (OpenCV is imported here and in frontends/ only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError


def load_gray(path: str | Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image as 8-bit grayscale (H, W).

    Raises DatasetError for an unreadable/corrupt file or a size other than
    ``expected_size`` = (width, height) from cam0/sensor.yaml.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DatasetError("image not found", path)
    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise DatasetError("image cannot be decoded (corrupt or not an image)", path)
    if expected_size is not None and (img.shape[1], img.shape[0]) != tuple(expected_size):
        raise DatasetError(f"image is {img.shape[1]}x{img.shape[0]}, but cam0/sensor.yaml says "
                           f"{expected_size[0]}x{expected_size[1]}", path)
    return img


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write an 8-bit image (H, W) or (H, W, 3 BGR) as PNG, atomically."""
    import cv2

    from .atomic import atomic_write
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise DatasetError("image cannot be encoded as PNG", path)
    with atomic_write(path, "wb") as fh:
        fh.write(png.tobytes())
