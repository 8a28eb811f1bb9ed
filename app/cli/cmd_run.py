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
from pathlib import Path
from typing import Any

from pydantic import ValidationError

from app.cli.common import (
    ProgressBar,
    fail,
    fmt_value,
    max_displacement_um,
    print_json,
    progress_wanted,
)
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
    p.add_argument("--seed", type=_seed, default=None,
                   help="the simulated rig's noise seed (an integer >= 0)")
    p.add_argument("--set", dest="overrides", action="append", default=[],
                   metavar="SECTION.FIELD=VALUE", help="override a config value (repeatable)")
    p.add_argument("--out", default="runs", help="directory for the records (default runs/)")
    p.add_argument("--json", action="store_true", help="print one JSON object on stdout")
    p.add_argument("--rearm", action="store_true",
                   help="re-arm a rig whose emergency stop is latched, then run (an explicit "
                        "operator decision: check the rig first)")
    p.add_argument("--no-zero", action="store_true",
                   help="do not zero the displacement sensor at rest before each run (a "
                        "campaign's set_preload/set_offset steps still re-zero it)")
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
        model: Any = StageCriterion.load(Path(rig_cfg.model.stage_params)
                                         if rig_cfg.model.stage_params else None,
                                         rig_config=rig_cfg)
    except (OSError, ValueError) as exc:
        return fail(f"stage parameters: {exc}")
    rep = check(exp.protocol, limits_from_rig_config(rig_cfg, rng.low_v, rng.high_v),
                preload_n, model, criterion_policy=exp.run.criterion, offset_mm=offset_mm,
                preload_config=rig_cfg.torque.preload)
    if args.json:
        print_json({"check": rep.as_dict()})
    else:
        print(f"{rep.protocol}: {'ok' if rep.ok else 'REFUSED'}, {rep.duration_s:.2f} s, "
              f"minimum preload {rep.min_preload_n:.2f} N")
        for item in rep.items:
            if item.level != "ok":
                print(f"  {item.level}: {item.message}")
    return 0 if rep.ok else 1


