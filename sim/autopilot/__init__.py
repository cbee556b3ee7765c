"""Autopilot emulation of the SITL stand-in (PX4 and ArduPilot Copter personalities)."""
