"""The protocols the console offers, and how their results and checks are put into words.

The protocol models come from app.protocols (the same pydantic models the command line uses), so
the console's form applies exactly the same validation. Results and check reports are read
structurally (attributes or dict keys), so the console shows whatever the engine reports.
"""

from __future__ import annotations

import importlib
import math
import tomllib
from collections.abc import Callable
from pathlib import Path
from typing import Any

from pydantic import BaseModel

from app.cli.common import fmt_value, max_displacement_um  # noqa: F401 - the console's too
from app.config import EXPERIMENTS_DIR

CAMPAIGN = "campaign"

DEFAULT_CAMPAIGN = EXPERIMENTS_DIR / "paper-campaign.toml"

#: "characterise this rig" in the picker: the experiment file whose records `stagelab identify`
#: fits the model to (docs/identification.md).
CHARACTERISE = "characterise"
CHARACTERISE_FILE = EXPERIMENTS_DIR / "characterise.toml"

#: Result keys shown first, in this order, with their labels.
RESULT_KEYS = (
    ("max_displacement_um", "max displacement (µm)"),
    ("hysteresis_pct", "hysteresis (% of span)"),
    ("linearity_pct", "linearity (% of span)"),
    ("fnf_hz", "first natural frequency (Hz)"),
    ("damping_ratio", "damping ratio"),
    ("separation_events", "separation events"),
    ("detected_separations", "separations detected live"),
    ("preload_fit_n", "preload fitted on the run (N)"),
    ("model_fit_rms_um", "model fit, rms (µm)"),
    ("amplitudes_um", "per-cycle amplitudes (µm)"),
    ("ringing_hz", "ringing (Hz)"),
)


def protocol_models() -> dict[str, type[BaseModel]]:
    """kind -> pydantic model for every protocol app.protocols registers (PROTOCOL_KINDS, in
    its order): a protocol added there appears in the picker. Campaigns come from files."""
    from app.protocols import PROTOCOL_KINDS

    return {kind: cls for kind, cls in PROTOCOL_KINDS.items()
            if kind != CAMPAIGN and isinstance(cls, type) and issubclass(cls, BaseModel)}


def default_campaign_loader() -> Callable[[Path], Any] | None:
    """The experiment-file loader of app.config, if present (campaign files)."""
    try:
        module = importlib.import_module("app.config")
    except ModuleNotFoundError:
        return None
    for name in ("load_experiment", "load_experiment_file", "load_protocol_file"):
        fn = getattr(module, name, None)
        if callable(fn):
            return fn  # type: ignore[no-any-return]
    return None


def load_campaign_file(path: Path, model: type[BaseModel] | None) -> Any:
    """Fallback campaign loader: a TOML file validated by the Campaign model."""
    if model is None:
        raise ValueError("no Campaign model in app.protocols")
    with open(path, "rb") as fh:
        data = tomllib.load(fh)
    body = data.get("campaign", data)
    return model.model_validate(body)


def result_lines(results: dict[str, Any], max_lines: int = 16) -> list[tuple[str, str]]:
    """(label, value) for a run's analysis results: the known keys first, then the rest."""
    out = []
    seen = set()
    for key, label in RESULT_KEYS:
        if key in results:
            out.append((label, fmt_value(results[key])))
            seen.add(key)
    for key, value in results.items():
        # Then the other scalars; curves and tables belong in the report, not on this screen.
        if key not in seen and isinstance(value, (int, float, str)) and len(out) < max_lines:
            out.append((label_of(key), fmt_value(value)))
    return out


#: Unit of a name's suffix, longest first (the names carry their units: style.md).
_SUFFIX_UNITS = (("_n_per_um", "N/µm"), ("_um_per_v", "µm/V"), ("_v_per_s", "V/s"),
                 ("_um", "µm"), ("_mm", "mm"), ("_hz", "Hz"), ("_pct", "%"), ("_nm", "N·m"),
                 ("_ms", "ms"), ("_n", "N"), ("_s", "s"), ("_v", "V"))


def label_of(key: str) -> str:
    """A result or state key in words: `gap_samples` -> 'gap samples', `fnf_hz` -> 'fnf (Hz)'."""
    for suffix, unit in _SUFFIX_UNITS:
        if key.endswith(suffix) and len(key) > len(suffix):
            return f"{key[: -len(suffix)].replace('_', ' ')} ({unit})"
    return key.replace("_", " ")


#: Decimal places of a state value by its unit (sensible digits for a reading).
_STATE_DECIMALS = {"µm": 2, "mm": 2, "N": 2, "V": 2, "N·m": 4, "Hz": 0, "s": 3, "%": 1}


def _labelled(key: str, value: Any) -> tuple[str, str]:
    """(label without the unit, value with it) of one state entry."""
    label = label_of(key)
    unit = label[label.rfind("(") + 1:-1] if label.endswith(")") else ""
    if unit:
        label = label[: label.rfind(" (")]
    if (isinstance(value, float) and math.isfinite(value) and unit in _STATE_DECIMALS):
        text = f"{value:.{_STATE_DECIMALS[unit]}f}"
        if text.startswith("-") and float(text) == 0.0:
            text = text[1:]  # -0.00 µm is 0.00 µm
    else:
        text = fmt_value(value)
    return label, f"{text} {unit}" if unit and text != "—" else text


