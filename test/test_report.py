"""dual-psd-calib report: the HTML report and its figures, opened in a real headless browser."""

import html
import re
import shutil
import subprocess

import pytest
from bags import unclosed_mcap
from cells import simulated

from dual_psd_calib.errors import InputError
from dual_psd_calib.io.bag import write_joint_sets
from dual_psd_calib.report.html import STEPS, build_report

FIGURES = {"spread.png", "residuals.png", "parameters.png", "coverage.png", "cv.png"}
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
# As the machine notes say: headless, no sandbox (root), and no background networking (a closed network).
FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
         "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def report(tmp_path_factory, cell):
    tmp = tmp_path_factory.mktemp("report")
    bag = write_joint_sets(tmp / "bag", simulated(cell, 2).joint_sets)
    steps = []
    index = build_report(bag, tmp / "out", cell.model, progress=lambda d, n: steps.append((d, n)))
    return bag, index, steps


def test_report_files(report, cell):
    bag, index, steps = report
    assert steps[-1] == (STEPS, STEPS) and len(steps) == STEPS
    assert {p.name for p in (index.parent / "figures").iterdir()} == FIGURES
    text = index.read_text()
    for f in FIGURES:
        assert f'src="figures/{f}"' in text
    for name in cell.model.joint_names[1:]:
        assert name in text
    assert "95 % interval" in text and "converged and identifiable" in text
    # Issue 11: the adequacy test and the offsets' bias budget (d_6: the largest lever on delta_2).
    assert re.search(r"chi-square [0-9.]+ for 91 degrees of freedom.*<b>passed</b>", text)
    assert "<h2>Bias budget</h2>" in text and "<td>d_6</td>" in text
    import matplotlib.image as mpimg
    for f in FIGURES:
        img = mpimg.imread(index.parent / "figures" / f)
        assert img.shape[0] > 300 and img.shape[1] > 600 and img.std() > 0.05, f
    with pytest.raises(InputError, match="exists already"):
        build_report(bag, index.parent, cell.model)
    assert not any(p.name.startswith(".") for p in index.parent.parent.iterdir())   # no partial report left


def test_a_report_of_an_interrupted_recording_says_so_as_identify_does(tmp_path, cell, capsys):
    """A bag whose recording was interrupted: the report's warnings carry the note identify's (and
    validate's) result carries, word for word."""
    import json

    from dual_psd_calib.cli.main import main
    js = simulated(cell, 2).joint_sets
    bag = unclosed_mcap(tmp_path / "bag", [(label, 10**9 * (j + 1), q)
                                           for j, (label, q) in enumerate(zip(js.placements, js.q_rad))])
    assert main(["identify", str(bag), "--json"]) == 0
    (note,) = [w for w in json.loads(capsys.readouterr().out)["warnings"] if "not closed" in w]
    assert "interrupted" in note
    text = build_report(bag, tmp_path / "out", cell.model).read_text()
    warnings = text.split("<h2>Warnings</h2>", 1)[1].split("</ul>", 1)[0]
    assert f"<li>{html.escape(note)}</li>" in warnings


@pytest.mark.skipif(CHROMIUM is None, reason="Debian's chromium is not installed (.ci/run installs it)")
def test_report_renders_in_headless_chromium_with_every_figure(report, tmp_path):
    _, index, _ = report
    args = [CHROMIUM, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}", "--virtual-time-budget=10000"]
    dom = subprocess.run(args + ["--dump-dom", index.as_uri()], capture_output=True, text=True, timeout=120)
    assert dom.returncode == 0, dom.stderr[-1000:]
    m = re.search(r'<body data-figures="(\d+)/(\d+)"', dom.stdout)
    assert m, dom.stdout[:500]
    assert m.group(1) == m.group(2) == str(len(FIGURES)), m.group(0)      # every figure decoded in the browser
    shot = tmp_path / "page.png"
    run = subprocess.run(args + [f"--screenshot={shot}", "--window-size=1200,2400", index.as_uri()],
                         capture_output=True, text=True, timeout=120)
    assert run.returncode == 0 and shot.is_file(), run.stderr[-1000:]
    import matplotlib.image as mpimg
    img = mpimg.imread(shot)
    assert img.shape[:2] == (2400, 1200) and img.std() > 0.05              # a rendered page, not a blank one


def test_cli_report(tmp_path, report, capsys):
    from dual_psd_calib.cli.main import main
    bag, _, _ = report
    assert main(["report", str(bag), "--output", str(tmp_path / "r"), "--loss", "huber"]) == 0
    out = capsys.readouterr()
    assert out.out.strip() == f"report written: {tmp_path / 'r' / 'index.html'}"
    assert "huber" in (tmp_path / "r" / "index.html").read_text()
    assert main(["report", str(bag), "--output", str(tmp_path / "r")]) == 2
    assert "exists already" in capsys.readouterr().err


def test_cli_report_refuses_the_options_it_would_not_use(tmp_path, report, capsys):
    """The page shows an offsets fit: --model-scope full or a reference length are refused, not dropped."""
    from dual_psd_calib.cli.main import main
    bag, _, _ = report
    for extra in (["--model-scope", "full"], ["--reference-length-m", "0.27"]):
        assert main(["report", str(bag), "--output", str(tmp_path / "r"), *extra]) == 2
        err = capsys.readouterr().err
        assert "offsets only" in err and len(err.strip().splitlines()) == 1, err
        assert not (tmp_path / "r").exists()
