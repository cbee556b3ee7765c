"""The camera's tone curve and its sensor noise as a function of the output grey level.

A USB camera's pixels are light (linear, what the sensor integrates) put through the video
transfer curve of ITU-R BT.709 and quantised to 8 bits. The stand-in's colours (`[targets]`
rgb, the floor) are output values, so anything that averages light (motion blur, partial
coverage) goes through `to_linear` and back with `to_output`.

Noise: read noise (signal-independent, in the light) plus shot noise (variance proportional
to the light), both given in output grey levels: `read_dn` as the blacks show it (where the
curve is steepest), `shot_dn` the shot noise at mid-grey (output 128). `noise_std_table` gives the
output-domain standard deviation for each clean output level, which is how the noise is added
(one table look-up per pixel; to first order the same as adding it to the light).
"""

from __future__ import annotations

import numpy as np

# BT.709's curve: linear toe below this light, a 0.45 power above.
_TOE = 0.018
_TOE_SLOPE = 4.5
_A = 1.099
_POWER = 0.45
_MID_GREY = 128.0


def to_output(light: np.ndarray) -> np.ndarray:
    """Output level 0..255 (float) of light 0..1 (BT.709 OETF)."""
    light = np.clip(np.asarray(light, dtype=np.float64), 0.0, 1.0)
    out = np.where(light < _TOE, _TOE_SLOPE * light,
                   _A * np.power(np.maximum(light, _TOE), _POWER) - (_A - 1.0))
    return out * 255.0


def to_linear(level: np.ndarray) -> np.ndarray:
    """Light 0..1 of an output level 0..255 (the curve's inverse)."""
    v = np.clip(np.asarray(level, dtype=np.float64) / 255.0, 0.0, 1.0)
    return np.where(v < _TOE_SLOPE * _TOE, v / _TOE_SLOPE,
                    np.power((v + (_A - 1.0)) / _A, 1.0 / _POWER))


def slope(level: np.ndarray) -> np.ndarray:
    """d(output level) / d(light) at an output level."""
    light = to_linear(level)
    return 255.0 * np.where(light < _TOE, _TOE_SLOPE,
                            _A * _POWER * np.power(np.maximum(light, _TOE), _POWER - 1.0))


# Output level -> light, as a float32 table for cv2.LUT.
LINEAR_TABLE = to_linear(np.arange(256)).astype(np.float32).reshape(1, 256)


def noise_std_table(read_dn: float, shot_dn: float) -> np.ndarray:
    """(256,) float64: the output-domain noise std at each clean output level.

    Read noise is the light-domain std `read_dn / slope(0)`: `read_dn` in the blacks, less
    where the curve is flatter; shot noise has light variance k L, k such that mid-grey
    shows `shot_dn`."""
    levels = np.arange(256, dtype=np.float64)
    light = to_linear(levels)
    gain = slope(levels)
    read_light = read_dn / float(slope(np.array(0.0)))
    mid = float(to_linear(np.array(_MID_GREY)))
    k = (shot_dn / float(slope(np.array(_MID_GREY)))) ** 2 / mid
    return gain * np.sqrt(read_light ** 2 + k * light)
