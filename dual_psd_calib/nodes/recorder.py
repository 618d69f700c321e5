"""``recorder``: records one aimed joint set on request, when the arm is still and both spots are centred.

Every joint set is written to a crash-safe log on disk (a new run directory
per run) before it is published, latched, on ``calibration/joint_sets``.
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
from rclpy.node import Node
from geometry_msgs.msg import PointStamped
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from ..core.model import load_model
from ..core.recording import JointSet, JointSetLog, PlacementLabels, SpotMonitor, StillnessDetector
from ..errors import CalibError, InputError
from .common import (ERROR, JOINT_SETS, JOINT_STATES, LATCHED, OK, PSD1_SPOT, PSD2_SPOT, STREAM, WARN,
                     Diagnostics, declare, run)

DEFAULT_OUTPUT_DIR = "~/.ros/dual_psd_calib/runs"
CALIBRATION_CLEAR = "calibration/clear"
# A header.stamp within this much before our clock is taken as the sample time.
STAMP_WINDOW_S = 2.0


def _joint_names_default() -> list[str]:
    try:
        return list(load_model().joint_names)
    except CalibError:
        return [f"joint_{i}" for i in range(1, 7)]


class Recorder(Node):
    NODE_NAME = "recorder"

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        out = declare(self, "output_dir", DEFAULT_OUTPUT_DIR,
                      "directory for the joint-set logs, one new run directory per run (~ expanded; created if missing)")
        self.prefix = declare(self, "placement_prefix", "placement",
                              "placement labels are <prefix>_1, <prefix>_2, ... (header.frame_id of each joint set)")
        tol = declare(self, "spot_tolerance_m", 5e-6,
                      "each spot, averaged over the settle window, must be within this of its PSD centre [m]",
                      lo=1e-7, hi=1e-3)
        still_tol = declare(self, "still_tolerance_rad", 2e-5,
                            "the arm is still when no joint moves more than this within the settle window [rad] "
                            "(spread of the window's thirds' averages, so reading noise is not motion)",
                            lo=1e-7, hi=1e-2)
        window = declare(self, "settle_window_s", 0.3,
                         "readings are averaged over this window, in which the arm must be still [s]", lo=0.02, hi=5.0)
        spot_age = declare(self, "spot_max_age_s", 0.2,
                           "spots older than this are stale and refuse a record [s]", lo=0.005, hi=10.0)
        joint_age = declare(self, "joint_states_max_age_s", 0.2,
                            "joint_states older than this are stale and refuse a record [s]", lo=0.005, hi=10.0)
        vel_tol = declare(self, "still_velocity_tolerance_rad_s", 0.0,
                          "if > 0 and joint_states carry velocities: the RMS velocity of every joint over the "
                          "settle window must be below this [rad/s] (0: velocities are not checked)", lo=0.0, hi=10.0)
        names = declare(self, "joint_names", _joint_names_default(),
                        "the six joint names of the arm, in the model's order (the order of every joint set)")
        names = [str(n) for n in names]
        if len(names) != 6 or len(set(names)) != 6 or not all(n.strip() for n in names):
            raise InputError(f"parameter joint_names: need 6 distinct non-empty names, got {names}")
        self.joint_names = tuple(names)
        self.output_dir = Path(os.path.expanduser(out))
        try:
            self.output_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(f"parameter output_dir: cannot create {self.output_dir}: {exc.strerror or exc}") from None
        if not os.access(self.output_dir, os.W_OK | os.X_OK):
            raise InputError(f"parameter output_dir: {self.output_dir} is not writable")

        self.labels = PlacementLabels(self.prefix)
        self.still = StillnessDetector(window, still_tol, max_age_s=joint_age, velocity_tol_rad_s=vel_tol,
                                       joint_names=self.joint_names)
        self.spots = SpotMonitor(tol, spot_age, window_s=window)
        self.log: JointSetLog | None = None          # created at the first record (and after a clear)
        self.logs: list[Path] = []
        self.sets: list[JointSet] = []
        self.name_problem = ""                       # why the last joint_states could not be used
        self.log_error = ""
        self._index: list[int] | None = None
        self._index_key: tuple | None = None

        self.pub = self.create_publisher(JointState, JOINT_SETS, LATCHED)
        self.create_subscription(JointState, JOINT_STATES, self._on_joint_states, STREAM)
        self.create_subscription(PointStamped, PSD1_SPOT, lambda m: self._on_spot(1, m), STREAM)
        self.create_subscription(PointStamped, PSD2_SPOT, lambda m: self._on_spot(2, m), STREAM)
        self.create_service(Trigger, "~/record", self._record)
        self.create_service(Trigger, "~/clear", self._clear)
        self.create_service(Trigger, "~/next_placement", self._next_placement)
        self._calib_clear = self.create_client(Trigger, CALIBRATION_CLEAR)
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add("recording", self._diagnose)
        self.get_logger().info(
            f"recording {', '.join(self.joint_names)} into {self.output_dir}; placement {self.labels.current}; "
            f"settle window {window:.2f} s, still < {still_tol * 1e6:.1f} urad, spots < {tol * 1e6:.1f} um")

    # ------------------------------------------------------------ streams

    def _now(self) -> float:
        return self.get_clock().now().nanoseconds * 1e-9

    def _time_of(self, header) -> float:
        """When a sample was taken: its header.stamp if that is on our clock, else its arrival.

        A node that falls behind (a loaded machine) must not take queued old
        samples for fresh ones; a driver stamping with another clock (or
        zero) falls back to the arrival time.
        """
        now = self._now()
        t = header.stamp.sec + header.stamp.nanosec * 1e-9
        return t if now - STAMP_WINDOW_S <= t <= now + 0.05 else now

    def _on_joint_states(self, msg: JointState) -> None:
        names = tuple(msg.name)
        key = (names, len(msg.position))
        if key != self._index_key:
            self._index_key = key
            self._index = None
            if len(msg.position) != len(names):
                self.name_problem = f"joint_states has {len(names)} names but {len(msg.position)} positions"
            elif len(set(names)) != len(names):
                self.name_problem = f"joint_states has duplicate joint names {list(names)}"
            elif not set(self.joint_names) <= set(names):
                missing = [n for n in self.joint_names if n not in names]
                self.name_problem = (f"joint names don't match: joint_states has {list(names)}, expected "
                                     f"{list(self.joint_names)} (missing {', '.join(missing)})")
            else:
                self.name_problem = ""
                self._index = [names.index(n) for n in self.joint_names]
            if self.name_problem:
                self.get_logger().warning(self.name_problem, throttle_duration_sec=5.0)
        if self._index is None:
            return
        q = [msg.position[i] for i in self._index]
        v = [msg.velocity[i] for i in self._index] if len(msg.velocity) == len(names) else None
        self.still.add(self._time_of(msg.header), q, v)

    def _on_spot(self, psd: int, msg: PointStamped) -> None:
        self.spots.add_one(psd, self._time_of(msg.header), (msg.point.x, msg.point.y))

    # ----------------------------------------------------------- services

    def _in_placement(self, label: str) -> int:
        return sum(1 for s in self.sets if s.placement == label)

    def _record(self, request, response):
        now = self._now()
        stamp = self.get_clock().now()
        reasons = []
        still = self.still.still(now)
        if not still:
            # A message with other joints (a second publisher, e.g. a gripper) does no harm while
            # ours keep coming; when they don't, it is probably why.
            reasons.append(f"{self.name_problem}; {still.reason}" if self.name_problem else still.reason)
        centred = self.spots.centred(now)
        if not centred:
            reasons.append(centred.reason)
        if reasons:
            response.success = False
            response.message = "not recorded: " + "; ".join(reasons)
            self.get_logger().info(response.message)
            return response
        q = self.still.mean(now)
        s1, s2 = self.spots.mean(now)
        label = self.labels.current
        js = JointSet(names=self.joint_names, positions=tuple(float(v) for v in q), stamp_ns=stamp.nanoseconds,
                      placement=label, spot1_m=(float(s1[0]), float(s1[1])), spot2_m=(float(s2[0]), float(s2[1])),
                      extra={"samples": self.still.samples(now)})
        try:
            if self.log is None:
                self.log = JointSetLog(self.output_dir)
                self.logs.append(self.log.path)
                self.get_logger().info(f"joint-set log: {self.log.path}")
            self.log.append(js)
        except CalibError as exc:
            self.log_error = str(exc)
            response.success = False
            response.message = f"not recorded: {exc}"
            self.get_logger().error(response.message)
            return response
        self.log_error = ""
        self.sets.append(js)
        msg = JointState()
        msg.header.stamp = stamp.to_msg()
        msg.header.frame_id = label
        msg.name = list(self.joint_names)
        msg.position = [float(v) for v in q]
        self.pub.publish(msg)
        r1, r2 = (float(np.hypot(*s)) * 1e6 for s in (s1, s2))
        response.success = True
        response.message = (f"joint set {len(self.sets)} ({label}, {self._in_placement(label)} in this placement) "
                            f"recorded; spots {r1:.1f}/{r2:.1f} um")
        self.get_logger().info(response.message)
        return response

    def _next_placement(self, request, response):
        old, n = self.labels.current, self._in_placement(self.labels.current)
        new = self.labels.next()
        response.success = True
        response.message = f"placement {new} started ({old}: {n} joint set{'s' if n != 1 else ''})"
        self.get_logger().info(response.message)
        return response

    def _clear(self, request, response):
        n = len(self.sets)
        self.sets.clear()
        kept = self.log.path if self.log is not None else None
        if self.log is not None:
            self.log.close()
            self.log = None          # the next record starts a new run directory
        # A new publisher: late subscribers must not get the forgotten sets from the latched history.
        self.destroy_publisher(self.pub)
        self.pub = self.create_publisher(JointState, JOINT_SETS, LATCHED)
        told = ""
        if self._calib_clear.service_is_ready():
            self._calib_clear.call_async(Trigger.Request())
            told = f"; asked {self._calib_clear.srv_name} to forget them too"
        response.success = True
        response.message = (f"cleared {n} joint set{'s' if n != 1 else ''}"
                            + (f" (log kept: {kept})" if kept else "") + told)
        self.get_logger().info(response.message)
        return response

    # -------------------------------------------------------- diagnostics

    def _diagnose(self):
        now = self._now()
        still = self.still.still(now)
        centred = self.spots.centred(now)
        r1, r2 = self.spots.offsets(now)
        values = {
            "sets recorded": len(self.sets),
            "current placement": self.labels.current,
            "sets in placement": self._in_placement(self.labels.current),
            "still": "yes" if still else f"no: {still.reason}",
            "centred": "yes" if centred else f"no: {centred.reason}",
            "spot offsets [um]": f"{r1 * 1e6:.1f}/{r2 * 1e6:.1f}",
            "log path": str(self.log.path) if self.log is not None else "(a new run directory at the next record)",
        }
        if self.log_error:
            return ERROR, self.log_error, values
        if not still and self.name_problem:
            return WARN, f"{self.name_problem}; {still.reason}", values
        if "stale" in still.reason or "no joint_states" in still.reason:
            return WARN, still.reason, values
        if "stale" in centred.reason or "no spots" in centred.reason or "no PSD" in centred.reason:
            return WARN, centred.reason, values
        text = f"{len(self.sets)} joint sets; {self.labels.current}; " + \
            ("ready to record" if still and centred else "not ready: " + "; ".join(
                r for r in (still.reason, centred.reason) if r))
        return OK, text, values

    def shutdown(self) -> None:
        if self.log is not None:
            self.log.close()
            self.log = None


def main(args: list[str] | None = None) -> int:
    return run(Recorder, args)


if __name__ == "__main__":
    sys.exit(main())