def state_lines(state: dict[str, Any]) -> list[tuple[str, str]]:
    """(label, value) for the simulated rig's state: units from the names, sensible digits,
    flags in words, nested tables (faults, watchdog) flattened to their entries."""
    out: list[tuple[str, str]] = []
    for key, value in state.items():
        if isinstance(value, dict):
            on = [k.replace("_", " ") for k, v in value.items() if v is True]
            rest = {k: v for k, v in value.items() if not isinstance(v, bool)}
            if on or not rest:
                out.append((label_of(key), ", ".join(on) if on else "none"))
            for k, v in rest.items():
                label, text = _labelled(k, v)
                out.append((f"{label_of(key)}: {label}", text))
            continue
        out.append(_labelled(key, value))
    return out


def level_range(values: Any, spec: str = ".1f") -> str:
    """'min–max' of a signal's newest samples (one number when they do not differ at spec)."""
    import numpy as np

    arr = np.asarray(values, dtype=float)
    arr = arr[np.isfinite(arr)]
    if not arr.size:
        return "—"
    lo, hi = f"{float(arr.min()):{spec}}", f"{float(arr.max()):{spec}}"
    return lo if lo == hi else f"{lo}–{hi}"


def separation_count(results: dict[str, Any], events: list[Any] | None) -> int:
    """Separation events of a run, from its results or from its event list."""
    value = results.get("separation_events", results.get("detected_separations"))
    if isinstance(value, bool):
        return int(value)
    if isinstance(value, (int, float)):
        return int(value)
    if isinstance(value, (list, tuple)):
        return len(value)
    if isinstance(value, dict) and "count" in value:
        return int(value["count"])
    return len(events or [])


def _get(obj: Any, key: str, default: Any = None) -> Any:
    if isinstance(obj, dict):
        return obj.get(key, default)
    return getattr(obj, key, default)


def advice_headline(advice: Any) -> str:
    """The preload advisor's answer in a few words (app.maps.advise.Advice, or a campaign's
    overall), for the top of the checks pane; '' when the report has none."""
    if advice is None:
        return ""
    top = _get(advice, "overall", advice)
    preload_n = _get(top, "preload_n")
    if not isinstance(preload_n, (int, float)):
        return ""
    source = _get(_get(top, "source"), "kind", "")
    if not math.isfinite(preload_n):
        return f"recommended preload: none keeps contact under this drive ({source})"
    text = f"recommended preload: {preload_n:.3g} N"
    torque = _get(top, "torque")
    if torque is not None:
        k = float(_get(top, "coverage", 1.0))
        text += (f" = {_get(torque, 'torque_nm') * 1e3:.3g} ± "
                 f"{k * _get(torque, 'uncertainty_nm') * 1e3:.2g} mN·m")
    return f"{text} (threshold from the {source}; details under advice)"


def check_lines(report: Any) -> tuple[bool, list[tuple[str, str]]]:
    """(ok, [(level, text)]) for a pre-run CheckReport read structurally.

    level is "ok", "warning" or "error". A report is not ok if it says so or lists errors.
    """
    lines: list[tuple[str, str]] = []
    for attr in ("items", "checks", "findings", "messages"):
        items = _get(report, attr)
        if isinstance(items, (list, tuple)) and items:
            for item in items:
                if isinstance(item, str):
                    lines.append(("ok", item))
                    continue
                level = str(_get(item, "level", _get(item, "severity", "")) or "")
                passed = _get(item, "ok", _get(item, "passed"))
                if not level:
                    level = "ok" if passed in (True, None) else "error"
                level = {"info": "ok", "pass": "ok", "warn": "warning", "fail": "error",
                         "refuse": "error", "refused": "error"}.get(level.lower(), level.lower())
                name = _get(item, "name", "")
                text = str(_get(item, "message", _get(item, "text", _get(item, "detail", item))))
                lines.append((level, f"{name}: {text}" if name else text))
            break
    if not lines:
        for attr, level in (("errors", "error"), ("warnings", "warning")):
            items = _get(report, attr)
            if isinstance(items, (list, tuple)):
                lines.extend((level, str(_get(i, "message", i))) for i in items)
    min_preload = _get(report, "min_preload_n")
    if isinstance(min_preload, (int, float)) and math.isfinite(min_preload):
        have = _get(report, "preload_estimate_n", _get(report, "preload_n"))
        text = f"minimum preload for this drive: {min_preload:.3g} N"
        if isinstance(have, (int, float)):
            text += f" (estimate {have:.3g} N)"
        if not any("minimum preload" in t for _, t in lines):
            lines.append(("ok", text))
    headline = advice_headline(_get(report, "advice"))
    if headline:
        lines.insert(0, ("ok", headline))
    ok_attr = _get(report, "ok", _get(report, "passed"))
    ok = bool(ok_attr) if ok_attr is not None else not any(lv == "error" for lv, _ in lines)
    if not lines:
        lines.append(("ok" if ok else "error", str(report)))
    return ok, lines
