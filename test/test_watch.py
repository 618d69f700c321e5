"""dual-psd-calib watch, without ROS or a terminal: the Watcher's snapshot and the pure renderer.

Frames are read back with the parser below (independent of the renderer's code), and where a
spot must land is computed here from the cell edges (numpy), not with the module's cell_of.
"""

import math
import re

import numpy as np
import pytest
from screens import expected_cell, marks, squares

from dual_psd_calib.cli.main import main
from dual_psd_calib.cli.watch import ASCII, UNICODE, Watcher, render

NAMES = [f"joint_{i}" for i in range(1, 7)]
TOPICS = {"joint_states": "/joint_states", "psd1": "/psd1/spot", "psd2": "/psd2/spot",
          "progress": "/aimer/progress", "diagnostics": "/diagnostics"}


def watcher(**kw):
    return Watcher(NAMES, kw.pop("half_widths", (5e-3, 5e-3)), topics=TOPICS, **kw)


@pytest.mark.parametrize("columns,rows", [(21, 11), (31, 15)])
def test_spots_land_in_the_cell_that_holds_them(columns, rows):
    rng = np.random.default_rng(3)
    hw = (5e-3, 4e-3)
    for _ in range(40):
        w = watcher(half_widths=hw)
        p1 = rng.uniform(-hw[0], hw[0], 2)
        p2 = rng.uniform(-hw[1], hw[1], 2)
        w.spot(0, *p1, t=10.0)
        w.spot(1, *p2, t=10.0)
        frame = render(w.snapshot(10.1), width=120, columns=columns, rows=rows)
        sq = squares(frame)
        assert len(sq) == 2 and all(len(s) == rows and len(s[0]) == columns for s in sq)
        for s, p, h in zip(sq, (p1, p2), hw):
            assert marks(s, UNICODE.spot) == [(*expected_cell(p[0], p[1], h, columns, rows), UNICODE.spot)]
        # The readout says the same numbers, in micrometres.
        text = "\n".join(frame)
        assert f"x {p1[0] * 1e6:+9.1f} um" in text and f"y {p2[1] * 1e6:+9.1f} um" in text


def test_the_centre_is_marked_and_a_centred_spot_covers_it():
    w = watcher()
    w.spot(0, 0.0, 0.0, t=0.0)
    w.spot(1, 4e-3, 4e-3, t=0.0)
    s1, s2 = squares(render(w.snapshot(0.1)))
    assert marks(s1, UNICODE.spot) == [(10, 5, UNICODE.spot)] and not marks(s1, "+")
    assert marks(s2, "+") == [(10, 5, "+")]                                   # centre of 21 x 11
    assert all(ch == UNICODE.axis for c, r, ch in marks(s2, UNICODE.axis + " ") if c == 10 and r != 5)


def test_lost_spot_and_no_data():
    w = watcher()
    w.spot(0, math.nan, math.nan, t=5.0)                  # the driver: no valid spot
    frame = render(w.snapshot(5.2))
    s1, s2 = squares(frame)
    assert "no spot" in "".join(s1) and not marks(s1, UNICODE.spot + UNICODE.stale_spot)
    assert "no data" in "".join(s2)                         # PSD2: nothing heard at all
    assert "+" in s1[5]                                     # the centre still shows beside the note
    assert any(line.startswith("no spot") for line in frame)


def test_stale_streams_are_flagged():
    w = watcher(stale_s=1.0)
    w.spot(0, 1e-3, 1e-3, t=0.0)
    w.spot(1, 1e-3, 1e-3, t=9.5)
    w.joint_state(NAMES, [0.1] * 6, [], t=0.0)
    frame = render(w.snapshot(10.0))
    s1, s2 = squares(frame)
    assert marks(s1, UNICODE.stale_spot) and not marks(s1, UNICODE.spot)       # last seen, hollow
    assert marks(s2, UNICODE.spot) and not marks(s2, UNICODE.stale_spot)
    text = "\n".join(frame)
    assert "STALE 10.0 s" in text                           # PSD1's and the joints' age
    assert text.count("STALE") == 2
    assert re.search(r"joints /joint_states\s+STALE 10\.0 s", text)
    assert not w.fresh(10.0)
    w.spot(0, 1e-3, 1e-3, t=9.9)
    w.joint_state(NAMES, [0.1] * 6, [], t=9.9)
    assert w.fresh(10.0)
    assert "STALE" not in "\n".join(render(w.snapshot(10.0)))


