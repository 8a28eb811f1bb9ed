"""Every invalid config value is refused with the file, the field, the value and the allowed range.

Table-driven from the models themselves: every bounded field of configs/rig.toml (RigConfig) and
of every experiment file (the protocol, [run] and [sim] tables) is walked through its JSON
schema; for each bound a value just beyond it is written into a copy of the file AND given as
``--set section.field=value``; the refusal must name all four. Enumerations (Literal fields) and
string patterns must name the value and the allowed choices.
"""

from __future__ import annotations

import math
import tomllib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from app.config import EXPERIMENTS_DIR, ExperimentFile, load_experiment
from app.config import ConfigError as ExperimentConfigError
from drivers.config import DEFAULT_RIG_TOML, ConfigError, RigConfig, load_rig_config

# ------------------------------------------------------------------------------------------------
# Walking a model's JSON schema into (field, invalid value, allowed) rows
# ------------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Row:
    field: str  # dotted, as in --set
    value: Any  # the invalid value
    allowed: tuple[str, ...]  # strings of which at least one form must appear (bounds, choices)
    kind: str  # "range" | "choice" | "length" | "pattern"

    def __str__(self) -> str:
        return f"{self.field}={self.value!r}"


def _resolve(node: dict[str, Any], defs: dict[str, Any]) -> dict[str, Any]:
    while "$ref" in node:
        node = defs[node["$ref"].split("/")[-1]]
    if "anyOf" in node:  # Optional[X]: the non-null branch carries the bounds
        branches = [b for b in node["anyOf"] if b.get("type") != "null"]
        if len(branches) == 1:
            return _resolve(branches[0], defs)
    if "allOf" in node and len(node["allOf"]) == 1:
        return _resolve(node["allOf"][0], defs)
    return node


def _fmt(x: float) -> str:
    return f"{x:.0f}" if float(x).is_integer() and abs(x) < 1e15 else f"{x:g}"


def _rows(schema: dict[str, Any], defs: dict[str, Any], prefix: str) -> Iterator[Row]:
    node = _resolve(schema, defs)
    props = node.get("properties")
    if props is not None:
        for name, sub in props.items():
            yield from _rows(sub, defs, f"{prefix}.{name}" if prefix else name)
        return
    is_int = node.get("type") == "integer"
    lo = node.get("minimum", node.get("exclusiveMinimum"))
    hi = node.get("maximum", node.get("exclusiveMaximum"))
    if lo is not None or hi is not None:
        span = (hi - lo) if lo is not None and hi is not None else max(abs(lo or hi), 1.0)
        step = 1 if is_int else max(span * 0.1, 1e-3)
        bounds = tuple(_fmt(b) for b in (lo, hi) if b is not None)
        if lo is not None:
            v = lo if "exclusiveMinimum" in node else lo - step
            yield Row(prefix, int(v) if is_int else float(v), bounds, "range")
        if hi is not None:
            v = hi if "exclusiveMaximum" in node else hi + step
            yield Row(prefix, int(v) if is_int else float(v), bounds, "range")
    elif "enum" in node:
        bad: Any = "not-an-option" if isinstance(node["enum"][0], str) else 80
        if bad in node["enum"]:
            bad = 81
        yield Row(prefix, bad, tuple(str(e) for e in node["enum"]), "choice")
    elif "const" in node:
        return
    elif node.get("type") == "string" and node.get("minLength"):
        yield Row(prefix, "", (str(node["minLength"]),), "length")
    elif node.get("type") == "string" and "pattern" in node:
        yield Row(prefix, "middle", (node["pattern"],), "pattern")


def _value_forms(v: Any) -> set[str]:
    if isinstance(v, str):
        return {repr(v), v} if v else {"''", '""'}
    forms = {repr(v), str(v), _fmt(v)}
    if isinstance(v, float) and v.is_integer():
        forms.add(str(int(v)))
    return forms


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, float):
        assert math.isfinite(v)
        return repr(v)
    return str(v)


def dump_toml(data: dict[str, Any]) -> str:
    """A minimal TOML writer for config dicts: scalars, lists of scalars, tables, array tables."""
    out: list[str] = []

    def table(d: dict[str, Any], path: list[str]) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)
                   and not (isinstance(v, list) and v and isinstance(v[0], dict))}
        for k, v in scalars.items():
            if isinstance(v, list):
                out.append(f"{k} = [{', '.join(_toml_value(x) for x in v)}]")
            else:
                out.append(f"{k} = {_toml_value(v)}")
        for k, v in d.items():
            if isinstance(v, dict):
                out.append(f"\n[{'.'.join([*path, k])}]")
                table(v, [*path, k])
            elif isinstance(v, list) and v and isinstance(v[0], dict):
                for item in v:
                    out.append(f"\n[[{'.'.join([*path, k])}]]")
                    table(item, [*path, k])

    table(data, [])
    return "\n".join(out) + "\n"


