"""The identification experiments as data: what the recorder commands, segment by segment.

Pure: the recorder (`sim/identification/driver.py`) flies these segments in order and logs
when each began, and the analysis (`sim/identification/analysis.py`) cuts the recording
at those times. Angles in degrees only here, at the edge.

Each attitude segment is flown with the recorder's own altitude hold on the thrust (so the
vehicle neither climbs nor sinks through a long experiment), each thrust segment open loop at
level attitude (so the vertical acceleration is the thrust's alone). Thrust levels alternate
above and below hover so the height stays within a few metres.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Segment:
    """One commanded piece: a level or tilted attitude with held height or a fixed thrust."""

    name: str
    duration_s: float
    roll_deg: float = 0.0
    pitch_deg: float = 0.0
    # None: the recorder's altitude hold sets the thrust; a number: open-loop thrust.
    thrust: float | None = None


def attitude_steps(amplitude_deg: float = 10.0, hold_s: float = 1.5) -> list[Segment]:
    """Roll and pitch steps to +-amplitude from level, each followed by a return to level."""
    segments = [Segment("settle", 3.0)]
    for axis in ("roll", "pitch"):
        for sign in (1.0, -1.0):
            angle = sign * amplitude_deg
            kwargs = {f"{axis}_deg": angle}
            segments.append(Segment(f"{axis}_step_{angle:+.0f}", hold_s, **kwargs))
            segments.append(Segment(f"{axis}_back_{angle:+.0f}", hold_s))
    return segments


def thrust_levels(hover: float, levels: tuple[float, ...] = (0.55, 0.7, 0.85, 1.0),
                  pulse_s: float = 0.3, recover_s: float = 3.0) -> list[Segment]:
    """Open-loop thrust pulses at each level, each preceded by a level hover and followed by
    a pulse that cancels its climb (a low thrust for as long), so the height comes back."""
    segments: list[Segment] = []
    for level in levels:
        segments.append(Segment(f"hover_before_{level:.2f}", recover_s))
        segments.append(Segment(f"thrust_{level:.2f}", pulse_s, thrust=level))
        # Cancel the climb's speed: the same impulse below hover, never below a safe floor.
        low = max(0.12, hover - (level - hover))
        segments.append(Segment(f"brake_{level:.2f}", pulse_s * (level - hover) / max(
            hover - low, 1e-3), thrust=low))
    segments.append(Segment("hover_after_thrust", recover_s))
    return segments


def hover_probe(hover: float, duration_s: float = 4.0) -> list[Segment]:
    """Level hover with the altitude hold: its mean thrust is the hover thrust."""
    return [Segment("hover_probe", duration_s)]


def experiment(hover_guess: float) -> list[Segment]:
    """The whole experiment flown in the attitude mode (GUIDED_NOGPS / OFFBOARD)."""
    return (hover_probe(hover_guess) + attitude_steps() + thrust_levels(hover_guess)
            + [Segment("final_hover", 3.0)])
