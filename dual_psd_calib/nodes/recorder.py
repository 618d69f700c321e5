"""``recorder``: records one aimed joint set on request, when the arm is still and both spots are centred.

Every run is a new rosbag2 bag in ``output_dir``: the joint sets on
``/calibration/joint_sets`` and, with ``record_streams``, the raw
``/joint_states``, spot and command streams as they arrive, with the robot
model, the campaign and the software version in the bag's custom data. A
joint set is committed to disk (fsync'd) before ``record`` answers success
and before it is published, latched; the streams are committed every
``flush_period_s``. ``clear`` closes the bag and starts a new one.
"""

from __future__ import annotations

import json
import os
import sys
import time
from collections import deque
from pathlib import Path

import numpy as np
from geometry_msgs.msg import PointStamped
from rclpy.clock import Clock, ClockType
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory

from ..core.checks import plain_name
from ..core.joint_state import JointStateError, JointStateMap
from ..core.jointsets import reading_problem
from ..core.model import load_model
from ..core.recording import PlacementLabels, SampleClock, SpotMonitor, StillnessDetector
from ..core.refusals import Refusal
from ..errors import CalibError, InputError
from ..io.cdr import CdrError, point_stamped
from ..io.live_bag import STORAGES, LiveBag, experiment_metadata
from .common import (
    CAMPAIGN,
    ERROR,
    JOINT_SETS,
    JOINT_STATES,
    LATCHED,
    LATEST,
    OK,
    POSITION_COMMANDS,
    PSD1_SPOT,
    PSD2_SPOT,
    STREAM,
    STREAM_IN,
    TRAJECTORY_COMMANDS,
    WARN,
    CalibNode,
    Diagnostics,
    ParameterSpec,
    ParameterTable,
    RuntimeParameters,
    declare_table,
    on_clock_change,
    run,
)

DEFAULT_OUTPUT_DIR = "~/.ros/dual_psd_calib/bags"
# The raw streams recorded with record_streams: (topic, type, type name in the bag).
STREAMS = ((JOINT_STATES, JointState, "sensor_msgs/msg/JointState"),
           (PSD1_SPOT, PointStamped, "geometry_msgs/msg/PointStamped"),
           (PSD2_SPOT, PointStamped, "geometry_msgs/msg/PointStamped"),
           (POSITION_COMMANDS, Float64MultiArray, "std_msgs/msg/Float64MultiArray"),
           (TRAJECTORY_COMMANDS, JointTrajectory, "trajectory_msgs/msg/JointTrajectory"))
JOINT_STATE_TYPE = "sensor_msgs/msg/JointState"
CAMPAIGN_KEY = "dual_psd_calib.campaign"
RAW_SPOTS_KEPT = 200_000        # per PSD, between two looks (record / diagnostics at 1 Hz): 10 s at 20 kHz
CALIBRATION_CLEAR = "calibration/clear"


def _joint_names_default() -> list[str]:
    try:
        return list(load_model().joint_names)
    except CalibError:
        return [f"joint_{i}" for i in range(1, 7)]


