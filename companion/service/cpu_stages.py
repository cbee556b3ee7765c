"""Which stage of the companion a profiler's stack sample belongs to (pure).

A sample is one thread's call stack, root first, as a sampling profiler prints it in its
"raw" (collapsed) form: ``thread (TID): NAME;func (file:line);...;func (file:line) COUNT``.
It is charged to the stage of its innermost frame that belongs to one (a numpy or
`threading` frame at the leaf is charged to the companion code that called it):

- ``mavlink``: receiving, parsing, admitting and dispatching MAVLink, and packing what is sent
  (`companion/link`, `companion/wire`, pymavlink)
- ``vision``: the blob tracker and detector (`companion/vision`, OpenCV called from there)
- ``control``: rays, features, flow, law, actuation, the state machine and the step
  (`companion/core`, the service's control loop, inputs, setpoints, frames-to-control)
- ``logging``: the flight log and the .tlog (their JSON encoding and file writes)
- ``frame_transport``: reading the camera stream, decoding its records, the frame hand-off
  between the reader thread and the service (`companion/io`, the service's camera)
- ``event_loop``: asyncio's own work (selector polls, callbacks, timers) with nothing above
- ``other``: anything else (start-up code, the control socket, the profiler's own reads)
"""

from __future__ import annotations

import re
from collections.abc import Iterable
from dataclasses import dataclass, field

STAGES = ("mavlink", "vision", "control", "logging", "frame_transport", "event_loop", "other")

# (stage, path fragments of a frame's file); the first rule that matches a frame names it
_RULES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("logging", ("companion/service/flight_log", "companion/service/log_files", "json/")),
    ("vision", ("companion/vision/", "cv2/")),
    ("frame_transport", ("companion/io/", "companion/service/camera.py")),
    ("mavlink", ("companion/link/", "companion/wire/", "pymavlink/")),
    ("control", ("companion/core/", "companion/service/control_loop", "companion/service/inputs",
                 "companion/service/setpoints", "companion/service/state_machine",
                 "companion/service/frames", "companion/service/pacing",
                 "companion/service/setpoint_watchdog", "companion/service/clock")),
    ("event_loop", ("asyncio/", "selectors.py")),
)

_LINE = re.compile(r"^thread \((?P<tid>\d+|0x[0-9a-fA-F]+)\)(?::\s*(?P<name>[^;]*))?;?(?P<stack>.*)"
                   r"\s(?P<count>\d+)$")
_FILE = re.compile(r"\(([^()]*):\d+\)$")


@dataclass(frozen=True)
class Sample:
    """One collapsed stack: its thread, frames (root first) and how many samples it holds."""

    tid: int
    thread_name: str
    frames: tuple[str, ...]
    count: int


@dataclass
class StageProfile:
    """Samples per stage and per thread (OS thread id -> name, samples)."""

    samples: dict[str, int] = field(default_factory=lambda: dict.fromkeys(STAGES, 0))
    threads: dict[int, tuple[str, int]] = field(default_factory=dict)
    by_thread: dict[int, dict[str, int]] = field(default_factory=dict)  # tid -> stage samples

    @property
    def total(self) -> int:
        return sum(self.samples.values())

    def fractions(self) -> dict[str, float]:
        """Each stage's share of the samples (0 everywhere when there are none)."""
        total = self.total
        return {s: (n / total if total else 0.0) for s, n in self.samples.items()}


def parse_raw(lines: Iterable[str]) -> list[Sample]:
    """The samples of a collapsed-stack text (lines that are not samples are skipped)."""
    out = []
    for line in lines:
        m = _LINE.match(line.strip())
        if m is None:
            continue
        tid_text = m["tid"]
        tid = int(tid_text, 16) if tid_text.startswith("0x") else int(tid_text)
        stack = tuple(f for f in m["stack"].split(";") if f)
        out.append(Sample(tid, (m["name"] or "").strip(), stack, int(m["count"])))
    return out


def stage_of_frame(frame: str) -> str | None:
    """The stage a single frame ``func (file:line)`` belongs to, or None."""
    m = _FILE.search(frame)
    path = (m.group(1) if m else frame).replace("\\", "/")
    for stage, fragments in _RULES:
        if any(fragment in path for fragment in fragments):
            return stage
    return None


def stage_of(frames: tuple[str, ...]) -> str:
    """The stage of a stack (root first): that of its innermost frame with one."""
    for frame in reversed(frames):
        stage = stage_of_frame(frame)
        if stage is not None:
            return stage
    return "other"


def profile(samples: Iterable[Sample]) -> StageProfile:
    """Samples summed per stage and per thread."""
    prof = StageProfile()
    for s in samples:
        stage = stage_of(s.frames)
        prof.samples[stage] += s.count
        name, n = prof.threads.get(s.tid, (s.thread_name, 0))
        prof.threads[s.tid] = (name or s.thread_name, n + s.count)
        per = prof.by_thread.setdefault(s.tid, dict.fromkeys(STAGES, 0))
        per[stage] += s.count
    return prof


def split_cpu_ms(cpu_ms: float, prof: StageProfile) -> dict[str, float]:
    """A measured CPU time shared out over the stages in proportion to their samples."""
    return {stage: round(cpu_ms * share, 2) for stage, share in prof.fractions().items()}


def split_threads_ms(threads_ms: dict[int, float], total_ms: float, prof: StageProfile
                     ) -> dict[str, float]:
    """Each thread's measured CPU (tid -> ms) shared out over the stages of its own samples
    (a thread the profile never saw busy, and the process's CPU outside the threads read,
    go to "other")."""
    out = dict.fromkeys(STAGES, 0.0)
    for tid, ms in threads_ms.items():
        per = prof.by_thread.get(tid)
        seen = sum(per.values()) if per else 0
        if not seen:
            out["other"] += ms
            continue
        for stage, n in per.items():
            out[stage] += ms * n / seen
    out["other"] += max(0.0, total_ms - sum(threads_ms.values()))
    return {stage: round(ms, 2) for stage, ms in out.items()}