def test_joint_readings_in_degrees_in_the_models_order():
    w = watcher()
    q = np.radians([12.3456, -45.0, 90.1234, -179.9, 0.0001, 400.0])
    order = [3, 0, 5, 1, 4, 2]
    names = ["gripper"] + [NAMES[i] for i in order]         # the driver's order, one extra joint
    w.joint_state(names, [0.5] + [q[i] for i in order], [0.0] + [0.01 * i for i in order], t=1.0)
    text = "\n".join(render(w.snapshot(1.0)))
    shown = dict(re.findall(r"(joint_\d)\s+([+-]\d+\.\d{4})", text))
    assert list(shown) == NAMES
    assert np.allclose([float(shown[n]) for n in NAMES], np.degrees(q), atol=0.6e-4)
    qd = dict(re.findall(r"(joint_\d)\s+[+-]\d+\.\d{4}\s+([+-]\d+\.\d{3})", text))
    assert np.allclose([float(qd[n]) for n in NAMES], np.degrees(0.01 * np.arange(6)), atol=0.6e-3)
    assert "gripper" not in text


def test_a_joint_state_that_cannot_be_used_is_said_and_the_last_good_one_kept():
    w = watcher()
    w.joint_state(NAMES, [0.1] * 6, [], t=1.0)
    w.joint_state(NAMES, [0.2] * 5, [], t=2.0)              # 5 positions for 6 names
    text = "\n".join(render(w.snapshot(2.0)))
    assert "dropped 1: 5 positions for 6 joint names" in text
    assert f"{math.degrees(0.1):+11.4f}" in text


def aimer_status(state="campaign", last="no aim yet", poses=(3, 1, 9), clock="steady", level=0):
    """The aimer's servo status as /diagnostics carries it: the message is prose for people."""
    values = [("state", state), ("last", last), ("clock", clock)]
    values += list(zip(("poses_recorded", "poses_skipped", "poses_total"), (str(v) for v in poses)))
    return ("aimer: servo", level, f"{state}, for people", values)


def test_progress_and_the_aimer_state():
    w = watcher()
    for k in range(1, 5):
        w.progress(f"pose {k}/9 recorded (s = -0.120 m, phi = -90 deg)", t=float(k))
    w.progress("skipped s = +0.120 m, phi = +90 deg: \x1b[2Jjoint_5 limit", t=5.0)
    w.diagnostics([aimer_status(), ("psd_driver: spots", 1, "spots invalid in 12 % of samples", [])], t=5.0)
    frame = render(w.snapshot(6.0))
    text = "\n".join(frame)
    # State and last outcome from their own values, not from the message.
    assert "aimer: campaign  [OK]  last: no aim yet  (1.0 s)" in text
    # The poses from the status values (3 recorded, 1 skipped: 4 of the 9 points done), not the texts.
    bar = re.search(r"campaign: 3 of 9 poses recorded, 1 skipped\s+(\S+)", text).group(1)
    assert bar == UNICODE.bar[0] * round(20 * 4 / 9) + UNICODE.bar[1] * (20 - round(20 * 4 / 9))
    # The newest three messages, newest last, with their ages; control characters shown escaped.
    assert [m.group(1) for m in re.finditer(r"(\d+\.\d) s ago", text)] == ["3.0", "2.0", "1.0"]
    assert "\x1b" not in text and "\\x1b[2Jjoint_5 limit" in text
    assert re.search(r"WARN\s+psd_driver: spots\s+spots invalid in 12 % of samples", text)
    assert "pose 1/9" not in text