PARAMETERS: ParameterTable = (
    ParameterSpec("output_dir", DEFAULT_OUTPUT_DIR, "directory for the bags, one new bag per run, never "
                  "overwritten (~ expanded; created if missing)"),
    ParameterSpec("storage", "sqlite3", "rosbag2 storage of the bags", choices=tuple(STORAGES)),
    ParameterSpec("record_streams", True, "also record the raw joint_states, spot and command streams (for "
                  "replay)"),
    ParameterSpec("flush_period_s", 0.5, "the raw streams are committed to disk this often: at most this much of "
                  "them is lost if the recorder is killed [s] (joint sets are committed at once)", lo=0.05, hi=1.0),
    ParameterSpec("queue_depth", 2000, "subscription queue of each stream: messages that may arrive while the "
                  "recorder is busy committing to disk (2000: 100 ms at 20 kHz)", lo=10, hi=1_000_000),
    ParameterSpec("bag_prefix", "calib", "bag directory names are <prefix>_<UTC time>[_n] (a plain name, no '/')"),
    ParameterSpec("model_file", "", "robot model YAML stored in the bag's custom data ('' = the packaged IRB120)"),
    ParameterSpec("cell_file", "", "cell / campaign design YAML stored in the bag's custom data ('' = none)"),
    ParameterSpec("placement_prefix", "placement", "placement labels are <prefix>_1, <prefix>_2, ... "
                  "(header.frame_id of each joint set)"),
    ParameterSpec("spot_tolerance_m", 5e-6, "each spot, averaged over the settle window, must be within this of "
                  "its PSD centre [m]", lo=1e-7, hi=1e-3),
    ParameterSpec("still_tolerance_rad", 2e-5, "the arm is still when no joint moves more than this within the "
                  "settle window [rad] (spread of the window's thirds' averages, so reading noise is not motion)",
                  lo=1e-7, hi=1e-2),
    ParameterSpec("settle_window_s", 0.3, "readings are averaged over this window, in which the arm must be still "
                  "[s]", lo=0.02, hi=5.0),
    ParameterSpec("spot_max_age_s", 0.2, "spots older than this are stale and refuse a record [s]", lo=0.005,
                  hi=10.0),
    ParameterSpec("joint_states_max_age_s", 0.2, "joint_states older than this are stale and refuse a record [s]",
                  lo=0.005, hi=10.0),
    ParameterSpec("still_velocity_tolerance_rad_s", 0.0, "if > 0 and joint_states carry velocities: the RMS "
                  "velocity of every joint over the settle window must be below this [rad/s] (0: velocities are "
                  "not checked)", lo=0.0, hi=10.0),
    ParameterSpec("position_command_topic", POSITION_COMMANDS, "position command topic recorded (abb_ros2: "
                  "forward_command_controller_position/commands)", read_only=True),
    ParameterSpec("trajectory_command_topic", TRAJECTORY_COMMANDS, "joint trajectory topic recorded",
                  read_only=True),
    ParameterSpec("joint_names", _joint_names_default(), "the six joint names of the arm, in the model's order "
                  "(the order of every joint set)"),
)

RUNTIME = ("spot_tolerance_m", "still_tolerance_rad", "settle_window_s", "spot_max_age_s",
           "joint_states_max_age_s", "still_velocity_tolerance_rad_s")
PARAMETERS_KEY = "dual_psd_calib.recorder_parameters"


