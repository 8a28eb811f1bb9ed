"""The Python API for notebooks and scripts: a protocol object in, a run record out.

    from app.api import run_protocol
    from app.protocols import Staircase
    result = run_protocol(Staircase(dwell_s=0.05), sim=True, sim_preload_n=10, sim_offset_mm=0)
    result.results["max_displacement_um"], result.file

    results = run_experiment("paper-campaign", sim=True)     # an experiment file, by name or path

Each call opens a rig session (on the simulated rig: starts the embedded rig at fast pace) and
closes it afterwards, unless an open `session` is given. A KeyboardInterrupt (the notebook's
stop button) is an emergency stop: the output ramps to 0 V, the amplifier is disabled, the
record ends as aborted, and the interrupt is raised again.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from app.config import ExperimentFile, load_experiment
from app.engine import RunEngine, RunHandle, RunResult
from app.protocols import CheckReport, check
from app.rig_session import RigSession, open_rig
from drivers.config import RigConfig, load_rig_config

DEFAULT_OUT_DIR = Path("runs")


def _wait(engine: RunEngine, handle: RunHandle) -> RunResult | list[RunResult]:
    try:
        while True:
            try:
                return handle.wait(timeout_s=0.2)
            except TimeoutError:
                continue
    except KeyboardInterrupt:
        engine.emergency_stop()
        handle.wait(timeout_s=30.0)
        raise


def run_protocol(
    protocol: Any,
    *,
    rig: RigConfig | str | Path | None = None,
    sim: bool | None = True,
    sim_preload_n: float | None = None,
    sim_offset_mm: float | None = None,
    seed: int | None = None,
    out_dir: str | Path = DEFAULT_OUT_DIR,
    session: RigSession | None = None,
    metadata: dict[str, Any] | None = None,
    **engine_kw: Any,
) -> RunResult | list[RunResult]:
    """Run one protocol (or a campaign → a list of results) and return its result.

    rig: a RigConfig or rig.toml path (default configs/rig.toml). sim: start the embedded
    simulated rig (True), connect the configured backends (False), or decide from the config
    (None). sim_preload_n / sim_offset_mm / seed: the simulated rig's scenario. out_dir: where
    the records go. session: an already open session to use (left open). engine_kw: RunEngine
    options (on_separation="abort", criterion_policy="refuse", ...).
    """
    own = session is None
    if session is None:
        session = open_rig(rig, sim=sim, pace="fast", sim_offset_mm=sim_offset_mm,
                           sim_preload_n=sim_preload_n, seed=seed)
    try:
        engine = RunEngine(session, Path(out_dir), **engine_kw)
        handle = engine.start(protocol, metadata=metadata)
        return _wait(engine, handle)
    finally:
        if own:
            session.close()


def run_experiment(
    path: str | Path,
    *,
    overrides: list[str] | None = None,
    rig: RigConfig | str | Path | None = None,
    sim: bool | None = True,
    sim_preload_n: float | None = None,
    sim_offset_mm: float | None = None,
    seed: int | None = None,
    out_dir: str | Path = DEFAULT_OUT_DIR,
    session: RigSession | None = None,
) -> list[RunResult]:
    """Run an experiment file (configs/experiments/NAME.toml or a path); always a list."""
    exp: ExperimentFile = load_experiment(path, overrides)
    own = session is None
    if session is None:
        session = open_rig(
            rig, sim=sim, pace="fast",
            sim_offset_mm=sim_offset_mm if sim_offset_mm is not None else exp.sim.offset_mm,
            sim_preload_n=sim_preload_n if sim_preload_n is not None else exp.sim.preload_n,
            seed=seed)
    try:
        engine = RunEngine.from_settings(session, Path(out_dir), exp.run)
        result = _wait(engine, engine.start(exp.protocol, metadata={"experiment": str(path)}))
        return result if isinstance(result, list) else [result]
    finally:
        if own:
            session.close()


def check_protocol(protocol: Any, *, rig: RigConfig | str | Path | None = None,
                   preload_n: float | None = None,
                   criterion_policy: str = "warn") -> CheckReport:
    """The pre-run checks for a protocol against a rig config, without opening the rig."""
    from app.rig_session import limits_from_rig_config

    cfg = rig if isinstance(rig, RigConfig) else load_rig_config(rig)
    rng = cfg.daq.ao_range(cfg.daq.amplifier_ao_channel)
    return check(protocol, limits_from_rig_config(cfg, rng.low_v, rng.high_v), preload_n,
                 criterion_policy=criterion_policy)  # type: ignore[arg-type]


__all__ = ["RunResult", "check_protocol", "open_rig", "run_experiment", "run_protocol"]