def set_path(data: dict[str, Any], dotted: str, value: Any) -> dict[str, Any]:
    import copy

    out = copy.deepcopy(data)
    node: Any = out
    parts = dotted.split(".")
    for p in parts[:-1]:
        node = node[int(p)] if isinstance(node, list) else node.setdefault(p, {})
    if isinstance(node, list):
        node[int(parts[-1])] = value
    else:
        node[parts[-1]] = value
    return out


def _bound_forms(text: str) -> set[str]:
    """A bound as written in a message: in full, or in %g form when that form is exact."""
    forms = {text}
    try:
        x = float(text)
    except ValueError:
        return forms
    if float(f"{x:g}") == x:  # 1e+06 is exact; 1.07374e+09 for 1073741824 is not
        forms.add(f"{x:g}")
    return forms


def _field_named(message: str, field: str) -> bool:
    """The dotted field, or its section and its leaf name (a table-level rule's message)."""
    if field in message:
        return True
    section, _, rest = field.partition(".")
    leaf = field.rsplit(".", 1)[-1]
    return bool(rest) and f"{section}:" in message and leaf in message


def assert_names_all_four(message: str, source: str, row: Row) -> None:
    """File, field, value and allowed range/choices are all in the refusal."""
    assert source in message, f"file {source!r} missing from: {message}"
    assert _field_named(message, row.field), f"field {row.field!r} missing from: {message}"
    forms = _value_forms(row.value)
    assert any(f in message for f in forms), f"value {row.value!r} missing from: {message}"
    missing = [a for a in row.allowed if not any(f in message for f in _bound_forms(a))]
    assert not missing, f"allowed {row.allowed} ({missing} missing) not in: {message}"


# ------------------------------------------------------------------------------------------------
# configs/rig.toml
# ------------------------------------------------------------------------------------------------

_rig_schema = RigConfig.model_json_schema()
RIG_ROWS = list(_rows(_rig_schema, _rig_schema.get("$defs", {}), ""))
#: Fields inside dict-valued tables (channels by name) and cross-field rules, by hand.
RIG_EXTRA_ROWS = [
    Row("daq.ai.ai_sensor.pin", 7, ("0", "3"), "range"),
    Row("daq.ai.ai_sensor.connector", "D", ("A", "B", "C"), "choice"),
    Row("daq.ao.ao0.pin", 2, ("0", "1"), "range"),
    Row("daq.ao.ao0.connector", "Z", ("A", "B", "C"), "choice"),
    Row("daq.ai.ai_monitor.source", "thermometer", ("sensor", "amplifier_monitor", "ground"),
        "choice"),
]
RIG_DATA = tomllib.loads(DEFAULT_RIG_TOML.read_text())


def test_the_table_covers_every_section_of_rig_toml() -> None:
    sections = {r.field.split(".")[0] for r in RIG_ROWS}
    assert {"endpoints", "daq", "hal", "sensor", "amplifier", "torque", "sim", "watchdog",
            "server"} <= sections, sections
    assert len(RIG_ROWS) >= 60


@pytest.mark.parametrize("row", RIG_ROWS + RIG_EXTRA_ROWS, ids=str)
def test_rig_toml_value_refused_in_file(tmp_path: Path, row: Row) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(dump_toml(set_path(RIG_DATA, row.field, row.value)))
    with pytest.raises(ConfigError) as exc:
        load_rig_config(path)
    assert_names_all_four(str(exc.value), str(path), row)


@pytest.mark.parametrize("row", RIG_ROWS + RIG_EXTRA_ROWS, ids=str)
def test_rig_set_override_refused(row: Row) -> None:
    with pytest.raises(ConfigError) as exc:
        load_rig_config(DEFAULT_RIG_TOML, [f"{row.field}={_toml_value(row.value)}"])
    assert_names_all_four(str(exc.value), str(DEFAULT_RIG_TOML), row)


def test_the_shipped_rig_toml_and_its_round_trip_are_valid(tmp_path: Path) -> None:
    """The writer used above is faithful: the unmodified file round-trips and validates."""
    path = tmp_path / "rig.toml"
    path.write_text(dump_toml(RIG_DATA))
    assert load_rig_config(path) == load_rig_config(DEFAULT_RIG_TOML)


# Cross-field rules: the refusal names the fields involved, the offending value and the limit.
def test_rig_watchdog_heartbeat_must_be_at_most_half_the_timeout() -> None:
    row = Row("watchdog.heartbeat_period_s", 0.2, ("0.15",), "range")
    with pytest.raises(ConfigError) as exc:
        load_rig_config(DEFAULT_RIG_TOML, [f"{row.field}={_toml_value(row.value)}"])
    assert_names_all_four(str(exc.value), str(DEFAULT_RIG_TOML), row)


