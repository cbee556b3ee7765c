"""Onboard companion: adaptive-depth image-based visual servo over MAVLink."""

__version__ = "0.1.0"