def test_the_campaign_line_comes_from_the_status_values_only():
    w = watcher()
    w.progress("pose 4/9 recorded (s = -0.120 m, phi = -90 deg)", t=0.0)
    w.diagnostics([aimer_status(state="idle", poses=(0, 0, 0))], t=0.0)
    text = "\n".join(render(w.snapshot(0.0)))
    assert "campaign:" not in text                          # no campaign yet, whatever the texts say
    w.diagnostics([aimer_status(poses=(9, 0, 9))], t=0.0)
    assert f"campaign: 9 of 9 poses recorded  {UNICODE.bar[0] * 20}" in "\n".join(render(w.snapshot(0.0)))
    w.diagnostics([aimer_status(poses=("x", 0, 9))], t=0.0)   # garbled: no line, no crash
    assert "campaign:" not in "\n".join(render(w.snapshot(0.0)))


def test_an_aimer_on_sim_time_shows_its_clock_and_one_without_the_values_its_message():
    w = watcher()
    w.diagnostics([aimer_status(state="aim", clock="sim time 5012.345 s (standing still)")], t=0.0)
    text = "\n".join(render(w.snapshot(0.0)))
    assert "aimer: aim  [OK]  last: no aim yet  clock: sim time 5012.345 s (standing still)" in text
    w.diagnostics([("aimer: servo", 1, "idle; something", [("state", "idle")])], t=0.0)
    assert "aimer: idle  [WARN]  idle; something" in "\n".join(render(w.snapshot(0.0)))


def test_the_aimer_not_heard_and_stale_diagnostics():
    w = watcher(stale_s=1.0)
    text = "\n".join(render(w.snapshot(0.0)))
    assert "aimer: not heard" in text and "nothing yet" in text
    w.diagnostics([aimer_status(state="idle", last="x", level=2)], t=0.0)
    text = "\n".join(render(w.snapshot(2.0)))
    assert "[ERROR]" in text and "STALE" not in text        # /diagnostics comes once a second
    assert "STALE" in "\n".join(render(w.snapshot(3.5)))


def test_a_spot_outside_the_square_is_put_at_its_edge_and_said():
    w = watcher()
    w.spot(0, 7e-3, -9e-3, t=0.0)
    frame = render(w.snapshot(0.0))
    s1 = squares(frame)[0]
    assert marks(s1, UNICODE.off_square) == [(20, 10, UNICODE.off_square)]
    assert "OUTSIDE" in "\n".join(frame)


def test_narrow_and_short_terminals():
    w = watcher()
    w.spot(0, 1e-3, 2e-3, t=0.0)
    w.spot(1, -1e-3, 2e-3, t=0.0)
    w.joint_state(NAMES, [0.1] * 6, [], t=0.0)
    wide = render(w.snapshot(0.0), width=100)
    narrow = render(w.snapshot(0.0), width=40)
    assert max(len(s) for s in narrow) <= 40
    # Stacked, not cut: both squares and every joint are still there.
    assert len(squares(narrow)) == 2 and len(squares(wide)) == 2
    assert all(n in "\n".join(narrow) for n in NAMES)
    assert len(render(w.snapshot(0.0), width=100, height=20)) == 20


def test_ascii_frames_are_ascii():
    w = watcher()
    w.spot(0, 1e-3, 2e-3, t=0.0)
    w.progress("pose 1/2 recorded", t=0.0)
    frame = render(w.snapshot(0.0), glyphs=ASCII)
    assert all(line.isascii() for line in frame)
    s1 = squares(frame, ASCII)[0]
    assert marks(s1, ASCII.spot) == [(*expected_cell(1e-3, 2e-3, 5e-3, 21, 11), ASCII.spot)]


@pytest.mark.parametrize("argv,needle", [
    (["--rate", "0"], "--rate must be a positive number"),
    (["--rate", "nan"], "--rate must be a positive number"),
    (["--half-width-m", "-1"], "--half-width-m"),
    (["--half-width-m", "0.005", "0.005", "0.005"], "--half-width-m"),
    (["--stale-s", "-2"], "--stale-s"),
])
def test_bad_options_are_one_line_and_exit_2(argv, needle, capsys):
    assert main(["watch", "--once", *argv]) == 2
    err = capsys.readouterr().err
    assert needle in err and len(err.strip().splitlines()) == 1 and "Traceback" not in err
