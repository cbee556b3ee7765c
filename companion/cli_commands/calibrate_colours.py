"""`ibvs calibrate-colours`: fit each target's colour range from what the camera sees.

With the pattern in view, grabs `--frames` frames from a camera (the names `ibvs run` takes:
sim://HOST:PORT, a device index, a URL, a video file) or reads `--image` files, finds each
target's disc without trusting the configured ranges (companion/vision/colour_survey.py),
fits its range (companion/vision/colour_calibration.py), measures its margin to the floor
and to any other blob in view, and writes `[vision.colours.<name>]` tables to `--out` for the
companion config to include. Then it runs the detector with the new ranges on the same
frames. docs/CAMERA.md "Colour calibration".

Exit codes: 0 written (warnings allowed); 2 bad usage, config or image file; 3 a target not
found or not fittable (nothing written); 4 the camera gave no frame in time; 5 the camera
cannot be opened.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path
from typing import Any

import numpy as np

from companion.cli_commands._common import err, say
from companion.cli_commands.outcomes import (
    EXIT_LINK,
    EXIT_OK,
    EXIT_REFUSED,
    EXIT_TIMEOUT,
    EXIT_USAGE,
)
from companion.config import CONFIG_DIR

DEFAULT_CONFIG = CONFIG_DIR / "companion_default.toml"


class CalibrationFailed(Exception):
    """What went wrong, in one line, and the exit code it means."""

    def __init__(self, code: int, line: str) -> None:
        super().__init__(line)
        self.code = code


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--config", default=None,
                        help=f"companion config (default {DEFAULT_CONFIG.name}): the targets")
    src = parser.add_mutually_exclusive_group()
    src.add_argument("--camera", default=None, metavar="SOURCE",
                     help="camera to read (default service.camera_source): sim://HOST:PORT, "
                          "a device index, a URL or a video file")
    src.add_argument("--image", action="append", default=None, metavar="FILE",
                     help="a PNG/JPEG image of the pattern instead of a camera (repeatable)")
    parser.add_argument("--frames", type=int, default=10,
                        help="camera frames to pool (10)")
    parser.add_argument("--timeout", type=float, default=3.0, metavar="S",
                        help="longest wait for one camera frame (3 s)")
    parser.add_argument("--around-hue", action="append", default=[], metavar="NAME=DEG",
                        help="look for target NAME near this hue (degrees) instead of its rgb's")
    parser.add_argument("--coverage", type=float, default=0.99,
                        help="fraction of a target's pixels its range must hold before the "
                             "margins (0.99)")
    parser.add_argument("--out", default=None, metavar="FILE",
                        help="write the [vision.colours.*] tables here (TOML)")


def _load_config(path: str | None) -> Any:
    from companion.config import ConfigError
    from companion.service.config import load_companion_config
    try:
        return load_companion_config(path or DEFAULT_CONFIG)
    except ConfigError as exc:
        raise CalibrationFailed(EXIT_USAGE, f"config: {exc}") from None
    except OSError as exc:
        raise CalibrationFailed(EXIT_USAGE, f"config: cannot read it: {exc}") from None


def parse_around(items: list[str], names: list[str]) -> dict[str, float]:
    """`NAME=DEG` pairs -> {name: hue degrees}; CalibrationFailed naming a bad one."""
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        if not sep or name not in names:
            raise CalibrationFailed(EXIT_USAGE, f"--around-hue {item!r}: expected NAME=DEG with "
                                                f"NAME one of {', '.join(names)}")
        try:
            hue = float(value)
        except ValueError:
            hue = math.nan
        if not math.isfinite(hue):
            raise CalibrationFailed(EXIT_USAGE, f"--around-hue {item!r}: {value!r} is not a "
                                                "hue in degrees")
        out[name] = hue % 360.0
    return out


def read_images(paths: list[str]) -> list[np.ndarray]:
    """BGR images from PNG/JPEG files; CalibrationFailed naming a missing or unreadable one."""
    import cv2
    images = []
    for path in paths:
        p = Path(path)
        if not p.is_file():
            raise CalibrationFailed(EXIT_USAGE, f"--image {path}: no such file")
        image = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if image is None:
            raise CalibrationFailed(EXIT_USAGE, f"--image {path}: not an image OpenCV can read "
                                                "(PNG or JPEG expected)")
        images.append(image)
    return images


def grab_frames(source: str, frames: int, timeout_s: float, rgb: bool) -> list[np.ndarray]:
    """`frames` BGR frames from a camera; CalibrationFailed on no camera or no frame in time."""
    import cv2

    from companion.io.camera_sources import CameraSourceError, SourceTimeout, open_source
    images: list[np.ndarray] = []
    try:
        with open_source(source, connect_timeout_s=timeout_s) as cam:
            for _ in range(frames):
                images.append(cam.read(timeout_s=timeout_s).image)
    except SourceTimeout as exc:
        if not images:
            raise CalibrationFailed(EXIT_TIMEOUT, f"camera {source}: no frame within "
                                                  f"{timeout_s:g} s ({exc})") from None
    except CameraSourceError as exc:
        if not images:
            raise CalibrationFailed(EXIT_LINK, f"camera {source}: {exc}") from None
    except OSError as exc:
        raise CalibrationFailed(EXIT_LINK, f"camera {source}: {exc}") from None
    out = []
    for image in images:
        if image.ndim != 3 or image.shape[2] != 3:
            raise CalibrationFailed(EXIT_USAGE, f"camera {source}: grey frames "
                                                f"{image.shape}: colours cannot be calibrated")
        out.append(cv2.cvtColor(image, cv2.COLOR_RGB2BGR) if rgb else image)
    return out


def tables(ranges: dict[str, Any]) -> dict[str, Any]:
    """The `[vision.colours.<name>]` tables of fitted ranges."""
    return {"vision": {"colours": {
        name: {"hue_deg": r.hue_deg, "hue_tol_deg": r.hue_tol_deg,
               "sat_min": int(r.sat_min), "val_min": int(r.val_min)}
        for name, r in ranges.items()}}}


def write_tables(path: str, ranges: dict[str, Any], origin: str) -> None:
    import tomli_w
    text = (f"# Colour ranges fitted by `ibvs calibrate-colours` from {origin}.\n"
            "# Include it from the companion config: include = [..., \"<this file>\"]\n"
            + tomli_w.dumps(tables(ranges)))
    try:
        Path(path).write_text(text, encoding="utf-8")
    except OSError as exc:
        raise CalibrationFailed(EXIT_USAGE, f"--out {path}: cannot write it: {exc}") from None


def verify(cfg: Any, ranges: dict[str, Any], images: list[np.ndarray]) -> str:
    """How often the detector, with the new ranges, finds every target in these frames."""
    import cv2

    from companion.config import ConfigError
    from companion.vision.config import ColourOverride
    from companion.vision.detector import VisionError
    from companion.vision.tracker import BlobTracker
    colours = {n: ColourOverride(**t) for n, t in tables(ranges)["vision"]["colours"].items()}
    vision = cfg.vision.model_copy(update={"colours": colours})
    rgb = vision.channel_order == "rgb"
    try:
        full = 0
        for image in images:
            h, w = image.shape[:2]
            tracker = BlobTracker(cfg.targets, vision, w, h)
            frame = cv2.cvtColor(image, cv2.COLOR_BGR2RGB) if rgb else image
            full += tracker.update(frame, 0.0).all_found
    except (ConfigError, VisionError) as exc:
        return f"the detector refuses these ranges: {exc}"
    return (f"with these ranges the detector finds every target in {full} of "
            f"{len(images)} frame(s)")


def print_table(margins: list[Any], verdicts: dict[str, Any]) -> None:
    from rich.console import Console
    from rich.table import Table

    def gap(v: float, unit: str) -> str:
        return "-" if math.isinf(v) else f"{v:.1f}{unit}"

    table = Table(title="fitted colour ranges; margins to the floor (gaps: hue deg, sat levels)")
    for col in ("target", "hue deg", "sat>=", "val>=", "own in", "floor in", "hue gap",
                "sat gap", "verdict"):
        table.add_column(col)
    for m in margins:
        r = m.range
        table.add_row(m.name, f"{r.hue_deg:.1f}+-{r.hue_tol_deg:.1f}", f"{r.sat_min:.0f}",
                      f"{r.val_min:.0f}", f"{m.own_inside:.1%}",
                      f"{m.floor.fraction_inside:.3%}", gap(m.floor.hue_gap_deg, ""),
                      gap(m.floor.sat_gap, ""), verdicts[m.name].severity.upper())
    console = Console()
    if not console.is_terminal:  # a pipe or a log: wide enough for every column
        console = Console(width=110)
    console.print(table)


def calibrate(args: argparse.Namespace) -> int:
    from companion.vision.colour_calibration import ColourFitError, assess
    from companion.vision.colour_survey import (
        expected_hues,
        fit_ranges,
        measure,
        pool,
        survey_frame,
    )

    if args.frames < 1 or not args.timeout > 0 or not 0.0 < args.coverage < 1.0:
        raise CalibrationFailed(EXIT_USAGE, "--frames must be >= 1, --timeout > 0 and "
                                            "--coverage between 0 and 1")
    cfg = _load_config(args.config)
    names = [b.name for b in cfg.targets.blobs]
    hues = expected_hues(cfg.targets, parse_around(args.around_hue, names))
    if args.image:
        images, origin = read_images(args.image), ", ".join(args.image)
    else:
        source = args.camera or cfg.service.camera_source
        images = grab_frames(source, args.frames, args.timeout,
                             cfg.vision.channel_order == "rgb")
        origin = f"{len(images)} frame(s) of camera {source}"
    surveys = [survey_frame(im, cfg.targets, hues, cfg.vision.acquire_area_ratio)
               for im in images]
    pooled = pool(surveys, names)
    lost = [n for n in names if 2 * pooled.found_in[n] < len(images)]
    if lost:
        raise CalibrationFailed(EXIT_REFUSED, "; ".join(
            f"target {n!r} not found (in {pooled.found_in[n]} of {len(images)} frame(s)): "
            f"{pooled.missing.get(n, '')}" for n in lost)
            + ". Put the whole pattern in view, or give --around-hue NAME=DEG")
    try:
        ranges = fit_ranges(pooled, args.coverage)
    except ColourFitError as exc:
        raise CalibrationFailed(EXIT_REFUSED, f"cannot fit the colours: {exc}") from None
    margins = measure(pooled, ranges)
    verdicts = {m.name: assess(m) for m in margins}
    print_table(margins, verdicts)
    for n in names:
        if pooled.found_in[n] < len(images):
            err(f"WARNING {n}: found in only {pooled.found_in[n]} of {len(images)} frame(s)")
    for v in verdicts.values():
        for problem in v.problems:
            err(f"WARNING {problem}")
    say(verify(cfg, ranges, images))
    if args.out:
        write_tables(args.out, ranges, origin)
        say(f"wrote {args.out}: add it to the companion config's include list")
    else:
        say("(no --out given: nothing written)")
    return EXIT_OK


def run(args: argparse.Namespace) -> int:
    try:
        return calibrate(args)
    except CalibrationFailed as exc:
        err(f"calibrate-colours: {exc}")
        return exc.code
