"""The companion's vision measured against the stand-in's centroid truth, frame by frame.

The stand-in writes each published frame's true disc centroids (exposure-averaged projected
area centroids, from its own lens and outlines) to `truth/centroids.csv`; the companion logs
the centroids it detected in each frame (`frame` records of its flight log, targets in
configuration order, with the stand-in's frame sequence number). Joining the two on the
sequence number gives, for every frame the companion processed:

- whether each disc the stand-in showed (wholly in view) was found;
- a wrong association: a detected centroid more than `WRONG_ASSOCIATION_PX` from its own
  disc's truth (a look-alike taken for the target, or two targets swapped);
- the centroid error of every correct detection, split by the disc's radius in the image.

Pure: rows and records in, figures out (`read_centroid_truth` reads the file).
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

# A detection farther than this from its disc's true centroid is the wrong blob (the vision
# requirement: never a centroid more than 3 px from its disc).
WRONG_ASSOCIATION_PX = 3.0
# Discs are scored apart below and above this radius (px): small discs have few pixels, so
# their centroid is allowed more error (0.4 px RMS against 0.2 px above).
SMALL_RADIUS_PX = 4.0
# A disc counts as shown only when this much of it is inside the image: a disc cut by the
# image border has a truth centroid the detector cannot be asked to reproduce.
MIN_VISIBLE_FRACTION = 0.999
# ... and its centroid this many px beyond its radius from every edge of the image (the
# detector refuses a blob that touches the border: its centroid would be biased).
BORDER_CLEARANCE_PX = 4.0


@dataclass(frozen=True)
class TruthCentroid:
    seq: int
    target: str
    u_px: float | None  # None: the disc is not in this frame
    v_px: float | None
    radius_px: float
    visible_fraction: float


def _optional(text: str) -> float | None:
    return float(text) if text.strip() else None


def read_centroid_truth(path: str | Path) -> list[TruthCentroid]:
    """The stand-in's `truth/centroids.csv` (one row per frame and disc)."""
    with open(path, newline="") as fh:
        rows = list(csv.DictReader(fh))
    try:
        return [TruthCentroid(int(r["seq"]), r["target"], _optional(r["u_px"]),
                              _optional(r["v_px"]), float(r["radius_px"]),
                              float(r["visible_fraction"]))
                for r in rows]
    except (KeyError, ValueError) as exc:
        raise ValueError(f"{path}: not a centroid-truth file ({exc})") from exc


def target_order(truth: Iterable[TruthCentroid]) -> list[str]:
    """The targets in the order of the truth's first frame: the stand-in writes them in
    `[targets]` order, the order of the companion's `centroids_px` in the same flight."""
    names: list[str] = []
    first = None
    for row in truth:
        if first is None:
            first = row.seq
        if row.seq != first:
            break
        names.append(row.target)
    return names


@dataclass(frozen=True)
class VisionAccuracy:
    frames: int  # frames scored: the companion processed them and they show the whole pattern
    discs_shown: int  # disc-frames wholly in view
    discs_found: int
    frames_all_found: int  # frames in which every disc shown was found
    wrong_associations: int
    rms_large_px: float  # discs of radius >= SMALL_RADIUS_PX (nan: none)
    rms_small_px: float
    n_large: int
    n_small: int
    max_error_px: float  # largest error of a correct association (nan: none)

    @property
    def found_fraction(self) -> float:
        return self.discs_found / self.discs_shown if self.discs_shown else math.nan

    def as_dict(self) -> dict:
        """For summary.json: figures that do not exist (no disc of a class) are null."""
        return {k: (None if isinstance(v, float) and math.isnan(v) else v)
                for k, v in self._figures().items()}

    def _figures(self) -> dict:
        return {
            "frames": self.frames, "discs_shown": self.discs_shown,
            "found_fraction": self.found_fraction,
            "frames_all_found_fraction": (self.frames_all_found / self.frames
                                          if self.frames else math.nan),
            "wrong_associations": self.wrong_associations,
            "rms_px_radius_ge_4": self.rms_large_px, "n_radius_ge_4": self.n_large,
            "rms_px_radius_lt_4": self.rms_small_px, "n_radius_lt_4": self.n_small,
            "max_error_px": self.max_error_px,
        }


def _rms(errors: Sequence[float]) -> float:
    return float(np.sqrt(np.mean(np.square(errors)))) if errors else math.nan


def _clear_of_border(disc: TruthCentroid, image_size: tuple[int, int] | None) -> bool:
    if image_size is None:
        return True
    width, height = image_size
    clear = disc.radius_px + BORDER_CLEARANCE_PX
    return (clear <= disc.u_px <= width - 1 - clear) and (clear <= disc.v_px <= height - 1 - clear)


def _in_view(disc: TruthCentroid | None, image_size: tuple[int, int] | None) -> bool:
    return (disc is not None and disc.u_px is not None
            and disc.visible_fraction >= MIN_VISIBLE_FRACTION and _clear_of_border(disc,
                                                                               image_size))


def vision_accuracy(frame_records: Iterable[dict], truth: Iterable[TruthCentroid],
                    target_names: Sequence[str], image_size: tuple[int, int] | None = None
                    ) -> VisionAccuracy:
    """Join the companion's `frame` records with the truth on the frame sequence number.

    A frame is scored (`frames`, found, centroid errors) when it shows the whole pattern:
    every disc wholly in view and, given `image_size` (width, height), clear of the border.
    A frame with part of the pattern in view is not asked for it (the tracker takes targets
    only with enough others in view to confirm them). Wrong associations count in every
    frame. `target_names`: the configured targets in configuration order (the order of a
    record's `centroids_px`); a record whose list has another length is a malformed log
    (ValueError).
    """
    by_seq: dict[int, dict[str, TruthCentroid]] = {}
    for row in truth:
        by_seq.setdefault(row.seq, {})[row.target] = row
    frames = shown = found = all_found = wrong = 0
    large: list[float] = []
    small: list[float] = []
    for rec in frame_records:
        seq = rec.get("seq")
        if seq is None or int(seq) not in by_seq:
            continue
        centroids = rec.get("centroids_px")
        discs = by_seq[int(seq)]
        if centroids is not None and len(centroids) != len(target_names):
            raise ValueError(f"frame {seq}: {len(centroids)} centroids for "
                             f"{len(target_names)} targets")
        scored = all(_in_view(discs.get(name), image_size) for name in target_names)
        frames += scored
        every = True
        for i, name in enumerate(target_names):
            disc = discs.get(name)
            if disc is None:
                continue
            u, v = (centroids[i] if centroids is not None else (None, None))
            seen = u is not None and v is not None and math.isfinite(u) and math.isfinite(v)
            if disc.u_px is None or disc.v_px is None:
                wrong += seen  # found where the stand-in showed no such disc
                continue
            error = math.hypot(u - disc.u_px, v - disc.v_px) if seen else math.nan
            if seen and error > WRONG_ASSOCIATION_PX:
                wrong += 1  # counted whether or not the frame is scored
                seen = False  # and it is not the disc found
            if not scored:
                continue
            shown += 1
            if not seen:
                every = False
                continue
            found += 1
            (large if disc.radius_px >= SMALL_RADIUS_PX else small).append(error)
        all_found += scored and every
    errors = large + small
    return VisionAccuracy(frames, shown, found, all_found, wrong, _rms(large), _rms(small),
                          len(large), len(small), max(errors) if errors else math.nan)
