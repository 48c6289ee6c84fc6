"""The drift-correction report (`map report`, written by every `map build`) on real builds:
the real balm bag and a simulated orchard with ground truth (session fixtures in conftest.py),
and the page opened in headless Chromium."""

from __future__ import annotations

import csv
import html
import json
import re
import shutil
import subprocess
import tempfile
from html.parser import HTMLParser
from pathlib import Path

import numpy as np
import pytest

from conftest import run_map

from pipelines.report import (
    FALSE_LOOP_M, HEADLINES, TRUE_LOOP_M, _health_banner, compute_facts, load_build_output, write_report,
)
from slam.trajectory import read_tum

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMIUM_FLAGS = (
    "--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
    "--disable-background-networking", "--disable-component-update", "--disable-sync",
)
# Injected into a copy of the page: records failed loads and script errors, and after the
# load event writes what it found into the DOM, which --dump-dom prints.
PROBE = """<script>
window.__probe = [];
window.addEventListener("error", function (event) {
  var target = event.target || {};
  window.__probe.push(target.src ? "failed to load " + target.src : String(event.message));
}, true);
window.addEventListener("load", function () {
  var broken = [];
  for (var image of document.images) {
    if (!image.complete || image.naturalWidth === 0) broken.push(image.getAttribute("src"));
  }
  var out = document.createElement("pre");
  out.id = "probe-result";
  out.textContent = JSON.stringify({images: document.images.length, broken: broken, errors: window.__probe});
  document.body.appendChild(out);
});
</script>"""


class _Page(HTMLParser):
    def __init__(self) -> None:
        super().__init__()
        self.images: list[str] = []
        self.links: list[str] = []
        self.scripts = 0
        self.loop_rows = 0
        self._in_scroll = False

    def handle_starttag(self, tag: str, attrs: list) -> None:
        attributes = dict(attrs)
        if tag == "img":
            self.images.append(attributes["src"])
        if tag in ("link", "script") or (tag == "a" and "href" in attributes):
            self.links.append(attributes.get("href") or attributes.get("src") or tag)
        if tag == "div" and attributes.get("class") == "scroll":
            self._in_scroll = True
        if tag == "tr" and self._in_scroll:
            self.loop_rows += 1

    def handle_endtag(self, tag: str) -> None:
        if tag == "div":
            self._in_scroll = False


def _check_page(folder: Path) -> tuple[_Page, str]:
    """The page parses, every image it shows is a PNG in the folder, every report PNG is shown,
    and it loads nothing else."""
    page_text = (folder / "report.html").read_text(encoding="utf-8")
    page = _Page()
    page.feed(page_text)
    assert page.links == [], f"the report must not load scripts, stylesheets or links: {page.links}"
    assert page.images, "the report shows no image"
    for src in page.images:
        assert "/" not in src and not src.startswith("http"), src
        data = (folder / src).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, src
    on_disk = {p.name for p in folder.glob("report_*.png")}
    assert on_disk == set(page.images), f"unreferenced or missing images: {on_disk ^ set(page.images)}"
    return page, page_text


def _open_in_chromium(folder: Path) -> dict:
    """Open a copy of the report (the page and its PNGs only: the folder must be self-contained)
    in headless Chromium; returns what the probe saw plus the console messages."""
    with tempfile.TemporaryDirectory() as scratch:
        scratch = Path(scratch)
        site = scratch / "site"
        site.mkdir()
        page = (folder / "report.html").read_text(encoding="utf-8")
        parsed = _Page()
        parsed.feed(page)
        for src in parsed.images:
            if (folder / src).is_file():
                shutil.copy(folder / src, site)
        probed = page.replace('<meta charset="utf-8">', '<meta charset="utf-8">' + PROBE, 1)
        assert probed != page
        (site / "report.html").write_text(probed, encoding="utf-8")
        result = subprocess.run(
            [CHROMIUM, *CHROMIUM_FLAGS, f"--user-data-dir={scratch / 'profile'}", "--enable-logging=stderr",
             "--v=0", "--virtual-time-budget=10000", "--dump-dom", (site / "report.html").as_uri()],
            capture_output=True, text=True, timeout=120,
        )
    found = re.search(r'<pre id="probe-result">(.*?)</pre>', result.stdout, re.S)
    assert found, f"chromium did not render the page: {result.stderr[-2000:]}"
    seen = json.loads(html.unescape(found.group(1)))
    seen["console"] = [line for line in result.stderr.splitlines() if ":CONSOLE" in line]
    return seen


def _needs_chromium() -> None:
    if CHROMIUM is None:
        pytest.skip("chromium is not installed (bash setup.sh --tests installs Debian's chromium)")


def _loop_rows(folder: Path) -> list[dict]:
    with open(folder / "loops.csv", newline="") as f:
        return list(csv.DictReader(f))


# -- simulated orchard with ground truth --------------------------------------------------

