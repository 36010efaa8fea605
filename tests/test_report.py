"""`vfmav report`: one HTML page of the runs in a --out folder, opened in a real headless
browser (Chromium) whose screenshot must show the plots."""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest
from sitl_harness import ROOT, cli

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
BROWSER_FLAGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


def screenshot(page: Path, png: Path, tmp: Path) -> np.ndarray:
    """The page as Chromium draws it (RGB rows of floats in 0..1)."""
    import matplotlib.image

    assert CHROMIUM, "no chromium on this machine: `make browser` installs it"
    r = subprocess.run(
        [CHROMIUM, *BROWSER_FLAGS, f"--user-data-dir={tmp / 'chromium'}",
         "--window-size=1200,3000", f"--screenshot={png}", page.as_uri()],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert png.is_file(), r.stderr[-2000:]
    img: np.ndarray = matplotlib.image.imread(png)[:, :, :3]
    return img


def blue_pixels(img: np.ndarray) -> int:
    """Pixels of the plots' first colour (matplotlib's C0, #1f77b4) as drawn, scaled into
    the page and blended with the white around thin lines."""
    c0 = np.array([0x1F, 0x77, 0xB4]) / 255.0
    return int((np.abs(img - c0).max(axis=2) < 0.15).sum())


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("runs")
    for extra in ((), ("--law", "nlgl", "--set", "guidance.nlgl.l1_m=120")):
        r = cli(
            "sim", str(ROOT / "configs" / "paper_path_following.yaml"), "--out", str(out), *extra
        )
        assert r.returncode == 0, r.stderr
    r = cli("sim", str(ROOT / "configs" / "rover_obstacle.yaml"), "--out", str(out))
    assert r.returncode == 0, r.stderr
    return out


def test_the_report_draws_every_run_with_the_paper_claims_beside(folder: Path) -> None:
    r = cli("report", str(folder))
    assert r.returncode == 0, r.stderr
    page = folder / "report.html"
    assert r.stdout.strip() == str(page)
    text = page.read_text()
    # THEN one section per run, each with its four figures embedded and written beside
    for stem in ("paper_path_following_vf", "paper_path_following_nlgl", "rover_obstacle_vf"):
        for fig in ("map", "errors", "forces", "commands"):
            assert (folder / f"{stem}_report_{fig}.png").stat().st_size > 5000
            assert f"{stem}_report_{fig}.png" in text
    assert text.count("data:image/png;base64,") == 12
    # AND the paper's claims of eq. 20 beside the runs that reproduce them, with the figures
    assert text.count('class="ok">reproduced') == 2 and "not reproduced" not in text
    assert "max_cross_track_m 0.11 m" in text  # VF
    # AND the obstacle run's sensed points were kept for its map
    assert (folder / "rover_obstacle_vf_sensed.csv").stat().st_size > 1000


def test_a_headless_browser_renders_the_page_with_its_plots(folder: Path, tmp_path: Path) -> None:
    assert cli("report", str(folder)).returncode == 0
    img = screenshot(folder / "report.html", tmp_path / "page.png", tmp_path)
    # THEN the screenshot is not blank, and the plots' blue lines are in it
    assert img.std() > 0.05
    assert blue_pixels(img) > 500
    # (an empty page of the same size has none)
    empty = tmp_path / "empty.html"
    empty.write_text("<html><body><h1>nothing</h1></body></html>")
    assert blue_pixels(screenshot(empty, tmp_path / "empty.png", tmp_path)) == 0


def test_a_folder_without_runs_is_one_line_and_exit_2(tmp_path: Path) -> None:
    r = cli("report", str(tmp_path))
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [
        f"vfmav: error: {tmp_path}: no run to report (a run's --out folder holds STEM.csv and "
        "STEM_scene.json)"
    ]
    r = cli("report", str(tmp_path / "missing"))
    assert r.returncode == 2 and "not a folder" in r.stderr and "Traceback" not in r.stderr
