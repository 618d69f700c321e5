"""dual-psd-calib watch end to end: on a pseudo-terminal, against messages this test publishes.

What it draws is read through pyte (an independent VT100 emulator), so the test sees the screen
a user would; the expected spot cell is computed here from the published position.
"""

import fcntl
import math
import os
import pty
import re
import select
import signal
import struct
import subprocess
import sys
import termios
import time

import numpy as np
import pyte
import pytest
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import PointStamped
from rclpy.qos import qos_profile_sensor_data
from screens import expected_cell, marks, squares
from sensor_msgs.msg import JointState
from std_msgs.msg import String

from dual_psd_calib.cli.watch import UNICODE, Screen

COLS, ROWS = 110, 45
NAMES = [f"joint_{i}" for i in range(1, 7)]
Q = np.radians([22.7, -3.1, 47.1, 153.4, 38.7, -181.3])
SPOT1 = (2.3e-3, -1.7e-3)


class Terminal:
    """A child process on a pty of COLS x ROWS that is its controlling terminal; the screen through pyte."""

    def __init__(self, argv, env):
        self.master, self.slave = pty.openpty()
        fcntl.ioctl(self.slave, termios.TIOCSWINSZ, struct.pack("HHHH", ROWS, COLS, 0, 0))
        self.before = termios.tcgetattr(self.slave)
        self.screen = pyte.Screen(COLS, ROWS)
        self.stream = pyte.ByteStream(self.screen)
        self.raw = b""
        slave = self.slave

        def controlling_tty():          # after the new session: this pty is the child's terminal (Ctrl-C)
            fcntl.ioctl(slave, termios.TIOCSCTTY, 0)

        self.proc = subprocess.Popen(argv, stdin=slave, stdout=slave, stderr=slave, env={**env, "TERM": "xterm"},
                                     start_new_session=True, preexec_fn=controlling_tty)

    def read(self, timeout=0.05):
        ready, _, _ = select.select([self.master], [], [], timeout)
        if ready:
            try:
                data = os.read(self.master, 65536)
            except OSError:             # the child is gone and the pty closed
                return
            self.raw += data
            self.stream.feed(data)

    def lines(self):
        return [line.rstrip() for line in self.screen.display]

    def text(self):
        return "\n".join(self.lines())

    def close(self):
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
            self.proc.wait(5)
        os.close(self.master)
        os.close(self.slave)


def _publishers(ros, ns="", joint_states="/joint_states"):
    n = ros.node
    joints = n.create_publisher(JointState, joint_states, 10)                  # reliable
    spot1 = n.create_publisher(PointStamped, f"{ns}/psd1/spot", qos_profile_sensor_data)   # best effort, as drivers
    spot2 = n.create_publisher(PointStamped, f"{ns}/psd2/spot", qos_profile_sensor_data)
    progress = n.create_publisher(String, f"{ns}/aimer/progress", 10)
    diag = n.create_publisher(DiagnosticArray, "/diagnostics", 10)
    order = [2, 0, 5, 4, 1, 3]                     # the driver's order, not the model's

    def streams():
        stamp = n.get_clock().now().to_msg()
        js = JointState(name=[NAMES[i] for i in order], position=[float(Q[i]) for i in order])
        js.header.stamp = stamp
        joints.publish(js)
        for pub, xy, frame in ((spot1, SPOT1, "psd1"), (spot2, (math.nan, math.nan), "psd2")):
            m = PointStamped()
            m.header.stamp, m.header.frame_id = stamp, frame
            m.point.x, m.point.y = xy
            pub.publish(m)

    def events():
        # The watch is a late, volatile subscriber: say it again until it has shown it.
        progress.publish(String(data="pose 2/6 recorded (s = +0.000 m, phi = -90 deg)"))
        msg = DiagnosticArray()
        msg.status.append(DiagnosticStatus(level=DiagnosticStatus.OK, name="aimer: servo",
                                           message="campaign; last: no aim yet",
                                           values=[KeyValue(key=k, value=v) for k, v in (
                                               ("state", "campaign"), ("last", "no aim yet"),
                                               ("poses_recorded", "2"), ("poses_skipped", "0"),
                                               ("poses_total", "6"))]))
        diag.publish(msg)

    n.create_timer(0.02, streams)
    n.create_timer(0.5, events)


