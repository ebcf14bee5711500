"""Image loading: files, and the image messages of ROS bags (OpenCV is imported here and in
frontends/ only)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import DatasetError


def truncation(data: bytes) -> str | None:
    """Why an encoded image is cut short (None: it is complete or not a JPEG/PNG): a JPEG
    without its end-of-image marker, a PNG without its IEND chunk. libjpeg decodes a truncated
    JPEG with grey rows in place of the missing ones and says so only on stderr, unnamed."""
    if data[:2] == b"\xff\xd8":
        if b"\xff\xd9" not in data[-64:]:
            return "truncated JPEG (no end-of-image marker: its lower rows are missing)"
    elif data[:8] == b"\x89PNG\r\n\x1a\n":
        if b"IEND" not in data[-16:]:
            return "truncated PNG (no IEND chunk)"
    return None


def load_gray(path: str | Path, expected_size: tuple[int, int] | None = None) -> np.ndarray:
    """Read an image as 8-bit grayscale (H, W).

    Raises DatasetError for an unreadable, corrupt or truncated file (:func:`truncation`) or
    a size other than ``expected_size`` = (width, height) from the camera's calibration.
    """
    import cv2

    path = Path(path)
    if not path.is_file():
        raise DatasetError("image not found", path)
    data = path.read_bytes()
    cut = truncation(data)
    if cut:
        raise DatasetError(cut, path)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE) if data else None
    if img is None:
        raise DatasetError("image cannot be decoded (corrupt or not an image)", path)
    if expected_size is not None and (img.shape[1], img.shape[0]) != tuple(expected_size):
        raise DatasetError(f"image is {img.shape[1]}x{img.shape[0]}, but the camera's calibration says "
                           f"{expected_size[0]}x{expected_size[1]}", path)
    return img


def encode_png(img: np.ndarray, path: str | Path | None = None) -> bytes:
    """An 8-bit image (H, W) or (H, W, 3 BGR) as PNG bytes (``path`` names it in the error)."""
    import cv2
    ok, png = cv2.imencode(".png", img)
    if not ok:
        raise DatasetError("image cannot be encoded as PNG", path)
    return png.tobytes()


def write_png(path: str | Path, img: np.ndarray) -> None:
    """Write an 8-bit image (H, W) or (H, W, 3 BGR) as PNG, atomically."""
    from .atomic import atomic_write
    png = encode_png(img, path)
    with atomic_write(path, "wb") as fh:
        fh.write(png)


# ROS encoding -> (channels, dtype, OpenCV conversion to grey or None). cv_bridge's Bayer
# names: ROS's bayer_rggb8 is OpenCV's BayerBG (OpenCV names the pattern from the second pixel).
def _encodings():
    import cv2
    return {
        "mono8": (1, np.uint8, None), "8uc1": (1, np.uint8, None),
        "mono16": (1, np.uint16, None), "16uc1": (1, np.uint16, None),
        "bgr8": (3, np.uint8, cv2.COLOR_BGR2GRAY), "8uc3": (3, np.uint8, cv2.COLOR_BGR2GRAY),
        "rgb8": (3, np.uint8, cv2.COLOR_RGB2GRAY), "bgra8": (4, np.uint8, cv2.COLOR_BGRA2GRAY),
        "rgba8": (4, np.uint8, cv2.COLOR_RGBA2GRAY), "8uc4": (4, np.uint8, cv2.COLOR_BGRA2GRAY),
        "bayer_rggb8": (1, np.uint8, cv2.COLOR_BayerBG2GRAY), "bayer_bggr8": (1, np.uint8, cv2.COLOR_BayerRG2GRAY),
        "bayer_gbrg8": (1, np.uint8, cv2.COLOR_BayerGR2GRAY), "bayer_grbg8": (1, np.uint8, cv2.COLOR_BayerGB2GRAY),
    }


def decode_ros_image(msg, msgtype: str, where: str, path: Path, size: tuple[int, int] | None) -> np.ndarray:
    """An Image or CompressedImage message as 8-bit grey (H, W); a DatasetError naming the
    bag, topic and frame for an encoding it cannot read, a short buffer or a wrong size."""
    import cv2
    data = np.asarray(msg.data, dtype=np.uint8)
    if msgtype.endswith("CompressedImage"):
        img = cv2.imdecode(data, cv2.IMREAD_GRAYSCALE) if data.size else None
        if img is None:
            raise DatasetError(f"{where}: compressed image ('{msg.format}') cannot be decoded", path)
    else:
        enc = str(msg.encoding).lower()
        table = _encodings()
        if enc not in table:
            raise DatasetError(f"{where}: image encoding '{msg.encoding}' is not supported "
                               f"({', '.join(table)})", path)
        ch, dtype, conversion = table[enc]
        h, w, step = int(msg.height), int(msg.width), int(msg.step)
        row_bytes = w * ch * np.dtype(dtype).itemsize
        if step < row_bytes or data.size < step * h:
            raise DatasetError(f"{where}: {w}x{h} {enc} image needs {row_bytes} bytes a row, {h} rows; the "
                               f"message has step {step} and {data.size} bytes", path)
        rows = np.ascontiguousarray(data[: step * h].reshape(h, step)[:, :row_bytes])
        img = rows.view(np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")).reshape(h, w, ch)
        if dtype == np.uint16:
            img = (img >> 8).astype(np.uint8)  # as cv2.imread(..., IMREAD_GRAYSCALE) does for 16 bits
        img = img[:, :, 0] if conversion is None else cv2.cvtColor(img, conversion)
    if size is not None and (img.shape[1], img.shape[0]) != tuple(size):
        raise DatasetError(f"{where}: image is {img.shape[1]}x{img.shape[0]}, but the calibration says "
                           f"{size[0]}x{size[1]}", path)
    return img
