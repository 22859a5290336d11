"""Camera service: one process per camera, publishing synchronised colour + depth frames.
Backends: `sim` (renders through the world service) and `realsense` (pyrealsense2, imported lazily)."""