def _seed(text: str) -> int:
    """--seed: an integer >= 0 (argparse turns the ValueError into a one-line usage error)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"Value of {text!r} is not an integer") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"Value of {value} is not in range [0, inf)")
    return value


def split_overrides(overrides: list[str]) -> tuple[list[str], list[str]]:
    """Split --set items into (experiment file, rig config) overrides by their section.

    Raises ConfigError naming the item when its section is neither an experiment table nor a
    section of the rig config (a misspelt `protocl.step_v=5` is the flag's fault, not rig.toml's).
    """
    from drivers.config import RigConfig

    exp, rig = [], []
    sim_fields = set(SimScenario.model_fields)
    rig_sections = set(RigConfig.model_fields)
    for item in overrides:
        key = item.partition("=")[0].strip()
        section, _, rest = key.partition(".")
        if section in EXPERIMENT_SECTIONS or (section == "sim" and rest in sim_fields):
            exp.append(item)
        elif section in rig_sections:
            rig.append(item)
        else:
            raise ConfigError(
                f"--set {item}: no section {section!r}; the experiment's are "
                f"{', '.join(EXPERIMENT_SECTIONS)}, sim ({', '.join(sorted(sim_fields))}); the "
                f"rig's are {', '.join(sorted(rig_sections))}")
    return exp, rig


def _blame_override(message: str, rig_file: str, rig_over: list[str]) -> str:
    """Name the --set item, not the rig file, when a rig override holds the bad value."""
    marker = f"{rig_file} (with --set overrides): "
    lines = []
    for line in message.splitlines():
        if line.startswith(marker):
            rest = line[len(marker):]
            field = rest.partition(":")[0]
            item = next((o for o in rig_over if o.partition("=")[0].strip() == field
                         or field.startswith(o.partition("=")[0].strip() + ".")), None)
            line = f"--set on {rig_file}: {rest}" if item else f"{rig_file}: {rest}"
        lines.append(line)
    return "\n".join(lines)


def _scenario(preload_n: float | None, offset_mm: float | None, from_flags: dict[str, bool],
              source: str) -> str | None:
    """Why the sim scenario is refused (naming the flag or the experiment file), or None."""
    for field, flag in (("offset_mm", "--sim-offset-mm"), ("preload_n", "--sim-preload-n")):
        value = {"offset_mm": offset_mm, "preload_n": preload_n}[field]
        try:
            SimScenario.model_validate({field: value})
        except ValidationError as exc:
            msg = str(exc.errors()[0]["msg"]).removeprefix("Value error, ")
            where = f"{flag} {value:g}" if from_flags[field] else f"{source}: sim.{field}"
            return f"{where}: {msg}"
    return None


class _RunProgress(ProgressBar):
    """The progress bar fed with the engine's Progress (a campaign's whole time, run i/n)."""

    def progress(self, p: Any, *, force: bool = False) -> None:
        run = f"run {p.run_index + 1}/{p.run_count} " if p.run_count > 1 else ""
        elapsed = p.elapsed_s
        total = elapsed + p.remaining_s
        fraction = elapsed / total if p.run_count > 1 and total > 0 else p.fraction
        self.show(fraction, elapsed, p.remaining_s, f"{run}{p.state} {p.segment}", force=force)


#: The results a campaign's summary table shows, (key, column heading), when any run has them.
SUMMARY_COLUMNS = (("max_displacement_um", "max µm"), ("hysteresis_pct", "hyst %"),
                   ("fnf_hz", "FNF Hz"), ("detected_separations", "sep"))


def summary_table(results: list[Any]) -> list[str]:
    """One table, one row per run: protocol, status, the headline figures, the record file."""
    cols = [(k, h) for k, h in SUMMARY_COLUMNS
            if any(k in r.results or (k == "max_displacement_um"
                                      and max_displacement_um(r.results) is not None)
                   for r in results)]
    head = ["#", "protocol", "status", *[h for _, h in cols], "file"]
    rows = []
    def cell(r: Any, key: str) -> str:
        if key == "max_displacement_um":  # a square's or triangle's largest peak-to-peak too
            value = max_displacement_um(r.results)
            return fmt_value(value) if value is not None else ""
        return fmt_value(r.results[key]) if key in r.results else ""

    for i, r in enumerate(results, 1):
        rows.append([str(i), r.protocol, r.status, *[cell(r, k) for k, _ in cols],
                     Path(r.file).name if r.file is not None else ""])
    widths = [max(len(str(x)) for x in col) for col in zip(head, *rows, strict=True)]
    lines = ["  ".join(str(x).ljust(w) for x, w in zip(row, widths, strict=True)).rstrip()
             for row in (head, *rows)]
    lines.insert(1, "  ".join("-" * w for w in widths))
    done = sum(r.status == "complete" for r in results)
    lines.append(f"{done} of {len(results)} runs complete")
    return lines


def cmd_run(args: argparse.Namespace) -> int:
    from app.engine import RigLatched, RunEngine, RunRefused
    from app.rig_session import open_rig, unreachable_rig
    from drivers.config import DEFAULT_RIG_TOML, load_rig_config
    from drivers.config import ConfigError as RigConfigError

    rig_file = str(args.rig) if args.rig is not None else str(DEFAULT_RIG_TOML)
    try:
        exp_over, rig_over = split_overrides(list(args.overrides))
        exp = load_experiment(args.experiment, exp_over)
    except ConfigError as exc:
        return fail(str(exc))
    try:
        rig_cfg = load_rig_config(args.rig, rig_over)
    except RigConfigError as exc:
        return fail(_blame_override(str(exc), rig_file, rig_over))
    offset_mm = args.sim_offset_mm if args.sim_offset_mm is not None else exp.sim.offset_mm
    preload_n = args.sim_preload_n if args.sim_preload_n is not None else exp.sim.preload_n
    problem = _scenario(preload_n, offset_mm, {"offset_mm": args.sim_offset_mm is not None,
                                               "preload_n": args.sim_preload_n is not None},
                        Path(str(args.experiment)).name)
    if problem:
        return fail(problem)
    if args.dry_run:
        return _dry_run(args, exp, rig_cfg, preload_n if args.sim else None, offset_mm)
    if not args.sim:
        problem = unreachable_rig(rig_cfg, rig_file)
        if problem:
            return fail(problem)
    try:
        session = open_rig(rig_cfg, sim=True if args.sim else False, pace="fast",
                           sim_offset_mm=offset_mm, sim_preload_n=preload_n, seed=args.seed)
    except (DeviceError, RigConfigError, OSError) as exc:
        hint = "" if args.sim else " (is `stagelab sim` running? or add --sim)"
        return fail(f"cannot open the rig: {exc}{hint}")
    bar = _RunProgress(progress_wanted(args.json))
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
        engine = RunEngine.from_settings(session, Path(args.out), exp.run,
                                         zero_before_run=not args.no_zero)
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
            bar.progress(handle.progress())
            try:
                result = handle.wait(timeout_s=0.1)
            except TimeoutError:
                continue
        result = handle.wait()
        bar.progress(handle.progress(), force=True)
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
    elif len(results) > 1:
        # a campaign: one table, not every run's every figure (those are in --json and records)
        for r in results:
            if r.abort_reason:
                print(f"{r.protocol}: {r.status} ({r.abort_reason})")
        for line in summary_table(results):
            print(line)
    else:
        for r in results:
            head = f"{r.protocol}: {r.status}" + (f" ({r.abort_reason})" if r.abort_reason else "")
            print(head)
            if r.file is not None:
                print(f"  file: {r.file}")
            for k, v in r.results.items():
                if isinstance(v, (int, float, str, bool)) or v is None:
                    print(f"  {k}: {fmt_value(v)}")
    return 0 if all(r.status == "complete" and r.record_status in ("complete", "")
                    for r in results) else 1
