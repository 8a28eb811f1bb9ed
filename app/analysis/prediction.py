"""The lumped model's prediction beside a measurement (sim_device.model is pure physics).

For a staircase: the static output at the top voltage for the run's offset Δy and preload; for a
sweep: the modal first natural frequency. Needs meta offset_mm and preload_n; returns None when
they or the model are not available.
"""

from __future__ import annotations

from typing import Any


def model_prediction(kind: str, meta: dict[str, Any]) -> dict[str, Any] | None:
    """Return {"max_displacement_um": ...} or {"fnf_hz": ...} from the model, or None."""
    offset_mm, preload_n = meta.get("offset_mm"), meta.get("preload_n")
    if offset_mm is None or preload_n is None or kind not in ("staircase", "sweep"):
        return None
    try:
        import sim_device.model as model
    except ImportError:
        return None
    if kind == "staircase":
        fn = getattr(model, "static_output_um", None)
        v = float(meta.get("v_max_v", 100.0))
        if fn is None:
            return None
        return {"max_displacement_um": float(fn(float(offset_mm), float(preload_n), v)),
                "offset_mm": offset_mm, "preload_n": preload_n, "voltage_v": v}
    fn = getattr(model, "first_natural_frequency_hz", None)
    if fn is None:
        return None
    return {"fnf_hz": float(fn(float(offset_mm), float(preload_n))),
            "offset_mm": offset_mm, "preload_n": preload_n}