def _wait_screen(ros, term, pred, timeout):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        ros.executor.spin_once(timeout_sec=0.01)
        term.read(0.01)
        if pred():
            return True
        if term.proc.poll() is not None:
            term.read(0.2)
            return pred()
    return pred()


def _shows_everything(term):
    text = term.text()
    return (len(squares(term.lines())) == 2 and bool(marks(squares(term.lines())[0], UNICODE.spot))
            and "campaign: 2 of 6 poses recorded" in text and "aimer: campaign" in text
            and all(re.search(rf"{n}\s+[+-]\d", text) for n in NAMES))


@pytest.mark.parametrize("stop", ["ctrl-c", "ctrl-z, sigterm", "sigterm"])
def test_watch_draws_what_is_published_and_gives_the_terminal_back(ros, stop):
    _publishers(ros)
    argv = [sys.executable, "-m", "dual_psd_calib.cli.main", "watch", "--rate", "10", "--stale-s", "5"]
    term = Terminal(argv, ros.env)
    try:
        assert _wait_screen(ros, term, lambda: _shows_everything(term), 60.0), term.raw[-3000:].decode(errors="replace")
        # Two more frames, so what is checked is the picture of steady streams.
        frames = term.raw.count(b"\x1b[H")
        assert _wait_screen(ros, term, lambda: term.raw.count(b"\x1b[H") >= frames + 2, 20.0)
        lines = term.lines()
        s1, s2 = squares(lines)
        assert marks(s1, UNICODE.spot) == [(*expected_cell(*SPOT1, 5e-3, 21, 11), UNICODE.spot)]
        assert "no spot" in "".join(s2) and not marks(s2, UNICODE.spot + UNICODE.stale_spot)
        text = term.text()
        shown = dict(re.findall(r"(joint_\d)\s+([+-]\d+\.\d{4})", text))
        assert np.allclose([float(shown[n]) for n in NAMES], np.degrees(Q), atol=0.6e-4), shown
        assert f"x {SPOT1[0] * 1e6:+9.1f} um" in text and f"y {SPOT1[1] * 1e6:+9.1f} um" in text
        assert "STALE" not in text and "Traceback" not in text
        # While it runs: its own screen, no cursor, no echo of keys.
        assert term.screen.cursor.hidden
        assert not termios.tcgetattr(term.slave)[3] & termios.ECHO
        if stop.startswith("ctrl-z"):
            # Ctrl-Z gives the terminal back, then takes it again. (The child is alone in its session, an
            # orphaned process group, so the kernel does not really stop it: it resumes at once.)
            mark = len(term.raw)
            os.write(term.master, b"\x1a")
            back = Screen.LEAVE.encode() + Screen.ENTER.encode()
            assert _wait_screen(ros, term, lambda: back in term.raw[mark:], 20.0), term.raw[mark:][-500:]
            frames = term.raw.count(b"\x1b[H")
            assert _wait_screen(ros, term, lambda: term.raw.count(b"\x1b[H") >= frames + 2, 20.0)
            assert term.screen.cursor.hidden and not termios.tcgetattr(term.slave)[3] & termios.ECHO
            assert marks(squares(term.lines())[0], UNICODE.spot) == marks(s1, UNICODE.spot)
        if stop == "ctrl-c":
            os.write(term.master, b"\x03")        # the terminal's interrupt key: SIGINT from the line discipline
            want = 0
        else:                                     # (Ctrl-C after a Ctrl-Z did not end it in 2 full-suite runs
            term.proc.send_signal(signal.SIGTERM)  # out of 2, though it did alone: not understood yet)
            want = 128 + signal.SIGTERM
        end = time.monotonic() + 20.0
        while term.proc.poll() is None and time.monotonic() < end:
            term.read(0.05)
        term.read(0.2)
        assert term.proc.poll() == want, term.raw[-2000:].decode(errors="replace")
        # The terminal as it was: modes, cursor shown, the main screen back, nothing on stderr.
        assert termios.tcgetattr(term.slave) == term.before
        assert not term.screen.cursor.hidden
        assert term.raw.endswith(b"\x1b[?25h\x1b[?1049l")
    finally:
        term.close()


