"""Textures for the rendered simulator, with natural-image statistics, and their mip-maps.

A texture is a periodic (tileable) float32 image in [0, 1] of size S x S (S a power of two),
so a wall of any size is covered by wrapping it. Kinds:

- ``natural``: a dead-leaves image (Matheron; Lee, Mumford & Huang 2001: occluding shapes of
  power-law sizes reproduce the 1/f spectrum, the sharp edges and the scale invariance of
  natural images) of rectangles ("posters"), disks ("blobs") and thin bars ("print"), plus
  1/f noise (random phases, amplitude ~ 1/f) for fine texture;
- ``noise``: 1/f noise alone (no edges: a hard case for a corner detector);
- ``checker``: a checkerboard (the geometry tests find its corners);
- photographs: any grayscale image (e.g. the real EuRoC images) made periodic by mirroring.

Mip-maps: level l is the texture averaged over 2^l x 2^l texel blocks (periodic), the filter a
renderer picks by each ray's footprint so that distant walls are not aliased.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

TEXTURE_KINDS = ("natural", "noise", "checker")


def pink_noise(rng: np.random.Generator, size: int, beta: float = 1.0) -> np.ndarray:
    """Periodic noise (size, size) with amplitude spectrum ~ 1/f^beta, zero mean, unit std."""
    fy = np.fft.fftfreq(size)[:, None]
    fx = np.fft.rfftfreq(size)[None, :]
    f = np.hypot(fx, fy)
    f[0, 0] = 1.0
    amp = f ** -beta
    amp[0, 0] = 0.0
    phase = rng.uniform(0, 2 * np.pi, amp.shape)
    img = np.fft.irfft2(amp * np.exp(1j * phase), s=(size, size))
    return (img - img.mean()) / max(img.std(), 1e-12)


def dead_leaves(rng: np.random.Generator, size: int, coverage: float = 1.5, r_min: float = 6.0,
                r_max: float | None = None) -> np.ndarray:
    """A periodic dead-leaves image (size, size) in [0, 1]: shapes of radius r with density
    ~ r^-3 (scale invariant) between r_min and r_max texels, drawn back to front, as many as
    cover the image ``coverage`` times on average (so almost no background is left)."""
    import cv2

    r_max = r_max or size / 5
    img = np.full((size, size), rng.uniform(0.3, 0.7), np.float32)
    # E[r^2] of p(r) ~ r^-3 on [r_min, r_max]: 2 ln(r_max / r_min) / (r_min^-2 - r_max^-2)
    mean_area = np.pi * 2 * np.log(r_max / r_min) / (r_min ** -2 - r_max ** -2)
    n_shapes = int(min(40000, coverage * size * size / mean_area))
    # inverse-transform sampling of p(r) ~ r^-3 on [r_min, r_max]
    u = rng.uniform(size=n_shapes)
    r = 1.0 / np.sqrt(1.0 / r_min ** 2 - u * (1.0 / r_min ** 2 - 1.0 / r_max ** 2))
    xy = rng.uniform(0, size, (n_shapes, 2))
    grey = rng.uniform(0.05, 0.95, n_shapes)
    kind = rng.choice(3, n_shapes, p=[0.5, 0.35, 0.15])   # rectangle, disk, bar
    aspect = rng.uniform(0.3, 1.0, n_shapes)
    for i in np.argsort(-r):  # large first: small shapes lie on top
        for dx in (-size, 0, size):       # drawn wrapped, so the image is periodic
            for dy in (-size, 0, size):
                cx, cy = xy[i, 0] + dx, xy[i, 1] + dy
                if abs(cx - size / 2) > size / 2 + r[i] or abs(cy - size / 2) > size / 2 + r[i]:
                    continue
                c = float(grey[i])
                if kind[i] == 0:
                    w, h = r[i], r[i] * aspect[i]
                    cv2.rectangle(img, (int(cx - w), int(cy - h)), (int(cx + w), int(cy + h)), c, -1)
                elif kind[i] == 1:
                    cv2.circle(img, (int(cx), int(cy)), max(1, int(r[i])), c, -1)
                else:
                    w = max(1, int(r[i] * 0.15))
                    cv2.rectangle(img, (int(cx - r[i]), int(cy - w)), (int(cx + r[i]), int(cy + w)), c, -1)
    return img


def natural_texture(rng: np.random.Generator, size: int = 1024) -> np.ndarray:
    """Dead leaves plus fine 1/f noise, in [0.02, 0.98]."""
    img = dead_leaves(rng, size) + 0.06 * pink_noise(rng, size).astype(np.float32)
    return np.clip(img, 0.02, 0.98).astype(np.float32)


def checker_texture(size: int = 1024, squares: int = 8) -> np.ndarray:
    """A periodic checkerboard of ``squares`` x ``squares`` squares: 0.15 and 0.85."""
    q = size // squares
    i = (np.arange(size) // q) % 2
    return np.where(i[:, None] ^ i[None, :], 0.85, 0.15).astype(np.float32)


def photo_texture(path: Path, size: int = 1024) -> np.ndarray:
    """A grayscale image as a periodic texture: resized to size/2, mirrored to size x size."""
    import cv2

    img = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    if img is None:
        from ...errors import DatasetError
        raise DatasetError("texture image cannot be decoded", path)
    half = cv2.resize(img, (size // 2, size // 2), interpolation=cv2.INTER_AREA).astype(np.float32) / 255.0
    top = np.hstack([half, half[:, ::-1]])
    return np.vstack([top, top[::-1]])


def make_textures(rng: np.random.Generator, n: int, kind: str = "natural", size: int = 1024,
                  photo_dir: str | None = None) -> np.ndarray:
    """(n, size, size) textures of a kind; with ``photo_dir`` every other one is a photograph
    from that folder (png/jpg, sorted; cycled)."""
    photos = []
    if photo_dir:
        d = Path(photo_dir)
        photos = sorted(p for p in d.rglob("*") if p.suffix.lower() in (".png", ".jpg", ".jpeg"))
        if not photos:
            from ...errors import ConfigError
            raise ConfigError(f"camera.texture_dir {photo_dir}: no png/jpg images found")
    out = np.empty((n, size, size), np.float32)
    for k in range(n):
        if photos and k % 2 == 1:
            out[k] = photo_texture(photos[(k // 2 * 7) % len(photos)], size)
        elif kind == "checker":
            out[k] = checker_texture(size)
        elif kind == "noise":
            out[k] = np.clip(0.5 + 0.15 * pink_noise(rng, size), 0.02, 0.98)
        else:
            out[k] = natural_texture(rng, size)
    return out


def mipmaps(tex: np.ndarray, min_size: int = 4) -> list[np.ndarray]:
    """[level 0 (n, S, S), level 1 (n, S/2, S/2), ...] by 2x2 box averaging, down to min_size."""
    levels = [tex.astype(np.float32)]
    while levels[-1].shape[-1] > min_size:
        t = levels[-1]
        levels.append(0.25 * (t[:, 0::2, 0::2] + t[:, 1::2, 0::2] + t[:, 0::2, 1::2] + t[:, 1::2, 1::2]))
    return levels
