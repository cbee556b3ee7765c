"""The configuration's safe envelope: values that fly, but dangerously, are refused by name
unless overridden by name; every shipped config is inside it."""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.config import CONFIG_DIR, ConfigError
from companion.safety_envelope import ENVELOPE, Bound, refused, violations
from companion.service.config import load_companion_config

REPO = Path(__file__).resolve().parents[2]


def _config(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "c.toml"
    path.write_text(f'include = ["{CONFIG_DIR / "companion_default.toml"}"]\n{body}')
    return path


@pytest.mark.parametrize("path", [CONFIG_DIR / "companion_default.toml",
                                  REPO / "deploy" / "companion.example.toml"])
def test_shipped_configs_are_inside_the_envelope(path):
    assert violations(load_companion_config(path)) == []


@pytest.mark.parametrize("body, key", [
    ("[gains]\nk = 9.0\n", "gains.k"),  # a typo for 0.9
    ("[limits]\nmax_tilt_deg = 60.0\n", "limits.max_tilt_deg"),
    ("[service]\ntargets_lost_timeout_s = 5.0\n", "service.targets_lost_timeout_s"),
    ("[camera]\nfx_px = 4000.0\nfy_px = 4000.0\n", "camera.fx_ratio"),  # another lens
    ("[camera]\ncx_px = 40.0\n", "camera.cx_ratio"),
])
def test_a_value_outside_is_refused_naming_key_bound_and_remedy(tmp_path, body, key):
    with pytest.raises(ConfigError) as info:
        load_companion_config(_config(tmp_path, body))
    text = str(info.value)
    assert key in text and ENVELOPE[key].describe() in text and "envelope_overrides" in text


def test_a_named_override_lets_it_fly_and_is_logged(tmp_path, caplog):
    path = _config(tmp_path, '[gains]\nk = 9.0\n[service]\nenvelope_overrides = ["gains.k"]\n')
    with caplog.at_level("WARNING"):
        cfg = load_companion_config(path)
    assert cfg.gains.k == 9.0
    assert [v.key for v in violations(cfg)] == ["gains.k"]
    assert "gains.k = 9" in caplog.text and "overridden" in caplog.text


def test_an_override_covers_only_its_own_key(tmp_path):
    path = _config(tmp_path, '[gains]\nk = 9.0\n[limits]\nmax_tilt_deg = 60.0\n'
                             '[service]\nenvelope_overrides = ["gains.k"]\n')
    with pytest.raises(ConfigError, match="limits.max_tilt_deg"):
        load_companion_config(path)


def test_an_unknown_override_name_is_an_error(tmp_path):
    path = _config(tmp_path, '[service]\nenvelope_overrides = ["gains.kk"]\n')
    with pytest.raises(ConfigError, match="gains.kk"):
        load_companion_config(path)


@settings(max_examples=200, deadline=None)
@given(lo=st.floats(-10, 10), width=st.floats(0, 10), value=st.floats(-30, 30))
def test_bound_contains_exactly_its_closed_interval(lo, width, value):
    b = Bound(lo, lo + width, "test")
    assert b.contains(value) == (lo <= value <= lo + width)
    assert Bound(None, lo, "t").contains(value) == (value <= lo)
    assert Bound(lo, None, "t").contains(value) == (value >= lo)


def test_refused_is_violations_minus_overrides():
    cfg = load_companion_config(CONFIG_DIR / "companion_default.toml")
    bad = cfg.model_copy(update={"gains": cfg.gains.model_copy(update={"k": 50.0})})
    assert [v.key for v in refused(bad, [])] == ["gains.k"]
    assert refused(bad, ["gains.k"]) == []
