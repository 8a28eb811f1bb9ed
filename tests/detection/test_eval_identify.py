"""`stagelab eval-detector --identify`: characterise the plant on the simulated rig, identify the
detector's model from those records, and evaluate the detector keeping the identified stage.

The plant is the model with its parameters moved (`--mismatch 0.1`: among them a free stroke
5 % stronger); a short characterisation (a staircase to fit, a triangle held out) is enough to
see the identification find the plant's stroke and the evaluation hand its file to the detector.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from app.cli.main import main
from sim_device.model.params import load_stage_params

pytestmark = pytest.mark.timeout(300)

SHORT_CHARACTERISE = """
[protocol]
kind = "campaign"
name = "characterise-short"
stop_on_failure = true

[run]
on_separation = "warn"
criterion = "warn"

[[protocol.items]]
kind = "set_offset"
offset_mm = 0.0

[[protocol.items]]
kind = "set_preload"
preload_n = 10.0

[[protocol.items]]
kind = "staircase"
name = "short-staircase-10N"
sample_rate_hz = 20000.0
v_start_v = 0.0
v_max_v = 100.0
step_v = 20.0
dwell_s = 0.03
step_ramp_s = 0.005

[[protocol.items]]
kind = "triangle"
name = "short-holdout-10N"
sample_rate_hz = 20000.0
low_v = 0.0
high_v = 60.0
frequency_hz = 20.0
cycles = 2
rise_fraction = 0.5
"""


def test_identify_characterises_the_plant_and_the_detector_keeps_the_identified_stage(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    exp = tmp_path / "short.toml"
    exp.write_text(SHORT_CHARACTERISE)
    work = tmp_path / "id"
    rc = main(["eval-detector", "--matrix", "quick", "--limit", "1", "--mismatch", "0.1",
               "--identify", "--characterise", str(exp), "--identify-dir", str(work), "--json"])
    assert rc == 0
    out = json.loads(capsys.readouterr().out)
    got = out["identified"]
    assert Path(got["stage_path"]).parent == work
    assert sorted(p.name.split("_", 1)[1] for p in (work / "records").glob("*.h5")) == [
        "short-holdout-10N.h5", "short-staircase-10N.h5"]
    fitted = {f["name"]: f for f in got["fitted"]}
    # the plant's stroke is 5 % stronger than the model's: the staircase shows it
    assert fitted["pzt_free_stroke_um_per_v"]["change_pct"] > 2.5
    # k1 is fitted at the records' offset (0 mm); the other offsets keep the table's shape
    start = load_stage_params(None).stage_linear_stiffness_n_per_um
    k1 = load_stage_params(got["stage_path"]).stage_linear_stiffness_n_per_um
    ratios = [a / b for a, b in zip(k1, start, strict=True)]
    assert ratios[1] == pytest.approx(ratios[0], rel=1e-9)
    assert ratios[2] == pytest.approx(ratios[0], rel=1e-9)
    assert got["holdout_residual_over_noise"] < 5.0
    # identify's warning of a held-out run above twice the noise reaches the evaluation
    assert (got["holdout_residual_over_noise"] > 2.0) == any(
        "the sensor's noise" in w for w in got["warnings"]), got["warnings"]
    assert out["matrix"]["cases"] == 1 and out["plant_mismatch"] == 0.1


def test_identify_options_are_refused_without_identify(capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    assert main(["eval-detector", "--identify-dir", "x", "--limit", "1"]) == 2
    assert "--identify-dir: only with --identify" in capsys.readouterr().err
    assert main(["eval-detector", "--characterise", "x.toml", "--limit", "1"]) == 2
    assert "--characterise: only with --identify" in capsys.readouterr().err
    assert main(["eval-detector", "--identify-params", "k1", "--limit", "1"]) == 2
    assert "--identify-params: only with --identify" in capsys.readouterr().err
    assert main(["eval-detector", "--identify-band-hz", "1200", "--limit", "1"]) == 2
    assert "--identify-band-hz: only with --identify" in capsys.readouterr().err
    assert main(["eval-detector", "--identify", "--identify-band-hz", "100", "--limit", "1"]) == 2
    assert "--identify-band-hz 100: Value of 100 Hz is not in range" in capsys.readouterr().err
    assert main(["eval-detector", "--identify-structure", "none", "--limit", "1"]) == 2
    assert "--identify-structure: only with --identify" in capsys.readouterr().err
    assert main(["eval-detector", "--identify", "--identify-structure", "bracket",
                 "--limit", "1"]) == 2
    err = capsys.readouterr().err
    assert "--identify-structure 'bracket' is not a structure" in err and "output_mode" in err
    assert main(["eval-detector", "--detector-set", "nosuch=1", "--limit", "1"]) == 2
    assert "--detector-set: nosuch: not a DetectorConfig field" in capsys.readouterr().err
    assert main(["eval-detector", "--detector-set", "bank_observer_tau_s=-1", "--limit", "1"]) == 2
    assert "bank_observer_tau_s: Value of -1 is not in range [0, 100]" in capsys.readouterr().err
