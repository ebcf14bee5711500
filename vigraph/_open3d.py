"""The one place that imports open3d (lazily).

open3d's Linux wheel links libusb-1.0.so.0, which a bare machine lacks; the pip package
libusb-package ships it, so it is preloaded globally before the import (docs/architecture.md).
"""

from __future__ import annotations

import ctypes
import functools


@functools.lru_cache(maxsize=1)
def open3d():
    """Import and return the open3d module."""
    try:
        import libusb_package

        lib = libusb_package.get_library_path()
        if lib is not None:
            ctypes.CDLL(str(lib), mode=ctypes.RTLD_GLOBAL)
    except (ImportError, OSError):  # a system libusb may still be present
        pass
    import open3d as o3d

    return o3d
