"""vigraph: closed-form visual-inertial initialisation, a GTSAM smoother, an MSCKF and evaluation."""

from importlib.metadata import PackageNotFoundError, version as _version

try:
    __version__ = _version("vigraph")
except PackageNotFoundError:  # running from a source tree that is not installed
    __version__ = "0.0.0+unknown"
