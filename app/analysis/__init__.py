"""Analysis of recorded runs, the same way every time.

    from app.analysis import analyze
    results = analyze("staircase", data, meta)

`data`: channel name -> 1-D array (at least displacement_um and amplifier_v or command_v; an
optional sample_index column maps protocol sample indices to rows). `meta`: sample_rate_hz and the
compiled protocol's metadata (steps, cycle_starts, period_samples, ... see app/protocols), plus
optional `events` (the run's recorded events, for separation counts), `offset_mm` and
`preload_n` (for the model's prediction beside the measurement).

Every result is a JSON-able dict with the kind's named figures (max_displacement_um,
hysteresis_pct, amplitudes_um, separation_events, fnf_hz, damping_ratio, ...). NaN means "could
not be determined from this data" (printed as null in JSON).

Streaming (app.analysis.stream; docs/experiments.md "Analysis"): `StreamingAnalysis(kind, meta)`
is fed block by block (`feed(columns)`) and gives the same results at `result(late_meta)`
without holding the run; `analyze_record(path)` reads a record back in chunks through it.
`analyze` is the same code, fed the whole data at once.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from app.analysis.prediction import model_prediction
from app.analysis.record import read_record_info, record_chunks
from app.analysis.stream import KINDS, StreamingAnalysis, analyze_record, analyze_stream


def analyze(protocol_kind: str, data: dict[str, np.ndarray], meta: dict[str, Any]) -> dict[str, Any]:
    """Analyse one run of the given protocol kind; add the model's prediction when possible."""
    return analyze_stream(protocol_kind, data, meta)


def meta_for_run(metadata: dict[str, Any], sample_rate_hz: float,
                 events: list[dict[str, Any]] | None = None) -> dict[str, Any]:
    """Build the analysis meta for a recorded run from its stored metadata.

    Uses the compiled protocol's metadata if the record holds it (metadata["protocol_meta"]),
    else compiles the stored protocol_config again (compilation is deterministic), and adds the
    offset, the preload estimate and the recorded events.
    """
    meta: dict[str, Any] = {}
    stored = metadata.get("protocol_meta") or metadata.get("compiled_meta")
    if isinstance(stored, dict) and stored:
        meta.update(stored)
    else:
        cfg = metadata.get("protocol_config") or {}
        if cfg.get("kind"):
            from app.protocols import parse_protocol

            proto = parse_protocol(cfg)
            compile_fn = getattr(proto, "compile", None)
            if compile_fn is not None:
                meta.update(compile_fn(sample_rate_hz).metadata)
    meta["sample_rate_hz"] = float(sample_rate_hz)
    if metadata.get("offset_mm") is not None:
        meta.setdefault("offset_mm", float(metadata["offset_mm"]))
    preload = metadata.get("preload")
    if isinstance(preload, dict) and preload.get("preload_n") is not None:
        meta.setdefault("preload_n", float(preload["preload_n"]))
    if isinstance(metadata.get("stage_config"), dict):
        meta.setdefault("stage_config", metadata["stage_config"])
    if events is not None:
        meta["events"] = events
    return meta


__all__ = ["KINDS", "StreamingAnalysis", "analyze", "analyze_record", "meta_for_run",
           "model_prediction", "read_record_info", "record_chunks"]
