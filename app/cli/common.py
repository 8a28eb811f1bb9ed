"""Helpers shared by the sub-commands: JSON output and user-facing errors."""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import numpy as np


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return _jsonable(value.item())
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def print_json(obj: dict[str, Any]) -> None:
    """Print one JSON object on stdout (NaN/inf become null, numpy values become plain ones)."""
    sys.stdout.write(json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")
    sys.stdout.flush()


def fail(message: str, code: int = 2) -> int:
    """Print a one-line error for the user (no traceback) and return an exit code."""
    print(f"stagelab: error: {message}", file=sys.stderr)
    return code
