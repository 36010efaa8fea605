"""The parts of `make real` (benchmarks/real_autopilot.py) that need no real autopilot: the
PX4 noise seeds it flies at, the check that the PX4 build reads them, and the model row's
comparison with the real run."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "benchmarks"))

import real_autopilot as ra  # noqa: E402


def test_seeds_parse_ranges_and_single_seeds_in_order_without_repeats() -> None:
    assert ra.parse_seeds("13-15,21, 14,30") == (13, 14, 15, 21, 30)
    assert ra.parse_seeds("7") == (7,)


@pytest.mark.parametrize(
    ("text", "named"), [("3-x", "'3-x'"), ("9-2", "'9-2'"), ("-1", "'-1'"), (",", "no seed")]
)
def test_bad_seeds_are_refused_naming_the_part(text: str, named: str) -> None:
    with pytest.raises(ValueError, match=named):
        ra.parse_seeds(text)


def test_seed_list_reads_back_as_given() -> None:
    assert ra.seed_list((1, 2, 3, 4)) == "1-4"
    assert ra.seed_list((13, 14, 21)) == "13-14, 21"
    assert ra.seed_list((13, 14, 15, 16, 17, 18, 21, 22, 23, 28)) == "13-18, 21-23, 28"
    assert ra.seed_list((5,)) == "5"


def test_the_seed_check_looks_for_the_variable_in_the_built_binary(tmp_path: Path) -> None:
    binary = tmp_path / "build/px4_sitl_default/bin/px4"
    assert not ra.px4_reads_seed(tmp_path)  # no build at all
    binary.parent.mkdir(parents=True)
    binary.write_bytes(b"\x7fELF" + b"\0" * 64 + b"srand\0getenv\0")
    assert not ra.px4_reads_seed(tmp_path)  # stock: the seed is a constant
    binary.write_bytes(b"\x7fELF" + b"\0" * 64 + ra.PX4_SEED_VAR.encode() + b"\0")
    assert ra.px4_reads_seed(tmp_path)


def _row(method: str, peak: float | None, rms: float | None, mission: str = "m") -> ra.Row:
    return ra.Row("px4-sih", mission, method, peak_m=peak, rms_m=rms)


def test_the_model_is_compared_with_the_plain_vf_run_not_nlgl_or_another_mission() -> None:
    model = _row("built-in SITL, identified model (median of 8 seeds)", 1.1, 0.45)
    rows = [
        _row("NLGL", 2.0, 1.0),
        _row("VF", 9.0, 9.0, mission="other"),
        _row("VF, yaw-rate form", 5.0, 5.0),
        _row("VF", 1.0, 0.5),
    ]
    assert ra.against_real(model, rows) == "against the real VF: +10% / -10%"
    seeded = [_row("VF, median of 14 PX4 noise seeds", 1.25, 0.4)]
    assert ra.against_real(model, seeded).endswith(": -12% / +12%")
    assert ra.against_real(model, [_row("VF", None, None)]) == ""  # the real run failed


def test_the_seeds_median_names_the_seeds_it_took() -> None:
    seeds = [_row("VF", p, r) for p, r in ((0.9, 0.4), (1.3, 0.45), (1.6, 0.6))]
    row = ra.seed_median(_row("VF, median of 4 PX4 noise seeds", None, None), seeds, (13, 15, 21))
    assert (row.peak_m, row.rms_m) == (1.3, 0.45)
    assert "seeds 13, 15, 21: peak 0.900-1.600, RMS 0.400-0.600 m" in row.note