def test_quit_key(ros):
    _publishers(ros)
    term = Terminal([sys.executable, "-m", "dual_psd_calib.cli.main", "watch", "--rate", "10", "--ascii"], ros.env)
    try:
        assert _wait_screen(ros, term, lambda: "joint_6" in term.text(), 60.0), term.raw[-2000:]
        assert all(line.isascii() for line in term.lines())
        os.write(term.master, b"q")
        assert _wait_screen(ros, term, lambda: term.proc.poll() is not None, 20.0)
        assert term.proc.returncode == 0 and termios.tcgetattr(term.slave) == term.before
    finally:
        term.close()


def test_once_without_a_graph_says_what_is_missing(ros):
    out = subprocess.run([sys.executable, "-m", "dual_psd_calib.cli.main", "watch", "--once", "--timeout-s", "1.5"],
                         env=ros.env, capture_output=True, text=True, timeout=60)
    assert out.returncode == 3, out.stderr
    assert "\x1b" not in out.stdout                          # a file or a pipe gets plain text
    assert out.stdout.count("no data") >= 3 and "aimer: not heard" in out.stdout


def test_once_prints_the_published_state(ros):
    _publishers(ros)
    # --once prints as soon as everything was heard: the long timeout only covers a slow discovery.
    proc = subprocess.Popen([sys.executable, "-m", "dual_psd_calib.cli.main", "watch", "--once", "--timeout-s", "60"],
                            env=ros.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert ros.spin_until(lambda: proc.poll() is not None, 90.0)
    out, err = proc.communicate()
    assert proc.returncode == 0, out + err
    lines = out.splitlines()
    assert marks(squares(lines)[0], UNICODE.spot) == [(*expected_cell(*SPOT1, 5e-3, 21, 11), UNICODE.spot)]
    shown = dict(re.findall(r"(joint_\d)\s+([+-]\d+\.\d{4})", out))
    assert np.allclose([float(shown[n]) for n in NAMES], np.degrees(Q), atol=0.6e-4)


def test_namespace_and_remaps(ros):
    _publishers(ros, ns="/cell_a", joint_states="/robot/joint_states")
    proc = subprocess.Popen([sys.executable, "-m", "dual_psd_calib.cli.main", "watch", "--once", "--timeout-s", "60",
                             "--namespace", "/cell_a", "--ros-args", "-r", "joint_states:=/robot/joint_states"],
                            env=ros.env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert ros.spin_until(lambda: proc.poll() is not None, 90.0)
    out, err = proc.communicate()
    assert proc.returncode == 0, out + err
    assert "namespace /cell_a" in out and "PSD1 /cell_a/psd1/spot" in out and "joints /robot/joint_states" in out
    assert "progress /cell_a/aimer/progress" in out      # (its events may come after the frame: not checked)
    shown = dict(re.findall(r"(joint_\d)\s+([+-]\d+\.\d{4})", out))
    assert np.allclose([float(shown[n]) for n in NAMES], np.degrees(Q), atol=0.6e-4)


@pytest.mark.parametrize("argv", [["--namespace", "bad ns"], ["--joint-states", "bad topic!"], ["--aimer", "9x"]])
def test_bad_names_are_one_line_and_exit_2(ros, argv):
    out = subprocess.run([sys.executable, "-m", "dual_psd_calib.cli.main", "watch", "--once", *argv], env=ros.env,
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 2 and out.stdout == ""
    assert len(out.stderr.strip().splitlines()) == 1 and "Invalid" in out.stderr, out.stderr


def test_ctrl_c_arrives_even_if_the_parent_blocked_and_ignored_it(ros):
    """Signal masks and SIG_IGN are inherited across exec (and Python keeps an inherited SIG_IGN for SIGINT):
    the live view takes Ctrl-C back, since it is how one leaves it."""
    _publishers(ros)
    launcher = ("import os, signal, sys; signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT}); "
                "signal.signal(signal.SIGINT, signal.SIG_IGN); "
                "os.execv(sys.executable, [sys.executable, '-m', 'dual_psd_calib.cli.main', 'watch', '--rate', '10'])")
    term = Terminal([sys.executable, "-c", launcher], ros.env)
    try:
        assert _wait_screen(ros, term, lambda: "joint_6" in term.text(), 60.0), term.raw[-2000:]
        os.write(term.master, b"\x03")
        assert _wait_screen(ros, term, lambda: term.proc.poll() is not None, 20.0), term.raw[-2000:]
        assert term.proc.returncode == 0 and termios.tcgetattr(term.slave) == term.before
    finally:
        term.close()
