"""Parameter loading and validation at the boundary: errors name file, field, value and range."""

from __future__ import annotations

from pathlib import Path

import pytest

from sim_device.model.params import (
    ChainParams,
    ModelConfigError,
    check_range,
    default_stage_config_path,
    load_chain_params,
    load_stage_params,
)


def test_default_file_loads_and_is_calibrated() -> None:
    stage = load_stage_params()
    chain = load_chain_params()
    assert default_stage_config_path().name == "stage.toml"
    assert stage.lever_ratio == pytest.approx(10.8)
    assert chain.gain_v_per_v == 20.0
    text = default_stage_config_path().read_text()
    assert "WRITTEN BY `stagelab model calibrate`" in text


def _with_replaced(tmp_path: Path, old: str, new: str) -> Path:
    text = default_stage_config_path().read_text()
    assert old in text
    p = tmp_path / "stage.toml"
    p.write_text(text.replace(old, new, 1))
    return p


def test_bad_value_names_file_field_value_and_range(tmp_path: Path) -> None:
    p = _with_replaced(tmp_path, "stage_damping_ratio = 0.05", "stage_damping_ratio = 1.5")
    with pytest.raises(ModelConfigError) as err:
        load_stage_params(p)
    msg = str(err.value)
    assert str(p) in msg and "stage_damping_ratio" in msg and "1.5" in msg and "< 1" in msg


def test_stiffness_must_grow_with_offset(tmp_path: Path) -> None:
    stage = load_stage_params()
    k1 = stage.stage_linear_stiffness_n_per_um
    old = f"stage_linear_stiffness_n_per_um = [{k1[0]!r}, {k1[1]!r}, {k1[2]!r}]"
    p = _with_replaced(tmp_path, old, f"stage_linear_stiffness_n_per_um = [{k1[2]!r}, "
                                      f"{k1[1]!r}, {k1[0]!r}]")
    with pytest.raises(ModelConfigError, match="non-decreasing"):
        load_stage_params(p)


def test_missing_file_and_bad_chain(tmp_path: Path) -> None:
    with pytest.raises(ModelConfigError, match="no such file"):
        load_stage_params(tmp_path / "nope.toml")
    p = _with_replaced(tmp_path, "output_low_v = -30.0", "output_low_v = 200.0")
    with pytest.raises(ModelConfigError, match="output_low_v"):
        load_chain_params(p)
    with pytest.raises(ValueError, match="output_high_v"):
        ChainParams(output_high_v=-20.0)


def test_check_range_rejects_and_names_the_range() -> None:
    assert check_range("preload_n", 5.0, 0.0, 50.0, "N") == 5.0
    with pytest.raises(ValueError, match=r"value of 130 V is not in range \[0, 100\] V"):
        check_range("voltage_v", 130.0, 0.0, 100.0, "V")
    with pytest.raises(ValueError):
        check_range("voltage_v", float("nan"), 0.0, 100.0, "V")
