"""Fusion: four RGB-D frames -> one calibrated, cleaned 2048-point clay cloud (pipeline.py), camera
calibration from a known object (calibrate.py), and the bus service (service.py, kind "fusion")."""
import os

# Written by `sculptbot calibrate`, read by the fusion service.
DEFAULT_CALIBRATION = os.path.join(os.path.dirname(os.path.abspath(__file__)), "calibration", "sim.yaml")
