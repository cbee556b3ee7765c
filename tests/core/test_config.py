"""Config loading: every shipped config validates; errors name the file, the key, the problem."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.config import CONFIG_DIR, ConfigError, ControlConfig, load, load_control, read_toml


def test_paper_config_loads_with_the_papers_values():
    cfg = load_control(CONFIG_DIR / "paper.toml")
    assert (cfg.gains.k, cfg.gains.sigma, cfg.gains.c, cfg.gains.lambda_) == (0.005, 0.005, 0.1, 0.5)
    assert cfg.gains.law == "modified"
    assert len(cfg.targets.blobs) == 4


@pytest.mark.parametrize("path", sorted(CONFIG_DIR.glob("*.toml")), ids=lambda p: p.name)
def test_every_shipped_config_parses(path):
    read_toml(path)


def write(tmp_path: Path, text: str, name: str = "c.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


BASE = f'include = ["{CONFIG_DIR / "targets_default.toml"}"]\n[goal]\nposition_m = [0, 0, -1]\n'


def test_negative_gain_names_file_and_key(tmp_path):
    p = write(tmp_path, BASE + "[gains]\nk = -1\nsigma = 1\nc = 1\nlambda = 1\n")
    with pytest.raises(ConfigError) as e:
        load(ControlConfig, p)
    assert str(p) in str(e.value) and "gains.k" in str(e.value) and "greater than 0" in str(e.value)


def test_unknown_key_is_called_a_typo(tmp_path):
    p = write(tmp_path, BASE + "[gains]\nk = 1\nsigma = 1\nc = 1\nlambda = 1\nkk = 2\n")
    with pytest.raises(ConfigError, match=r"gains\.kk: unknown key"):
        load(ControlConfig, p)


def test_missing_key_is_named(tmp_path):
    p = write(tmp_path, BASE + "[gains]\nk = 1\nsigma = 1\nc = 1\n")
    with pytest.raises(ConfigError, match=r"gains\.lambda: required key is missing"):
        load(ControlConfig, p)


def test_malformed_toml_names_the_file(tmp_path):
    p = write(tmp_path, "[gains\nk = 1\n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        load(ControlConfig, p)


def test_missing_file_is_a_clear_error(tmp_path):
    with pytest.raises(ConfigError, match="no such config file"):
        load(ControlConfig, tmp_path / "nope.toml")


def test_include_cycle_is_detected(tmp_path):
    write(tmp_path, 'include = ["b.toml"]\n', "a.toml")
    write(tmp_path, 'include = ["a.toml"]\n', "b.toml")
    with pytest.raises(ConfigError, match="include cycle"):
        read_toml(tmp_path / "a.toml")


def test_goal_needs_exactly_one_form(tmp_path):
    p = write(tmp_path, BASE.replace("position_m = [0, 0, -1]", "position_m = [0, 0, -1]\nq_star = [0, 0, 3.88]")
              + "[gains]\nk = 1\nsigma = 1\nc = 1\nlambda = 1\n")
    with pytest.raises(ConfigError, match="exactly one"):
        load(ControlConfig, p)


def test_non_finite_values_are_rejected(tmp_path):
    p = write(tmp_path, BASE + "[gains]\nk = nan\nsigma = 1\nc = 1\nlambda = 1\n")
    with pytest.raises(ConfigError, match="gains.k"):
        load(ControlConfig, p)


def test_the_flow_estimator_is_differenced_unless_asked_and_named_when_wrong(tmp_path):
    gains = "[gains]\nk = 1\nsigma = 1\nc = 1\nlambda = 1\n"
    assert load(ControlConfig, write(tmp_path, BASE + gains)).estimator.flow_estimator == \
        "differenced"
    p = write(tmp_path, BASE + gains + '[estimator]\nflow_estimator = "imu"\n')
    assert load(ControlConfig, p).estimator.flow_estimator == "imu"
    p = write(tmp_path, BASE + gains + '[estimator]\nflow_estimator = "kalman"\n')
    with pytest.raises(ConfigError, match=r"estimator\.flow_estimator"):
        load(ControlConfig, p)


def test_the_paper_and_unshaped_profiles_switch_every_extension_off(tmp_path):
    """They are laid over companion_default.toml, which includes the tuned profile: every
    extension the tuned profile adds must be switched off again by name."""
    from companion.service.config import load_companion_config

    for name in ("gains_paper.toml", "gains_unshaped.toml"):
        flight = tmp_path / f"{name}.flight.toml"
        base = CONFIG_DIR / "companion_default.toml"
        flight.write_text(f'include = ["{base}", "{CONFIG_DIR / name}"]\n')
        cfg = load_companion_config(flight)
        assert not cfg.integral.enabled, name
        assert not cfg.disturbance_observer.enabled, name
        assert not cfg.approach.enabled, name
