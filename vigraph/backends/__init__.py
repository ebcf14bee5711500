"""Back-ends: the GTSAM smoother (backends.smoother, the only gtsam user) and the MSCKF."""
