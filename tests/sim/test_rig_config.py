"""Rig config: the shipped file loads; every invalid value is refused naming file, field, value
and the allowed range (table-driven); --set overrides parse as TOML values."""

from __future__ import annotations

from pathlib import Path

import pytest

from drivers.config import ConfigError, apply_overrides, load_rig_config


def test_shipped_rig_toml_loads_with_the_myrio_ranges(repo_root: Path) -> None:
    cfg = load_rig_config(repo_root / "configs" / "rig.toml")
    assert cfg.endpoints.is_loopback()
    assert (cfg.daq.ai_range("ai_sensor").low_v, cfg.daq.ai_range("ai_sensor").high_v) == (-10.0, 10.0)
    assert (cfg.daq.ai_range("ai_monitor").low_v, cfg.daq.ai_range("ai_monitor").high_v) == (0.0, 5.0)
    assert cfg.daq.ao_range("ao0").high_v == 5.0
    assert cfg.watchdog.timeout_s + cfg.watchdog.ramp_s <= 0.5


@pytest.mark.parametrize("override,expect", [
    ("hal.pzt_max_v=130.5e3", ["hal.pzt_max_v", "130500", "[0, 150]"]),
    ("hal.pzt_min_v=5", ["hal.pzt_min_v", "5", "[-30, 0]"]),
    ("sim.offset_mm=7.5", ["sim.offset_mm", "7.5", "[0, 7]"]),
    ("sim.preload_n=-1", ["sim.preload_n", "-1", "[0, 200]"]),
    ("sim.sample_rate_hz=600000", ["sim.sample_rate_hz", "600000", "[1000, 500000]"]),
    ("daq.ai_aggregate_max_sps=600000", ["daq.ai_aggregate_max_sps", "600000", "500000"]),
    ("daq.ao_aggregate_max_sps=400000", ["daq.ao_aggregate_max_sps", "400000", "345000"]),
    ("endpoints.daq_port=80", ["endpoints.daq_port", "80", "[1024, 65535]"]),
    ("daq.ai.ai_sensor.pin=5", ["daq.ai.ai_sensor.pin", "5", "[0, 3]"]),
    ("daq.ai.ai_sensor.pin=3", ["ai_sensor.pin", "3", "[0, 1]", "connector C"]),
    ("sim.pace=\"slow\"", ["sim.pace", "'slow'", "realtime"]),
    ("watchdog.timeout_s=0.45", ["watchdog", "0.55", "[0, 0.5]"]),
    ("sensor.sensitivity_um_per_v=0", ["sensor.sensitivity_um_per_v", "0", "range"]),
    ("sim.block_samples=8", ["sim.block_samples", "8", "[16, 65536]"]),
    ("hal.bogus=1", ["hal.bogus", "unknown field"]),
])
def test_invalid_values_are_refused_with_file_field_value_and_range(
        repo_root: Path, override: str, expect: list[str]) -> None:
    path = repo_root / "configs" / "rig.toml"
    with pytest.raises(ConfigError) as info:
        load_rig_config(path, [override])
    text = str(info.value)
    assert str(path) in text
    for part in expect:
        assert part in text, f"{part!r} not in {text!r}"


def test_bad_file_names_the_file(tmp_path: Path) -> None:
    p = tmp_path / "rig.toml"
    p.write_text("[hal]\npzt_max_v = 500\n")
    with pytest.raises(ConfigError, match=r"rig\.toml: hal\.pzt_max_v: Value of 500"):
        load_rig_config(p)
    with pytest.raises(ConfigError, match="cannot read"):
        load_rig_config(tmp_path / "missing.toml")


def test_apply_overrides_parses_toml_values_and_refuses_bad_syntax() -> None:
    out = apply_overrides({"sim": {"seed": 1}}, ["sim.seed=5", "sim.pace=fast", "a.b.c=[1, 2]"])
    assert out == {"sim": {"seed": 5, "pace": "fast"}, "a": {"b": {"c": [1, 2]}}}
    with pytest.raises(ConfigError):
        apply_overrides({}, ["novalue"])
    with pytest.raises(ConfigError):
        apply_overrides({"sim": {"seed": 1}}, ["sim.seed.x=1"])
