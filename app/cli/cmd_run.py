"""`stagelab run EXPERIMENT.toml`: a scripted, headless run (or campaign) of an experiment file.

    stagelab run configs/experiments/staircase.toml --sim --sim-preload-n 10 --json
    stagelab run paper-campaign --sim --out runs/ --set run.on_separation=abort

`--set section.field=value` overrides the experiment file's [protocol], [run] and [sim]
(offset_mm, preload_n) tables; any other section goes to the rig config (e.g.
`--set hal.pzt_max_v=90`, `--set sim.seed=3`). On a terminal a progress bar goes to stderr;
with --json exactly one JSON object goes to stdout:
`{"runs": [{"file", "protocol", "status", "abort_reason", "results": {...}}]}`.
`--dry-run` compiles and checks only (nothing moves, no rig is opened). Ctrl-C (SIGINT) or
SIGTERM aborts the run (the output ramps to 0 V, the amplifier is disabled and the record says
why); a second one is an emergency stop (latched). A rig whose emergency stop is latched is
refused until `--rearm` (the operator's explicit re-arm). A full disk stops the run with one
line; the record is kept up to there. Exit code 0 when every run completed, 1 otherwise.
"""

from __future__ import annotations

import argparse
import signal
import sys
import time
from pathlib import Path
from typing import Any

from app.cli.common import fail, print_json
from app.config import ConfigError, SimScenario, load_experiment
from drivers.errors import DeviceError

EXPERIMENT_SECTIONS = ("protocol", "run")


def register(subparsers: Any) -> None:
    p = subparsers.add_parser(
        "run", help="run an experiment file (protocol or campaign) headless",
        description="Run an experiment file headless: record, analyse, print the results.")
    p.add_argument("experiment", help="experiment TOML file (or a name in configs/experiments/)")
    p.add_argument("--rig", default=None, help="rig config (default configs/rig.toml)")
    p.add_argument("--sim", action="store_true",
                   help="start the embedded simulated rig (fast pace) for the run")
    p.add_argument("--sim-preload-n", type=float, default=None,
                   help="the simulated rig's true preload, N (overrides [sim] preload_n)")
    p.add_argument("--sim-offset-mm", type=float, default=None,
                   help="the simulated rig's offset Δy, mm (overrides [sim] offset_mm)")
    p.add_argument("--seed", type=int, default=None, help="the simulated rig's noise seed")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.FIELD=VALUE", help="override a config value (repeatable)")
    p.add_argument("--out", default="runs", help="directory for the records (default runs/)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--rearm", action="store_true",
                   help="re-arm a rig whose emergency stop is latched, then run (an explicit "
                        "operator decision: check the rig first)")
    p.add_argument("--dry-run", action="store_true",
                   help="compile and check only (rig limits, criterion); open no rig, move "
                        "nothing; exit 1 if the checks refuse it")
    p.set_defaults(func=cmd_run)


def _dry_run(args: argparse.Namespace, exp: Any, rig_cfg: Any, preload_n: float | None,
             offset_mm: float | None) -> int:
    """Compile and check the experiment against the rig config without opening the rig."""
    from app.protocols import check
    from app.rig_session import StageCriterion, limits_from_rig_config

    rng = rig_cfg.daq.ao_range(rig_cfg.daq.amplifier_ao_channel)
    try:
        model: Any = StageCriterion.load(Path(rig_cfg.sim.stage_params)
                                         if rig_cfg.sim.stage_params else None)
    except (OSError, ValueError) as exc:
        return fail(f"stage parameters: {exc}")
    rep = check(exp.protocol, limits_from_rig_config(rig_cfg, rng.low_v, rng.high_v),
                preload_n, model, criterion_policy=exp.run.criterion, offset_mm=offset_mm)
    if args.json:
        print_json({"check": rep.as_dict()})
    else:
        print(f"{rep.protocol}: {'ok' if rep.ok else 'REFUSED'}, {rep.duration_s:.2f} s, "
              f"minimum preload {rep.min_preload_n:.2f} N")
        for item in rep.items:
            if item.level != "ok":
                print(f"  {item.level}: {item.message}")
    return 0 if rep.ok else 1


def split_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """Split --set items into (experiment file, rig config) overrides by their section."""
    exp, rig = [], []
    sim_fields = set(SimScenario.model_fields)
    for item in overrides:
        key = item.partition("=")[0].strip()
        section, _, rest = key.partition(".")
        if section in EXPERIMENT_SECTIONS or (section == "sim" and rest in sim_fields):
            exp.append(item)
        else:
            rig.append(item)
    return exp, rig


