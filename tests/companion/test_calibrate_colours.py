"""`ibvs calibrate-colours` and the colours lines of `ibvs check` on the stand-in's rendered
frames: a warm light that loses a disc with the default ranges, a look-alike patch, and bad
inputs that must give one clear line and an exit code."""

from __future__ import annotations

import re

import cv2
import numpy as np
import pytest

from companion.cli import main
from companion.cli_commands.check import colour_checks
from companion.cli_commands.outcomes import EXIT_OK, EXIT_REFUSED, EXIT_TIMEOUT, EXIT_USAGE
from companion.config import CONFIG_DIR, CameraConfig, TargetsConfig, read_toml, validate
from companion.service.config import load_companion_config
from companion.vision import BlobTracker
from sim.camera.frame_server import FrameServer
from sim.camera.renderer import CameraRenderer

GOAL = (0.0, 0.0, -1.0)  # 1 m above the pattern: discs of ~15 px radius
LEVEL = [1.0, 0.0, 0.0, 0.0]
# A warm light on a camera white-balanced for daylight: red gains 40 %, blue loses half.
# With it the default ranges lose the green disc (its hue moves ~20 deg, past the default
# 18-degree tolerance) and the grey floor turns orange.
WARM = (1.4, 0.5)


@pytest.fixture(scope="module")
def renderer() -> CameraRenderer:
    camera = validate(CameraConfig, read_toml(CONFIG_DIR / "camera_default.toml")["camera"])
    targets = validate(TargetsConfig, read_toml(CONFIG_DIR / "targets_default.toml")["targets"])
    return CameraRenderer(camera, targets, np.random.default_rng(7), 2.0)


def _warm(frame: np.ndarray) -> np.ndarray:
    out = frame.astype(np.float32)
    out[..., 2] *= WARM[0]  # BGR
    out[..., 0] *= WARM[1]
    return np.clip(out + 0.5, 0, 255).astype(np.uint8)


def _png(tmp_path, name: str, image: np.ndarray) -> str:
    path = tmp_path / name
    assert cv2.imwrite(str(path), image)
    return str(path)


def _all_found(cfg, frame: np.ndarray) -> bool:
    h, w = frame.shape[:2]
    return BlobTracker(cfg.targets, cfg.vision, w, h).update(frame, 0.0).all_found


def _stderr_lines(text: str) -> list[str]:
    return [line for line in text.splitlines() if line.strip()]


def test_calibrated_ranges_find_every_disc_in_warm_light(renderer, tmp_path, capsys):
    default = load_companion_config(CONFIG_DIR / "companion_default.toml")
    frames = [_warm(renderer.render(GOAL, LEVEL)) for _ in range(4)]
    assert not any(_all_found(default, f) for f in frames)  # the failure being fixed
    images = [_png(tmp_path, f"warm{i}.png", f) for i, f in enumerate(frames[:2])]
    out = tmp_path / "colours.toml"
    argv = ["calibrate-colours", "--out", str(out)]
    for image in images:
        argv += ["--image", image]
    assert main(argv) == EXIT_OK
    assert "finds every target in 2 of 2 frame(s)" in capsys.readouterr().out
    config = tmp_path / "companion.toml"
    config.write_text(f'include = ["{CONFIG_DIR / "companion_default.toml"}", "colours.toml"]\n')
    calibrated = load_companion_config(config)
    assert set(calibrated.vision.colours) == {"red", "green", "blue", "yellow"}
    # Frames it never saw (fresh noise), and a pose off to the side and higher up.
    unseen = frames[2:] + [_warm(renderer.render((0.6, 0.4, -2.5), LEVEL))]
    assert all(_all_found(calibrated, f) for f in unseen)
    # ibvs check's colours lines: the default ranges fail green, the calibrated ones pass.
    before = {f.message.split(":")[0]: f.severity for f in colour_checks(default, frames[2:])}
    after = [f.severity for f in colour_checks(calibrated, frames[2:])]
    assert before["green"] == "fail"
    assert after == ["ok"] * 4


def test_a_lookalike_patch_is_named_with_its_position(renderer, tmp_path, capsys):
    frame = renderer.render(GOAL, LEVEL)
    cv2.circle(frame, (520, 380), 14, (40, 40, 220), -1, lineType=cv2.LINE_AA)  # red, BGR
    assert main(["calibrate-colours", "--image", _png(tmp_path, "d.png", frame)]) == EXIT_OK
    err = capsys.readouterr().err
    hit = re.search(r"WARNING red: a look-alike blob at \((\d+), (\d+)\)", err)
    assert hit, err
    # the patch's centre, to its pixel grid (the painted circle is centred on a pixel)
    assert abs(int(hit.group(1)) - 520) <= 1 and abs(int(hit.group(2)) - 380) <= 1
    findings = colour_checks(load_companion_config(CONFIG_DIR / "companion_default.toml"),
                             [frame])
    red = [f for f in findings if f.message.startswith("red")]
    assert red[0].severity == "warn" and "look-alike blob at (52" in red[0].message


def test_bad_inputs_give_one_line_and_an_exit_code(renderer, tmp_path, capsys):
    cases = [
        (["--image", str(tmp_path / "missing.png")], EXIT_USAGE, "no such file"),
        (["--image", str(_text_file(tmp_path))], EXIT_USAGE, "not an image"),
        (["--image", _png(tmp_path, "grey.png", np.full((480, 640, 3), 120, np.uint8))],
         EXIT_REFUSED, "target 'red' not found"),
        (["--image", _png(tmp_path, "g.png", renderer.render(GOAL, LEVEL)),
          "--around-hue", "purple=10"], EXIT_USAGE, "--around-hue 'purple=10'"),
    ]
    for args, code, words in cases:
        assert main(["calibrate-colours", *args]) == code
        lines = _stderr_lines(capsys.readouterr().err)
        assert len(lines) == 1 and words in lines[0], lines


def test_a_camera_without_frames_times_out_with_one_line(tmp_path, capsys):
    with FrameServer(port=0) as server:  # accepts the connection, never publishes
        code = main(["calibrate-colours", "--camera", server.url, "--timeout", "0.5"])
    assert code == EXIT_TIMEOUT
    lines = _stderr_lines(capsys.readouterr().err)
    assert len(lines) == 1 and "no frame within 0.5 s" in lines[0], lines


def _text_file(tmp_path):
    path = tmp_path / "notes.png"
    path.write_text("not pixels")
    return path
