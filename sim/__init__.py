"""The SITL stand-in: JSBSim physics, autopilot emulation over MAVLink, camera renderer."""
