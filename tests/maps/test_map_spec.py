"""MAP.toml validation: each mistake refused in one line naming the field; the stage's draws."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.cli.main import main
from app.maps.sampling import load_stage, stage_samples, std_errors
from app.maps.spec import MapSpecError, parse_map_spec

SINE = '[map]\ndrive = "sine"\n{map}\n[axes]\n{axes}\n'
AXES = "offset_mm = [0.0]\ndrive_hz = [500.0]\namplitude_um = [10.0]"


@pytest.mark.parametrize(("map_lines", "axes", "needle"), [
    ("", "offset_mm = [0.0]\ndrive_hz = [500.0, 400.0]\namplitude_um = [10.0]",
     "axes.drive_hz: values must be strictly increasing"),
    ("", "offset_mm = [0.0]\ndrive_hz = [500.0]", "axes.amplitude_um: missing"),
    ("", AXES + "\nheight_v = [10.0]", "axes.height_v: not an axis of a sine map"),
    ("", "offset_mm = [0.0, 9.0]\ndrive_hz = [500.0]\namplitude_um = [10.0]",
     "axes.offset_mm: value of 9 mm is not in range [0, 7] mm"),
    ("samples = -1", AXES, "map.samples: value -1"),
    ("rel_tol = 0.5", AXES, "map.rel_tol: value 0.5"),
    ("colour = 1", AXES, "map.colour: value 1: Extra inputs"),
])
def test_bad_spec_names_the_field(map_lines: str, axes: str, needle: str) -> None:
    with pytest.raises(MapSpecError, match=needle.replace("[", r"\[").replace("]", r"\]")):
        parse_map_spec(SINE.format(map=map_lines, axes=axes), "m.toml")


def test_square_edge_longer_than_half_period_refused() -> None:
    text = ('[map]\ndrive = "square"\n[axes]\noffset_mm = [0.0]\nheight_v = [100.0]\n'
            'edge_ms = [30.0]\nfrequency_hz = [20.0]\n')
    with pytest.raises(MapSpecError, match="axes.edge_ms: value of 30 ms at frequency_hz 20"):
        parse_map_spec(text)


def test_cli_refuses_in_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(SINE.format(map='drive_kind = "x"', axes=AXES), encoding="utf-8")
    assert main(["map", str(bad), "--out", str(tmp_path / "o.zarr")]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "map.drive_kind" in err
    assert not (tmp_path / "o.zarr").exists()  # nothing started


def test_draws_from_the_calibration_std_errors(tmp_path: Path) -> None:
    stage, chain, path = load_stage(None)
    errors = std_errors(path)
    assert {e.field for e in errors} >= {"base_mass_kg", "stage_linear_stiffness_n_per_um"}
    s = stage_samples(stage, chain, errors, 3, seed=1)
    assert s[0].stage == stage.model_dump()
    masses = {x.stage["base_mass_kg"] for x in s}
    assert len(masses) == 4  # three distinct draws beside the nominal
    assert stage_samples(stage, chain, errors, 2, seed=1)[2] == s[2]  # draw i fixed by (seed, i)
    # a stage file without standard errors: the samples are the nominal stage
    bare = tmp_path / "stage.toml"
    text = path.read_text(encoding="utf-8")
    bare.write_text(text.split("# Target versus model")[0], encoding="utf-8")
    assert std_errors(bare) == []
    same = stage_samples(stage, chain, [], 2, seed=1)
    assert all(x.stage == stage.model_dump() for x in same)


def test_identified_stage_std_errors(tmp_path: Path) -> None:
    """`stagelab identify`'s names: k1 at [identification] k1_offset_mm, a [chain] field."""
    _stage, _chain, path = load_stage(None)
    text = path.read_text(encoding="utf-8").split("# Target versus model")[0]
    ident = tmp_path / "identified.toml"
    ident.write_text(text + '\n[identification]\nk1_offset_mm = 3.5\n\n'
                     '[[identification.fitted]]\nname = "k1"\nvalue = 0.29\nstd_error = 0.01\n\n'
                     '[[identification.fitted]]\nname = "hysteresis_fraction"\nvalue = 0.12\n'
                     'std_error = 0.005\n', encoding="utf-8")
    got = {(e.section, e.field, e.node, e.std_error) for e in std_errors(ident)}
    assert got == {("stage", "stage_linear_stiffness_n_per_um", 1, 0.01),
                   ("chain", "hysteresis_fraction", None, 0.005)}


def test_identified_stage_draws_follow_its_correlation(tmp_path: Path) -> None:
    """An identified file's [identification] correlation: the mass and a stiffness that share a
    force scale (correlation 0.99) are drawn together; without it, independently."""
    stage, chain, path = load_stage(None)
    text = path.read_text(encoding="utf-8").split("# Target versus model")[0]
    fitted = ('[[identification.fitted]]\nname = "stage_mass_kg"\nvalue = 0.0934\n'
              'std_error = 0.004\n\n[[identification.fitted]]\n'
              'name = "mount_stiffness_n_per_um"\nvalue = 0.09\nstd_error = 0.005\n')

    def relative_moves(correlation: str) -> np.ndarray:
        f = tmp_path / "identified.toml"
        f.write_text(text + f"\n[identification]\nk1_offset_mm = 0.0\n{correlation}\n\n"
                     + fitted, encoding="utf-8")
        errors = std_errors(f)
        draws = stage_samples(stage, chain, errors, 40, seed=3)[1:]
        return np.asarray([[(d.stage["stage_mass_kg"] - stage.stage_mass_kg) / 0.004,
                            (d.stage["mount_stiffness_n_per_um"]
                             - stage.mount_stiffness_n_per_um) / 0.005] for d in draws])

    together = relative_moves("correlation = [[1.0, 0.99], [0.99, 1.0]]")
    assert np.corrcoef(together.T)[0, 1] > 0.95
    apart = relative_moves("")
    assert abs(np.corrcoef(apart.T)[0, 1]) < 0.5