class _ProgressBar:
    """A one-line progress bar on stderr (only on a terminal)."""

    def __init__(self) -> None:
        self.enabled = sys.stderr.isatty()
        self._last = 0.0

    def show(self, p: Any, *, force: bool = False) -> None:
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last < 0.1 and not force:
            return
        self._last = now
        width = 30
        filled = int(round(p.fraction * width))
        run = f"run {p.run_index + 1}/{p.run_count} " if p.run_count > 1 else ""
        line = (f"\r{run}[{'#' * filled}{'.' * (width - filled)}] {100 * p.fraction:5.1f}% "
                f"{p.elapsed_s:6.1f} s elapsed, {p.remaining_s:6.1f} s left  {p.state:<8} "
                f"{p.segment[:30]:<30}")
        sys.stderr.write(line)
        sys.stderr.flush()

    def done(self) -> None:
        if self.enabled:
            sys.stderr.write("\n")
            sys.stderr.flush()


def cmd_run(args: argparse.Namespace) -> int:
    from app.engine import RigLatched, RunEngine, RunRefused
    from app.rig_session import open_rig
    from drivers.config import ConfigError as RigConfigError
    from drivers.config import load_rig_config

    exp_over, rig_over = split_overrides(list(args.overrides))
    try:
        exp = load_experiment(args.experiment, exp_over)
        rig_cfg = load_rig_config(args.rig, rig_over)
    except (ConfigError, RigConfigError) as exc:
        return fail(str(exc))
    offset_mm = args.sim_offset_mm if args.sim_offset_mm is not None else exp.sim.offset_mm
    preload_n = args.sim_preload_n if args.sim_preload_n is not None else exp.sim.preload_n
    try:
        SimScenario(offset_mm=offset_mm, preload_n=preload_n)
    except ValueError as exc:
        return fail(f"--sim-offset-mm/--sim-preload-n: {exc}")
    if args.dry_run:
        return _dry_run(args, exp, rig_cfg, preload_n if args.sim else None, offset_mm)
    try:
        session = open_rig(rig_cfg, sim=True if args.sim else False, pace="fast",
                           sim_offset_mm=offset_mm, sim_preload_n=preload_n, seed=args.seed)
    except (DeviceError, RigConfigError, OSError) as exc:
        return fail(f"cannot open the rig: {exc}")
    bar = _ProgressBar()
    handle: Any = None
    engine: Any = None
    interrupts = {"n": 0}

    def on_signal(signum: int, frame: Any) -> None:
        # From the main thread, at once: the worker ramps the output to 0 V and finishes the
        # record; a second signal is an emergency stop (latched). Installed before the run
        # starts and kept until the session is closed, so no signal ever lands as a
        # KeyboardInterrupt in the middle of a stop, a record's finish or the session's close.
        interrupts["n"] += 1
        name = signal.Signals(signum).name
        if handle is None:
            return  # not started yet: the check below refuses to start
        if interrupts["n"] == 1:
            handle.abort(f"interrupted ({name})")
        elif engine is not None:
            try:
                engine.emergency_stop(f"emergency stop ({name} twice)")
            except DeviceError as exc:
                print(f"stagelab: emergency stop: {exc}", file=sys.stderr)

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    try:
        engine = RunEngine.from_settings(session, Path(args.out), exp.run)
        # the pre-run checks' warnings (e.g. the minimum preload) go to stderr before anything
        # moves; errors refuse the run below
        for item in engine.check(exp.protocol).warnings:
            print(f"stagelab: warning: {item.message}", file=sys.stderr)
        was_latched = engine.latched
        if args.rearm and was_latched is not None:
            engine.rearm()
            print(f"stagelab: re-armed (was: {was_latched})", file=sys.stderr)
        if interrupts["n"]:
            return fail("interrupted before the run started; nothing moved", code=1)
        try:
            handle = engine.start(exp.protocol, metadata={"experiment": str(args.experiment)})
        except (RunRefused, RigLatched) as exc:
            return fail(str(exc), code=1)
        while not handle.done:
            bar.show(handle.progress())
            try:
                result = handle.wait(timeout_s=0.1)
            except TimeoutError:
                continue
        result = handle.wait()
        bar.show(handle.progress(), force=True)
    finally:
        bar.done()
        try:
            session.close()
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
    results = result if isinstance(result, list) else [result]
    runs = [r.as_dict() for r in results]
    for r in results:
        if r.record_status == "incomplete" or "no space left" in r.abort_reason:
            # the one line a full disk (or an unwritable record) deserves, whatever the format
            print(f"stagelab: error: {r.abort_reason}", file=sys.stderr)
    if args.json:
        print_json({"runs": runs})
    else:
        for r in results:
            head = f"{r.protocol}: {r.status}" + (f" ({r.abort_reason})" if r.abort_reason else "")
            print(head)
            if r.file is not None:
                print(f"  file: {r.file}")
            for k, v in r.results.items():
                if isinstance(v, (int, float, str, bool)) or v is None:
                    print(f"  {k}: {v}")
    return 0 if all(r.status == "complete" and r.record_status in ("complete", "")
                    for r in results) else 1
