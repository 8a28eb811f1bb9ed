"""Reports and the analyze/report commands on records made with the real recorder."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
from scipy import signal

from app.cli.main import main
from app.paper_targets import MODAL_TARGETS, STATIC_TARGETS
from app.protocols import Square, Staircase, Sweep
from app.recorder import RunRecorder
from app.report import report

RATE_HZ = 5_000.0
CHANNELS = {"command_v": "V", "amplifier_v": "V", "displacement_um": "um"}
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def _record(path: Path, proto: Staircase | Sweep | Square, disp: np.ndarray, offset_mm: float,
            preload_n: float, status: str = "complete", separations: int = 0,
            stage_config: dict | None = None) -> Path:
    v = proto.compile(RATE_HZ).pzt_v[:disp.size]  # an aborted run stops early
    meta = {"protocol_config": proto.model_dump(mode="json"), "protocol_kind": proto.kind,
            "offset_mm": offset_mm,
            "preload": {"preload_n": preload_n, "uncertainty_n": 1.0, "method": "nut_factor",
                        "readings_nm": [0.007]},
            "stage_config": stage_config or {}}
    with RunRecorder(path, protocol_name=proto.name or proto.kind, channels=CHANNELS,
                     sample_rate_hz=RATE_HZ, metadata=meta, sim=True) as rec:
        for a in range(0, v.size, 1000):
            b = min(v.size, a + 1000)
            rec.append(a, {"command_v": v[a:b] / 20, "amplifier_v": v[a:b],
                           "displacement_um": disp[a:b]}, sim_contact=np.ones(b - a, bool))
        for k in range(separations):
            rec.add_event("separation", 0.01 * k, 0.01 * k + 0.002, 1.0, "test")
        rec.finish(status, abort_reason="" if status == "complete" else "test abort",
                   sim_truth={"true_preload_n": preload_n})
    return path


def _staircase(path: Path, max_um: float, offset_mm: float, preload_n: float,
               stage_config: dict | None = None) -> Path:
    proto = Staircase(name=f"stair-{offset_mm:g}-{preload_n:g}", v_max_v=100.0, step_v=20.0,
                      dwell_s=0.02)
    v = proto.compile(RATE_HZ).pzt_v
    rng = np.random.default_rng(int(10 * offset_mm + preload_n))
    return _record(path, proto, max_um / 100.0 * v + rng.normal(0, 0.05, v.size), offset_mm,
                   preload_n, stage_config=stage_config)


def _sweep(path: Path, f_n_hz: float, offset_mm: float) -> Path:
    proto = Sweep(name=f"sweep-{offset_mm:g}", mode="chirp", bias_v=50.0, amplitude_v=2.0,
                  f_start_hz=100.0, f_stop_hz=400.0, sweep_s=3.0)
    v = proto.compile(RATE_HZ).pzt_v
    w, zeta = 2 * math.pi * f_n_hz, 0.03
    sys_ = signal.StateSpace(*signal.tf2ss([1.5 * w * w], [1.0, 2 * zeta * w, w * w]))
    _, y, _ = signal.lsim(sys_, v, np.arange(v.size) / RATE_HZ)
    return _record(path, proto, np.asarray(y), offset_mm, 10.0)


def _is_png(p: Path) -> bool:
    return p.is_file() and p.read_bytes()[:8] == PNG_MAGIC and p.stat().st_size > 5_000


def test_single_run_report_and_analyze_command(tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str]) -> None:
    f = _staircase(tmp_path / "stair.h5", 150.0, 3.5, 0.0)
    assert main(["analyze", str(f), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["kind"] == "staircase" and out["status"] == "complete"
    assert out["results"]["max_displacement_um"] == pytest.approx(150.0, abs=0.2)
    summary = report(f, tmp_path / "rep")
    run = summary["runs"][0]
    assert run["results"]["max_displacement_um"] == pytest.approx(150.0, abs=0.2)
    assert [Path(p).name for p in run["figures"]] == ["stair_traces.png", "stair_loop.png"]
    assert all(_is_png(Path(p)) for p in run["figures"])
    md = Path(run["markdown"]).read_text()
    assert "**complete**" in md and "max_displacement_um" in md and "stair_loop.png" in md
    assert "true preload 0 N" in md


def test_campaign_report_puts_the_twin_beside_the_paper(tmp_path: Path,
                                                        capsys: pytest.CaptureFixture[str]) -> None:
    runs = tmp_path / "campaign"
    runs.mkdir()
    # Staircases whose outputs are the paper's measured values +1 % (so the table must say +1.0 %)
    for t in STATIC_TARGETS[:4]:
        _staircase(runs / f"stair_{t.offset_mm:g}_{t.preload_n:g}.h5", 1.01 * t.measured_um,
                   t.offset_mm, t.preload_n)
    for m in MODAL_TARGETS:
        _sweep(runs / f"sweep_{m.offset_mm:g}.h5", m.fnf_hz, m.offset_mm)
    square = Square(name="sq", cycles=3)
    v = square.compile(RATE_HZ).pzt_v
    _record(runs / "square_0N.h5", square, 1.9 * v, 0.0, 0.0, separations=4)
    _record(runs / "square_10N.h5", square, 1.7 * v, 0.0, 10.0, separations=0)
    _record(runs / "square_10N_bad.h5", square, 1.7 * v, 0.0, 10.0, separations=2)
    out = tmp_path / "out"
    assert main(["report", str(runs), "--out", str(out), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    static = summary["campaign"]["static"]
    assert summary["campaign"]["tolerance_pct"] == 3.0  # no stage_config: the default
    for row in static[:4]:
        assert row["twin_vs_paper_pct"] == pytest.approx(1.0, abs=0.15)
        assert row["within_tolerance"] is True
        assert len(row["runs"]) == 1
    assert static[4]["within_tolerance"] is None
    assert static[4]["twin_um"] is None and static[5]["runs"] == []  # Δy 7 mm not run
    zeta = 0.03
    for row, m in zip(summary["campaign"]["modal"], MODAL_TARGETS, strict=True):
        # |H| peaks at f_n·sqrt(1 − 2ζ²) for a single mode
        assert row["twin_fnf_hz"] == pytest.approx(m.fnf_hz * math.sqrt(1 - 2 * zeta**2), rel=0.01)
    dyn = {row["file"]: row for row in summary["campaign"]["dynamic"]}
    assert dyn["square_0N.h5"]["separation_events"] == 4
    assert dyn["square_0N.h5"]["paper_expects_separation"] is True
    assert dyn["square_0N.h5"]["agrees"] is True
    assert dyn["square_10N.h5"]["agrees"] is True
    assert dyn["square_10N_bad.h5"]["agrees"] is False
    names = {Path(p).name for p in summary["campaign"]["figures"]}
    assert names == {"campaign_max_displacement.png", "campaign_fnf.png"}
    assert all(_is_png(Path(p)) for p in summary["campaign"]["figures"])
    assert _is_png(out / "sweep_3.5_bode.png")
    md = (out / "report.md").read_text()
    assert "| 3.5 | 10 | 129.42 |" in md and "+1.0 % | yes |" in md
    assert md.count("| sweep | complete |") == 3


def test_the_records_calibration_tolerance_judges_the_rows(tmp_path: Path) -> None:
    runs = tmp_path / "c"
    runs.mkdir()
    t = STATIC_TARGETS[1]
    _staircase(runs / "a.h5", 1.01 * t.measured_um, t.offset_mm, t.preload_n,
               stage_config={"calibration": {"tolerance_pct": 0.5}})
    tables = report(runs)["campaign"]
    assert tables["tolerance_pct"] == 0.5
    assert tables["static"][1]["within_tolerance"] is False  # +1 % is outside ±0.5 %
    assert (runs / "report" / "report.md").is_file()


def test_aborted_run_is_reported_with_its_reason(tmp_path: Path) -> None:
    proto = Staircase(name="cut", v_max_v=100.0, step_v=20.0, dwell_s=0.02)
    v = proto.compile(RATE_HZ).pzt_v[:300]
    f = _record(tmp_path / "cut.h5", proto, 1.5 * v, 0.0, 0.0, status="aborted")
    run = report(f, tmp_path / "rep")["runs"][0]
    assert run["status"] == "aborted"
    assert "test abort" in Path(run["markdown"]).read_text()


def test_commands_refuse_bad_input(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["analyze", str(tmp_path / "missing.h5")]) == 2
    assert "no such file" in capsys.readouterr().err
    bogus = tmp_path / "bogus.h5"
    bogus.write_bytes(b"not hdf5")
    assert main(["analyze", str(bogus)]) == 2
    assert "cannot open as a run record" in capsys.readouterr().err
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["report", str(empty)]) == 2
    assert "no .h5 records" in capsys.readouterr().err