@pytest.mark.slow
def test_orchard_build_writes_a_complete_report(orchard_build) -> None:
    sim, out = orchard_build
    page, text = _check_page(out)
    assert {"report_top_view.png", "report_map.png", "report_drift.png", "report_errors.png",
            "report_loop_residuals.png"} <= set(page.images)
    loops = _loop_rows(out)
    assert page.loop_rows == len(loops) + 1  # the header row, then one row per candidate
    for needle in ("ATE RMSE", "RPE 10 m", "Loop candidates", "suspect", "config digest", "ground_truth.tum"):
        assert needle in text, needle

    summary = json.loads((out / "summary.json").read_text())
    facts = compute_facts(load_build_output(out), read_tum(sim / "ground_truth.tum"))
    # The report's numbers are the build's (computed from the output folder alone).
    truth = facts.truth
    assert truth["odometry"].ate.rmse == pytest.approx(summary["ground_truth"]["odometry_ate_rmse_m"], abs=1e-4)
    assert truth["optimized"].ate.rmse == pytest.approx(summary["ground_truth"]["optimized_ate_rmse_m"], abs=1e-4)
    assert facts.correction_m[-1] == pytest.approx(summary["total_correction_m"], abs=1e-3)
    assert facts.travel[-1] == pytest.approx(summary["travel_m"], abs=1e-2)
    assert f"{truth['optimized'].ate.rmse:.4f}" in text
    # The self-diagnosis heads the page: the map's status, then each warning of the build.
    assert text.index(HEADLINES[summary["health"]["map_status"]][1]) < text.index("Trajectories and loops")
    for warning in summary["health"]["warnings"]:
        assert warning in text
    # Loop labels and residuals.
    accepted = [row for row in facts.loops if row.accepted]
    assert len(accepted) == summary["accepted_loops"] > 0
    assert sum(row.truth_label == "false" for row in accepted) == summary["ground_truth"]["false_loops"]
    for row in facts.loops:
        assert np.isfinite(row.truth_m)
        expected = "true" if row.truth_m <= TRUE_LOOP_M else "false" if row.truth_m >= FALSE_LOOP_M else "ambiguous"
        assert row.truth_label == expected
    for row in accepted:
        assert np.isfinite(row.before_m) and np.isfinite(row.after_m) and row.weight is not None
    # The graph absorbs the loops it accepted: residuals shrink after optimization.
    assert np.median([r.after_m for r in accepted]) < np.median([r.before_m for r in accepted])
    assert sum(count for _, count in facts.reason_counts) == len(loops)
    assert truth["optimized"].rpe[0].pairs > 0 and np.isfinite(truth["optimized"].rpe[0].translation_percent)


@pytest.mark.slow
def test_orchard_report_opens_in_chromium_without_errors(orchard_build) -> None:
    _needs_chromium()
    _, out = orchard_build
    seen = _open_in_chromium(out)
    assert seen["images"] >= 5
    assert seen["broken"] == [] and seen["errors"] == [] and seen["console"] == [], seen


@pytest.mark.slow
def test_the_chromium_check_catches_a_broken_image(orchard_build, tmp_path: Path) -> None:
    """The check above can fail: point one image at a file that does not exist."""
    _needs_chromium()
    _, out = orchard_build
    broken = tmp_path / "broken"
    broken.mkdir()
    for path in [out / "report.html", *out.glob("report_*.png")]:
        shutil.copy(path, broken)
    page = (broken / "report.html").read_text()
    (broken / "report.html").write_text(page.replace('src="report_drift.png"', 'src="report_missing.png"', 1))
    seen = _open_in_chromium(broken)
    assert seen["broken"] == ["report_missing.png"]
    assert any("report_missing.png" in error for error in seen["errors"])