class Recorder(CalibNode):
    NODE_NAME = "recorder"

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        p = declare_table(self, PARAMETERS)
        out, storage, self.record_streams = p["output_dir"], p["storage"], p["record_streams"]
        flush, depth = p["flush_period_s"], p["queue_depth"]
        self.bag_prefix = plain_name("parameter bag_prefix", p["bag_prefix"])
        model_file, cell_file, self.prefix = p["model_file"], p["cell_file"], p["placement_prefix"]
        tol, still_tol, window = p["spot_tolerance_m"], p["still_tolerance_rad"], p["settle_window_s"]
        spot_age, joint_age = p["spot_max_age_s"], p["joint_states_max_age_s"]
        vel_tol = p["still_velocity_tolerance_rad_s"]
        commands = {POSITION_COMMANDS: p["position_command_topic"],
                    TRAJECTORY_COMMANDS: p["trajectory_command_topic"]}
        names = [str(n) for n in p["joint_names"]]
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
        self.storage = storage
        # A robot model, checked as one (its limits screen each joint set), before its text goes into the bag.
        self.model = load_model(model_file or None)
        self.custom_data = experiment_metadata(
            model_file=model_file or None, cell_file=cell_file or None, joint_names=names,
            parameters={"settle_window_s": window, "still_tolerance_rad": still_tol, "spot_tolerance_m": tol,
                        "storage": storage, "record_streams": self.record_streams})

        self.labels = PlacementLabels(self.prefix)
        self.still = StillnessDetector(window, still_tol, max_age_s=joint_age, velocity_tol_rad_s=vel_tol,
                                       joint_names=self.joint_names)
        self.spots = SpotMonitor(tol, spot_age, window_s=window)
        # The acceptance criteria can be changed at run time (from the next record on); what makes
        # up the bag (directory, storage, streams, names, model) cannot.
        self.parameters = RuntimeParameters(self, RUNTIME, apply=self._apply_parameters)
        self._clock_changed()                        # _now_ns, and the streams' SampleClocks on that clock
        self.before_clock = 0                        # stream messages not recorded: sim time, no /clock yet
        on_clock_change(self, self._clock_changed)
        self.bag: LiveBag | None = None
        self.bags: list[Path] = []
        self.recorded: list[str] = []                # placement label of each joint set recorded
        self.name_problem = ""                       # why the last joint_states could not be used
        self.bag_error = ""
        self._joints = JointStateMap(self.joint_names)

        self.pub = self.create_publisher(JointState, JOINT_SETS, LATCHED)
        self.joint_sets_topic = self.pub.topic_name
        # Raw subscriptions: the bytes go into the bag as they came; the monitors decode what they need.
        # Spots arrive at up to tens of kHz but are looked at only by record and diagnostics: keep the
        # raw ones, decode just the last window when asked (_sync_spots).
        self._raw_spots = (deque(maxlen=RAW_SPOTS_KEPT), deque(maxlen=RAW_SPOTS_KEPT))
        self._spot_horizon_ns = int((max(window, spot_age) + 0.1) * 1e9)
        handlers = {JOINT_STATES: self._on_joint_states_raw, PSD1_SPOT: self._raw_spots[0].append,
                    PSD2_SPOT: self._raw_spots[1].append}
        self._stream_topics: dict[str, str] = {}
        self._pending: dict[str, list[tuple[int, bytes]]] = {}
        for topic, cls, typename in STREAMS:
            if topic not in handlers and not self.record_streams:
                continue
            topic = commands.get(topic, topic)
            resolved = self.resolve_topic_name(topic)
            self._stream_topics[resolved] = typename
            self.create_subscription(cls, topic, self._raw_handler(resolved, handlers.get(topic)),
                                     QoSProfile(depth=depth, history=STREAM_IN.history,
                                                reliability=STREAM_IN.reliability,
                                                durability=STREAM_IN.durability), raw=True)
        self._open_bag()
        self.create_subscription(String, CAMPAIGN, self._on_campaign, LATEST)
        # On the steady clock: what may be lost to a kill is wall time, whatever time the bag is in.
        self.create_timer(flush, self._commit_streams, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.create_service(Trigger, "~/record", self._record)
        self.create_service(Trigger, "~/clear", self._clear)
        self.create_service(Trigger, "~/next_placement", self._next_placement)
        self._calib_clear = self.create_client(Trigger, CALIBRATION_CLEAR)
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add("recording", self._diagnose)
        self.get_logger().info(
            f"recording {', '.join(self.joint_names)} into {self.output_dir}; placement {self.labels.current}; "
            f"settle window {window:.2f} s, still < {still_tol * 1e6:.1f} urad, spots < {tol * 1e6:.1f} um")

    # ---------------------------------------------------------- parameters

    def _apply_parameters(self, changes: dict) -> None:
        v = self.parameters.current(changes)
        self.spots.tol_m = v["spot_tolerance_m"]
        self.spots.max_age_s = v["spot_max_age_s"]
        self.spots.window_s = self.still.window_s = v["settle_window_s"]
        self.still.tol_rad = v["still_tolerance_rad"]
        self.still.max_age_s = v["joint_states_max_age_s"]
        self.still.velocity_tol = v["still_velocity_tolerance_rad_s"]
        self._spot_horizon_ns = int((max(self.spots.window_s, self.spots.max_age_s) + 0.1) * 1e9)
        # The bag says with which criteria its joint sets were recorded (from now on: these).
        params = json.loads(self.custom_data.get(PARAMETERS_KEY, "{}"))
        params.update({k: changes[k] for k in ("settle_window_s", "still_tolerance_rad", "spot_tolerance_m")
                       if k in changes})
        self.custom_data[PARAMETERS_KEY] = json.dumps(params, sort_keys=True, default=str)
        if self.bag is not None:
            self.bag.set_custom_data(PARAMETERS_KEY, self.custom_data[PARAMETERS_KEY])

    # ------------------------------------------------------------ streams

    def _now(self) -> float:
        return self._now_ns() * 1e-9

    def _make_now_ns(self):
        """The node clock in ns. Without sim time that is the system clock: read it directly, 30x
        cheaper than Clock.now() (a cost paid for every message of every stream)."""
        if self.get_parameter("use_sim_time").value:
            clock = self.get_clock()
            return lambda: clock.now().nanoseconds
        return time.time_ns

    def _clock_changed(self) -> None:
        """At start, and after use_sim_time is set at run time (rclpy has switched the node's clock): read
        the clock now in force, and see again which streams are stamped on it."""
        self._now_ns = self._make_now_ns()
        self._sample_clocks = (SampleClock(), SampleClock(), SampleClock())   # joint_states, PSD1, PSD2

    def _waiting_for_clock(self) -> bool:
        """Sim time, and no /clock yet: the node's clock reads 0, no time to put a message at."""
        return self._now_ns() == 0

    def _raw_handler(self, topic: str, handler):
        record = self.record_streams
        pending = self._pending.setdefault(topic, [])

        def on_raw(data: bytes) -> None:
            t_ns = self._now_ns()
            if not t_ns:
                # Sim time before the first /clock: a bag time of 0 would put the message decades
                # before the others, and no age can be taken from it.
                self.before_clock += 1
                return
            if record:
                pending.append((t_ns, data))          # into the bag at the next commit (or record)
            if handler is not None:
                handler((t_ns, data))
        return on_raw

    # ---------------------------------------------------------------- the bag

    def _open_bag(self) -> bool:
        try:
            bag = LiveBag(self.output_dir, storage=self.storage, custom_data=self.custom_data,
                          prefix=self.bag_prefix)
            bag.add_topic(self.joint_sets_topic, JOINT_STATE_TYPE, latched=True, depth=LATCHED.depth)
            if self.record_streams:
                for topic, typename in self._stream_topics.items():
                    bag.add_topic(topic, typename, depth=STREAM.depth)
            bag.commit()
        except CalibError as exc:
            self._bag_failed(exc)
            return False
        self.bag = bag
        self.bags.append(bag.path)
        self.bag_error = ""
        self.get_logger().info(f"recording into bag {bag.path} ({self.storage})")
        return True

    def _on_campaign(self, msg: String) -> None:
        """The aimer's campaign (design, settings): into this bag's custom data and every next one's."""
        self.custom_data[CAMPAIGN_KEY] = msg.data
        if self.bag is not None:
            self.bag.set_custom_data(CAMPAIGN_KEY, msg.data)

    def _bag_failed(self, exc: Exception) -> None:
        self.bag_error = str(exc)
        self.get_logger().error(f"bag: {exc}", throttle_duration_sec=5.0)
        if self.bag is not None and self.bag.broken:
            # Cut back to its last commit (MCAP): the next record starts a new bag.
            self.bag.abort()
            self.bag = None

    def _write_pending(self) -> None:
        """The streams received since the last commit, into the bag (raises BagError)."""
        for topic, rows in self._pending.items():
            if rows:
                batch = rows[:]
                rows.clear()
                if self.bag is not None:
                    self.bag.write_many(topic, batch)

    def _commit_streams(self) -> None:
        try:
            self._write_pending()
            if self.bag is not None:
                self.bag.commit()
        except CalibError as exc:
            self._bag_failed(exc)

    def _close_bag(self) -> Path | None:
        try:
            self._write_pending()
        except CalibError as exc:
            self._bag_failed(exc)
        bag, self.bag = self.bag, None
        if bag is None:
            return None
        try:
            bag.close()
        except CalibError as exc:
            self._bag_failed(exc)
        return bag.path

    # ------------------------------------------------------------ monitors

    def _on_joint_states_raw(self, item: tuple[int, bytes]) -> None:
        t_ns, data = item
        self._on_joint_states(deserialize_message(data, JointState), t_ns)

    def _sync_spots(self) -> None:
        """Decode the raw spots that arrived since the last call, within the monitor's horizon."""
        oldest = self._now_ns() - self._spot_horizon_ns
        for psd, raw in ((1, self._raw_spots[0]), (2, self._raw_spots[1])):
            while raw:
                t_ns, data = raw.popleft()
                if t_ns < oldest:
                    continue
                try:
                    stamp_ns, x, y = point_stamped(data)
                except CdrError:
                    self.get_logger().warning(f"PSD{psd} spot: undecodable message dropped",
                                              throttle_duration_sec=5.0)
                    continue
                self.spots.add_one(psd, self._sample_clocks[psd](stamp_ns, t_ns), (x, y))

    def _on_joint_states(self, msg: JointState, t_ns: int) -> None:
        try:
            q = self._joints.positions(msg.name, msg.position)
        except JointStateError as exc:
            problem = f"joint_states: {exc}"
            if problem != self.name_problem:
                self.get_logger().warning(problem, throttle_duration_sec=5.0)
            self.name_problem = problem
            return
        self.name_problem = ""
        v = self._joints.velocities(msg.name, msg.velocity)
        stamp_ns = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        self.still.add(self._sample_clocks[0](stamp_ns, t_ns), q, v)

    # ----------------------------------------------------------- services

    def _in_placement(self, label: str) -> int:
        return self.recorded.count(label)

    def _record(self, request, response):
        if self._waiting_for_clock():
            response.success = False
            response.message = Refusal.NO_CLOCK.message("not recorded: use_sim_time is true and no /clock has come yet")
            self.get_logger().info(response.message)
            return response
        now = self._now()
        stamp = self.get_clock().now()
        reasons, codes = [], []
        still = self.still.still(now)
        if not still:
            # A message with other joints (a second publisher, e.g. a gripper) does no harm while
            # ours keep coming; when they don't, it is probably why.
            reasons.append(f"{self.name_problem}; {still.reason}" if self.name_problem else still.reason)
            codes.append(still.code)
        self._sync_spots()
        centred = self.spots.centred(now)
        if not centred:
            reasons.append(centred.reason)
            codes.append(centred.code)
        if reasons:
            # The code of the first reason: the arm before the spots (a moving arm explains both).
            response.success = False
            response.message = (codes[0] or Refusal.NO_DATA).message("not recorded: " + "; ".join(reasons))
            self.get_logger().info(response.message)
            return response
        with np.errstate(over="ignore", invalid="ignore"):
            q = self.still.mean(now)
        # The rule bag reading applies: a set that it would skip is never acknowledged.
        problem = reading_problem(q, self.joint_names, self.model.lower_rad, self.model.upper_rad)
        if problem:
            response.success = False
            response.message = Refusal.BAD_READING.message(f"not recorded: {problem} (averaged over the settle window)")
            self.get_logger().warning(response.message)
            return response
        s1, s2 = self.spots.mean(now)
        label = self.labels.current
        msg = JointState()
        msg.header.stamp = stamp.to_msg()
        msg.header.frame_id = label
        msg.name = list(self.joint_names)
        msg.position = [float(v) for v in q]
        # Durable first: success means the joint set is on disk.
        try:
            if self.bag is None and not self._open_bag():
                raise CalibError(self.bag_error)
            self._write_pending()
            self.bag.write(self.joint_sets_topic, stamp.nanoseconds, serialize_message(msg))
            self.bag.commit()
        except CalibError as exc:
            self._bag_failed(exc)
            response.success = False
            response.message = Refusal.BAG.message(f"not recorded: {exc}")
            self.get_logger().error(response.message)
            return response
        self.bag_error = ""
        self.recorded.append(label)
        self.pub.publish(msg)
        r1, r2 = (float(np.hypot(*s)) * 1e6 for s in (s1, s2))
        response.success = True
        response.message = (f"joint set {len(self.recorded)} ({label}, {self._in_placement(label)} in this placement) "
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
        n = len(self.recorded)
        self.recorded.clear()
        kept = self._close_bag()
        self._open_bag()             # a new run: a new bag
        # A new publisher: late subscribers must not get the forgotten sets from the latched history.
        self.destroy_publisher(self.pub)
        self.pub = self.create_publisher(JointState, JOINT_SETS, LATCHED)
        told = ""
        if self._calib_clear.service_is_ready():
            self._calib_clear.call_async(Trigger.Request())
            told = f"; asked {self._calib_clear.srv_name} to forget them too"
        response.success = True
        response.message = (f"cleared {n} joint set{'s' if n != 1 else ''}"
                            + (f" (bag kept: {kept})" if kept else "") + told)
        self.get_logger().info(response.message)
        return response

    # -------------------------------------------------------- diagnostics

    def _diagnose(self):
        self._sync_spots()
        now = self._now()
        still = self.still.still(now)
        centred = self.spots.centred(now)
        r1, r2 = self.spots.offsets(now)
        values = {
            "sets recorded": len(self.recorded),
            "current placement": self.labels.current,
            "sets in placement": self._in_placement(self.labels.current),
            "still": "yes" if still else f"no: {still.reason}",
            "centred": "yes" if centred else f"no: {centred.reason}",
            "spot offsets [um]": f"{r1 * 1e6:.1f}/{r2 * 1e6:.1f}",
            # How far behind its streams the recorder is (arrival - stamp of the newest sample): a stall shows.
            "stream lag [s] (joint_states/psd1/psd2)": "/".join(
                "-" if c.lag_s is None else f"{c.lag_s:.3f}" for c in self._sample_clocks),
            "bag": str(self.bag.path) if self.bag is not None else "(none open)",
            "storage": self.storage,
        }
        if self.bag is not None:
            values["messages in bag"] = sum(self.bag.counts.values())
        if self.before_clock:
            values["messages before /clock (not recorded)"] = self.before_clock
        if self.bag_error:
            return ERROR, self.bag_error, values
        if self._waiting_for_clock():
            return WARN, "use_sim_time is true and no /clock has come yet: nothing is recorded", values
        if not still and self.name_problem:
            return WARN, f"{self.name_problem}; {still.reason}", values
        # Data missing or late is a warning; an arm moving or a spot off centre is the normal not-yet.
        if still.code in (Refusal.STALE, Refusal.NO_DATA):
            return WARN, still.reason, values
        if centred.code in (Refusal.STALE, Refusal.NO_DATA):
            return WARN, centred.reason, values
        text = f"{len(self.recorded)} joint sets; {self.labels.current}; " + \
            ("ready to record" if still and centred else "not ready: " + "; ".join(
                r for r in (still.reason, centred.reason) if r))
        return OK, text, values

    def shutdown(self) -> None:
        path = self._close_bag()
        if path is not None:
            self.get_logger().info(f"bag closed: {path} ({len(self.recorded)} joint sets)")


def main(args: list[str] | None = None) -> int:
    return run(Recorder, args, events=True)


if __name__ == "__main__":
    sys.exit(main())
