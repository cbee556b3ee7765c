"""The stand-in's camera: its own lens and disc outlines, renderer, raw-frame server for the
companion, and its benchmark.

`sim.camera.mjpeg` is the shared live view (`companion.io.mjpeg`), re-exported here so the
stand-in can reach it beside its other camera parts.
"""

from companion.io import mjpeg  # noqa: F401  (re-export: `from sim.camera import mjpeg`)