def test_rig_watchdog_time_to_safe_state_is_bounded() -> None:
    """timeout_s + ramp_s ≤ safe_state_max_s (default 0.5 s): the sum is what is out of range."""
    with pytest.raises(ConfigError) as exc:
        load_rig_config(DEFAULT_RIG_TOML, ["watchdog.timeout_s=0.45"])
    msg = str(exc.value)
    for part in (str(DEFAULT_RIG_TOML), "watchdog", "timeout_s", "ramp_s", "0.55", "0.5"):
        assert part in msg, f"{part!r} missing from: {msg}"


def test_rig_pzt_min_must_be_below_max() -> None:
    with pytest.raises(ConfigError) as exc:
        load_rig_config(DEFAULT_RIG_TOML, ["hal.pzt_min_v=0", "hal.pzt_max_v=0"])
    msg = str(exc.value)
    assert str(DEFAULT_RIG_TOML) in msg and "pzt_min_v" in msg and "pzt_max_v" in msg


def test_rig_bad_set_syntax_is_refused() -> None:
    for item in ("hal.pzt_max_v", "=3", "hal..x=1", "hal.pzt_max_v=nan", "hal.pzt_max_v=inf"):
        with pytest.raises(ConfigError) as exc:
            load_rig_config(DEFAULT_RIG_TOML, [item])
        assert item.split("=")[0] in str(exc.value) or "--set" in str(exc.value)


def test_rig_unknown_field_is_refused_with_its_name(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_text(dump_toml(set_path(RIG_DATA, "hal.pzt_max_volts", 90.0)))
    with pytest.raises(ConfigError) as exc:
        load_rig_config(path)
    msg = str(exc.value)
    assert str(path) in msg and "hal.pzt_max_volts" in msg and "90" in msg


# ------------------------------------------------------------------------------------------------
# configs/experiments/*.toml
# ------------------------------------------------------------------------------------------------

EXPERIMENT_FILES = sorted(EXPERIMENTS_DIR.glob("*.toml"))


def _experiment_rows(path: Path) -> list[Row]:
    """Rows for the file's own protocol (and for each item of a campaign) plus [run] and [sim]."""
    data = tomllib.loads(path.read_text())
    exp = load_experiment(path)
    rows: list[Row] = []
    for section, model in (("run", type(exp.run)), ("sim", type(exp.sim))):
        sch = model.model_json_schema()
        rows += list(_rows(sch, sch.get("$defs", {}), section))
    protocol = exp.protocol
    items = getattr(protocol, "items", None)
    if items is None:
        sch = type(protocol).model_json_schema()
        rows += list(_rows(sch, sch.get("$defs", {}), "protocol"))
    else:
        seen: set[str] = set()
        for i, item in enumerate(items):
            kind = getattr(item, "kind", type(item).__name__)
            if kind in seen:
                continue
            seen.add(kind)
            sch = type(item).model_json_schema()
            rows += list(_rows(sch, sch.get("$defs", {}), f"protocol.items.{i}"))
    assert data  # the file parsed
    return [r for r in rows if not r.field.endswith(".kind")]


EXPERIMENT_ROWS = [(p, r) for p in EXPERIMENT_FILES for r in _experiment_rows(p)]


def test_every_experiment_file_is_covered() -> None:
    assert len(EXPERIMENT_FILES) >= 5
    assert {p for p, _ in EXPERIMENT_ROWS} == set(EXPERIMENT_FILES)
    assert len(EXPERIMENT_ROWS) >= 50


@pytest.mark.parametrize("path,row", EXPERIMENT_ROWS, ids=lambda x: x.name if isinstance(x, Path)
                         else str(x))
def test_experiment_value_refused_in_file_and_by_set(tmp_path: Path, path: Path, row: Row) -> None:
    data = tomllib.loads(path.read_text())
    bad = tmp_path / path.name
    bad.write_text(dump_toml(set_path(data, row.field, row.value)))
    with pytest.raises(ExperimentConfigError) as exc:
        load_experiment(bad)
    assert_names_all_four(str(exc.value), path.name, row)
    with pytest.raises(ExperimentConfigError) as exc2:
        load_experiment(path, [f"{row.field}={_toml_value(row.value)}"])
    assert_names_all_four(str(exc2.value), path.name, row)


def test_experiment_round_trip_is_valid(tmp_path: Path) -> None:
    for path in EXPERIMENT_FILES:
        out = tmp_path / path.name
        out.write_text(dump_toml(tomllib.loads(path.read_text())))
        assert load_experiment(out) == load_experiment(path)
    assert ExperimentFile  # the model the files validate against