@pytest.mark.slow
def test_degeneracy_is_plotted_when_the_build_wrote_it(orchard_build, tmp_path: Path) -> None:
    _, out = orchard_build
    copy = tmp_path / "out"
    shutil.copytree(out, copy)
    stamps, _ = read_tum(copy / "odometry.tum")
    flagged = np.zeros(len(stamps), bool)
    flagged[100:163] = True  # 63 scans: a known share
    with open(copy / "degeneracy.csv", "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["scan_index", "stamp", "eig_min", "eig_max", "weak_x", "weak_y", "weak_z", "degenerate"])
        for i, (stamp, flag) in enumerate(zip(stamps, flagged)):
            writer.writerow([i, f"{stamp // 10**9}.{stamp % 10**9:09d}", 5.0 if flag else 400.0, 9000.0, 1, 0, 0, int(flag)])
    write_report(copy)
    page, text = _check_page(copy)
    assert "report_degeneracy.png" in page.images
    share = 100 * 63 / len(stamps)
    assert f"{share:.1f} %" in text and f"63 of {len(stamps)} scans" in text
    # The ground truth recorded by the build is found again without --gt.
    assert "report_errors.png" in page.images


@pytest.mark.slow
def test_the_page_shows_markup_in_its_inputs_as_text(orchard_build, tmp_path: Path) -> None:
    """A bag path and a loop reason holding HTML are escaped by the templates, not run."""
    _, out = orchard_build
    copy = tmp_path / "hostile"
    shutil.copytree(out, copy)
    hostile = "<script>alert(1)</script> & <img src=x>"  # no quotes: escaped alike by html and jinja2
    summary = json.loads((copy / "summary.json").read_text())
    summary["input"] = f"/data/{hostile}/bag"
    summary["warnings"] = [hostile]
    (copy / "summary.json").write_text(json.dumps(summary))
    rows = _loop_rows(copy)
    rows[0]["reason"] = hostile
    with open(copy / "loops.csv", "w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(rows[0]))
        writer.writeheader()
        writer.writerows(rows)
    write_report(copy)
    page, text = _check_page(copy)  # no <script>, no foreign <img>
    assert "<script>" not in text and html.escape(hostile) in text
    assert text.count(html.escape(hostile)) >= 3  # the sub-title, the loop table, the warnings


# -- the real balm bag --------------------------------------------------------------------

@pytest.mark.slow
def test_balm_build_report_renders_without_ground_truth(balm_build: Path) -> None:
    page, text = _check_page(balm_build)
    assert "report_errors.png" not in page.images and "Against ground truth" not in text
    assert {"report_top_view.png", "report_map.png", "report_drift.png"} <= set(page.images)
    summary = json.loads((balm_build / "summary.json").read_text())
    assert html.escape(summary["input"]) in text
    for field in summary["fields"]:
        assert field in text
    for stage in summary["stage_seconds"]:
        assert f"<td class=\"text\">{stage}</td>" in text


@pytest.mark.slow
def test_map_report_adds_the_reference_on_demand(balm_build: Path, real_data: Path, tmp_path: Path) -> None:
    copy = tmp_path / "balm"
    shutil.copytree(balm_build, copy)
    reference = real_data / "balm_ouster" / "reference_lio_tum.txt"
    result = run_map("report", str(copy), "--gt", str(reference))
    assert result.returncode == 0, result.stderr
    assert result.stdout.strip() == str(copy / "report.html")
    page, text = _check_page(copy)
    assert "report_errors.png" in page.images and "reference_lio_tum.txt" in text
    facts = compute_facts(load_build_output(copy), read_tum(reference))
    assert facts.truth["optimized"].ate.rmse < 0.25  # as test_build checks against the same reference


@pytest.mark.slow
def test_balm_report_opens_in_chromium_without_errors(balm_build: Path) -> None:
    _needs_chromium()
    seen = _open_in_chromium(balm_build)
    assert seen["images"] >= 3
    assert seen["broken"] == [] and seen["errors"] == [] and seen["console"] == [], seen


def test_map_report_refuses_a_folder_that_is_not_a_build(tmp_path: Path) -> None:
    (tmp_path / "summary.json").write_text("{}")
    result = run_map("report", str(tmp_path))
    assert result.returncode == 2
    assert result.stderr.startswith("error: ") and "missing" in result.stderr and "Traceback" not in result.stderr
    assert not (tmp_path / "report.html").exists()


@pytest.mark.slow
def test_no_report_flag_and_a_build_without_loops(real_data: Path, tmp_path: Path) -> None:
    """Six real KITTI scans: no loop at all; --no-report writes none, `map report` adds it."""
    out = tmp_path / "kitti"
    result = run_map("build", str(real_data / "kitti00_frames" / "consecutive"), "--out", str(out), "--quiet", "--no-report")
    assert result.returncode == 0, result.stderr
    assert not (out / "report.html").exists() and not list(out.glob("report_*.png"))
    assert (out / "loops_detail.json").is_file()
    result = run_map("report", str(out))
    assert result.returncode == 0, result.stderr
    page, text = _check_page(out)
    assert "0 candidates, 0 accepted" in text
    assert HEADLINES["odometry only"][1] in text
    assert not list(out.glob(".report-*")), "scratch folder left behind"


def test_the_banner_says_when_a_map_is_not_reliably_corrected() -> None:
    """A build whose graph still contradicts its loops is never headed "corrected", and a
    corrected map with doubtful odometry is a warning that lists where."""
    span = "odometry unreliable between scans 10 and 40 (velocity jump)"
    doubtful = _health_banner({"map_status": "doubtful", "warnings": ["2 of 9 accepted loops still disagree"],
                               "odometry": {"unreliable": []}})
    assert doubtful["tone"] == "bad" and "doubtful" in doubtful["headline"]
    assert "corrected:" not in doubtful["headline"].lower()
    shaky = _health_banner({"map_status": "corrected", "warnings": [span],
                            "odometry": {"unreliable": [{"first_scan": 10, "last_scan": 40}]}})
    assert shaky["tone"] == "warn" and shaky["lines"] == [span]
    assert _health_banner({"map_status": "corrected", "warnings": [], "odometry": {"unreliable": []}})["tone"] == "good"
    assert _health_banner(None) is None
