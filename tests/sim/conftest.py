"""Fixtures shared by the stand-in's tests: the default camera and target configs."""

from __future__ import annotations

import pytest

from companion.config import CONFIG_DIR, CameraConfig, TargetsConfig, read_toml, validate


@pytest.fixture(scope="module")
def camera_cfg() -> CameraConfig:
    return validate(CameraConfig, read_toml(CONFIG_DIR / "camera_default.toml")["camera"])


@pytest.fixture(scope="module")
def targets() -> TargetsConfig:
    return validate(TargetsConfig, read_toml(CONFIG_DIR / "targets_default.toml")["targets"])
