"""``aimer``: the visual servo that aims the beam at both PSD centres, and walks the pose design.

A thin shell around :mod:`dual_psd_calib.core.aiming`: it turns "move to q"
into a velocity- and acceleration-limited stream of position set points (or
a timed joint trajectory, :mod:`dual_psd_calib.core.motion`) and waits until
the arm is still there, and "measure" into an average of fresh spot pairs.
It never knows the device pose. One node on one single-threaded executor:
aims and campaigns run on a worker thread that their service callbacks
await, so the streams, ``cancel``, ``check_campaign`` and the diagnostics
are served while the arm moves. Refusals start with a stable code in brackets
(:class:`~dual_psd_calib.core.refusals.Refusal`; the README's table).

Time (:class:`~dual_psd_calib.core.timebase.Timebase`): ages, timeouts, settle
times and the 250 Hz command stream are on the steady clock, or with
``use_sim_time:=true`` on sim time (nothing is commanded before the first
``/clock``; while sim time stands still nothing ages and no timeout runs out,
and ``cancel`` or shutdown end the wait). Diagnostics are published on the
steady clock either way.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque

import numpy as np
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PointStamped
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup, ReentrantCallbackGroup
from rclpy.clock import Clock, ClockType
from rclpy.task import Future
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ..core.acquire import AcquireConfig
from ..core.aiming import AimConfig, Aimer, CampaignCancelled, RecordRefused
from ..core.design import AIMER_DESIGN, PoseDesign, check_design, optimise_design
from ..core.joint_state import JointStateError, JointStateMap
from ..core.model import load_model
from ..core.motion import CommandStreamer, JointMove, MotionLimits
from ..core.predict import MovePredictor
from ..core.refusals import TRANSIENT, Refusal, code_of
from ..core.settling import ArrivalDetector, SpotPairer, SpotSettler
from ..core.timebase import Timebase, WaitEnded
from ..errors import AimingError, CalibError, InputError, one_line
from . import common
from .common import ERROR, OK, WARN, CalibNode, ParameterSpec, ParameterTable, declare_table, run

# Spots NaN over this long by their stamps (not just a blanked sample or two) mean the beam is off a sensor.
NAN_CONFIRM_S = 0.3

# The defaults of the core's configurations, so the node's cannot drift from them.
_AIM = AimConfig()
_ACQUIRE = AcquireConfig()

PARAMETERS: ParameterTable = (
    ParameterSpec("model_file", "", "robot model YAML ('' = the packaged IRB120)", read_only=True),
    ParameterSpec("command_interface", "position", "command topic to drive", choices=("position", "trajectory"),
                  read_only=True),
    ParameterSpec("position_command_topic", common.POSITION_COMMANDS, "std_msgs/Float64MultiArray set points, "
                  "command_interface position (abb_ros2: forward_command_controller_position/commands)",
                  read_only=True),
    ParameterSpec("trajectory_command_topic", common.TRAJECTORY_COMMANDS, "trajectory_msgs/JointTrajectory, "
                  "command_interface trajectory", read_only=True),
    ParameterSpec("gain", _AIM.gain, "servo gain lambda", lo=0.05, hi=1.5),
    ParameterSpec("damping_m_per_rad", _AIM.damping_m_per_rad, "damped least squares mu [m/rad]", lo=0.0, hi=1.0),
    ParameterSpec("tolerance_m", _AIM.tolerance_m, "aimed when every spot coordinate is within this [m]", lo=1e-7,
                  hi=1e-3),
    ParameterSpec("max_iterations", _AIM.max_iterations, "servo budget of one aim", lo=1, hi=100),
    ParameterSpec("max_step_rad", _AIM.max_step_rad, "cap of one servo step per joint [rad]", lo=1e-5, hi=0.2),
    ParameterSpec("probe_step_rad", _AIM.probe_step_rad, "probing move of each joint to measure the image "
                  "Jacobian [rad]", lo=1e-6, hi=0.01),
    ParameterSpec("move_step_rad", _AIM.move_step_rad, "largest joint step of a move along/about the beam [rad]",
                  lo=0.001, hi=0.5),
    ParameterSpec("drift_limit_m", _AIM.drift_limit_m, "moves shorten their steps when the spots drift further "
                  "[m]", lo=1e-5, hi=4e-3),
    ParameterSpec("limit_margin_rad", _AIM.limit_margin_rad, "keep this far from every joint limit [rad]", lo=0.0,
                  hi=0.5),
    ParameterSpec("design_s_m", list(AIMER_DESIGN.s_m), "campaign: slides along the beam from the first aimed "
                  "pose [m]"),
    ParameterSpec("design_phi_rad", list(AIMER_DESIGN.phi_rad), "campaign: rolls about the beam from the first "
                  "aimed pose [rad]"),
    ParameterSpec("design_optimise", False, "campaign: choose the (s, phi) extents from the first aimed pose that "
                  "minimise the predicted std (reachable within the limits; as many levels as design_s_m / "
                  "design_phi_rad have)"),
    ParameterSpec("design_criterion", "A", "design_optimise: A (sum of variances) or D (determinant)",
                  choices=("A", "D")),
    ParameterSpec("spot_samples", 10, "spot pairs averaged per measurement", lo=1, hi=1000),
    ParameterSpec("stable_tolerance_m", 4e-6, "two consecutive spot averages agree within this: settled [m]",
                  lo=1e-8, hi=1e-3),
    ParameterSpec("arrive_tolerance_rad", 1e-4, "the arm has arrived when every reading is this close [rad]",
                  lo=1e-6, hi=0.05),
    ParameterSpec("still_velocity_rad_s", 2e-3, "and every joint velocity below this [rad/s]", lo=1e-6, hi=1.0),
    ParameterSpec("move_timeout_s", 10.0, "give up when the arm does not arrive [s]", lo=0.1, hi=120.0),
    ParameterSpec("spot_timeout_s", 2.0, "give up without fresh spots [s]", lo=0.05, hi=60.0),
    ParameterSpec("record_service", "recorder/record", "service that records a joint set (std_srvs/Trigger)",
                  read_only=True),
    ParameterSpec("record_settle_s", 0.4, "wait this long still before asking to record [s]", lo=0.0, hi=10.0),
    ParameterSpec("velocity_scale", 0.1, "fraction of the model's rated joint speeds the moves use", lo=0.001,
                  hi=1.0),
    ParameterSpec("acceleration_scale", 0.5, "fraction of the model's joint acceleration limits the moves use",
                  lo=0.001, hi=1.0),
    ParameterSpec("command_rate_hz", 250.0, "position set points per second while moving (EGM's rate); "
                  "trajectory points are 10 times sparser", lo=10.0, hi=1000.0, read_only=True),
    ParameterSpec("min_poses_per_placement", 5, "a campaign fails when it records fewer poses than this", lo=1,
                  hi=1000),
    ParameterSpec("predict_moves", True, "campaign: go to each design point in one move predicted from the poses "
                  "recorded so far (an offsets fit, kept across run_campaign calls, each a new placement) and reuse "
                  "the last placement's device sensitivity when the beam is near its line, else probe it by 4 moves "
                  "(aim, acquire and campaign); false: walk every move in drift-measuring steps and probe every "
                  "joint, 13 moves (the step-wise walk)"),
    ParameterSpec("auto_acquire", True, "run_campaign acquires first when the spots are not valid at its start, "
                  "and also when its first aim finds one missing"),
    ParameterSpec("acquire_radius_m", _ACQUIRE.radius_m, "acquire: the beam is within this of PSD1 at the start "
                  "[m]", lo=0.001, hi=0.2),
    ParameterSpec("acquire_angle_rad", float(_ACQUIRE.angle_rad), "acquire: and its direction within this of the "
                  "line [rad]", lo=1e-3, hi=0.35),
    ParameterSpec("acquire_standoff_m", _ACQUIRE.standoff_m, "acquire: roughly how far PSD1 is ahead of the laser "
                  "[m]", lo=0.05, hi=2.0),
)

class AimerNode(CalibNode):
    NODE_NAME = "aimer"

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        self.p = p = declare_table(self, PARAMETERS)
        self.model = load_model(p["model_file"] or None)
        self.fine_below_m = 10 * p["tolerance_m"]
        self.cfg, self.design, self.limits, self.acquire_cfg = self._configure(p)
        # Every parameter that is not read-only can be changed at run time: checked as a whole, used
        # from the next aim or campaign on.
        self.parameters = common.RuntimeParameters(
            self, [n for n, spec in common.declared(self).items() if not spec.read_only],
            apply=self._apply_parameters, validate=self._validate_parameters)

        # Ages, timeouts and the command stream's pace: the steady clock, or sim time (use_sim_time).
        self.time = common.node_timebase(self)
        common.on_clock_change(self, self._clock_changed)
        self._cond = threading.Condition()
        self._q: np.ndarray | None = None
        self._qd = np.zeros(6)
        self._joint_t = 0.0
        self._joint_stamp = 0
        self._arrived_stamp = 0
        self._pairer = SpotPairer()                        # PSD1/PSD2 halves matched by stamp
        # (arrival number, arrival time, pair, stamp [ns]): measure takes what came since by number, as
        # many pairs can arrive at one sim time.
        self._spots: deque[tuple[int, float, np.ndarray, int]] = deque(maxlen=1000)
        self._n_spots = 0
        self._rate_mark = (time.monotonic(), 0)            # (steady time, spot pairs): the diagnostics' rate
        self._joints = JointStateMap(self.model.joint_names)
        self.n_bad_joint_states = 0
        self.state = "idle"
        self.last = "no aim yet"
        self.last_level = OK
        self.aimer: Aimer | None = None
        self._cancel = threading.Event()
        self._last_command: np.ndarray | None = None
        self.n_commands = 0
        self.max_command_step_rad = 0.0                    # largest step between consecutive position set points
        self._runs: list[dict] = []                        # campaign reports, for the bag's custom data
        # (recorded, skipped, design points) of the running or last campaign, for the diagnostics.
        self._poses = (0, 0, 0)
        # What the recorded poses say of the arm, across run_campaign calls (each one a placement).
        self._predictor = MovePredictor(self.model)
        self._last_sensitivity = None                      # the last placement's probed device sensitivity
        self._design_used = (self.design, False)

        # The streams (joint states at the robot's rate, spots at the PSD driver's: 250 + 2 x 500 messages/s
        # with sim_robot's and psd_driver's defaults) in their own group: never held by a running aim.
        streams = MutuallyExclusiveCallbackGroup()
        self.create_subscription(JointState, common.JOINT_STATES, self._on_joints, common.STREAM_IN,
                                 callback_group=streams)
        self.create_subscription(PointStamped, common.PSD1_SPOT, lambda m: self._on_spot(0, m), common.STREAM_IN,
                                 callback_group=streams)
        self.create_subscription(PointStamped, common.PSD2_SPOT, lambda m: self._on_spot(1, m), common.STREAM_IN,
                                 callback_group=streams)
        if p["command_interface"] == "position":
            self._cmd = self.create_publisher(Float64MultiArray, p["position_command_topic"], 10)
        else:
            self._cmd = self.create_publisher(JointTrajectory, p["trajectory_command_topic"], 10)
        self._progress = self.create_publisher(String, "~/progress", 10)
        # Aims and campaigns block for seconds to minutes: they run on a worker thread, and their service
        # callbacks are coroutines awaiting it, in a reentrant group (rclpy holds a callback's group for as
        # long as its coroutine runs: in the node's default group they would hold up everything else). The
        # one single-threaded executor meanwhile serves the streams, the recorder's answers, cancel,
        # check_campaign, parameters and diagnostics. (rclpy's multi-threaded executor was measured falling
        # behind the streams: 15 of 500 spot pairs in 2 s.)
        work, quick = ReentrantCallbackGroup(), MutuallyExclusiveCallbackGroup()
        self._record = self.create_client(Trigger, p["record_service"], callback_group=quick)
        self._busy = threading.Lock()                      # one aim or campaign at a time
        self._worker: threading.Thread | None = None
        # A finished worker wakes the executor, which then resumes the awaiting service callback.
        self._wake = self.create_guard_condition(lambda: None, callback_group=quick)
        self.create_service(Trigger, "~/aim", self._srv_aim, callback_group=work)
        self.create_service(Trigger, "~/run_campaign", self._srv_campaign, callback_group=work)
        self.create_service(Trigger, "~/acquire", self._srv_acquire, callback_group=work)
        self.create_service(Trigger, "~/cancel", self._srv_cancel, callback_group=quick)
        self.create_service(Trigger, "~/check_campaign", self._srv_check, callback_group=quick)
        # On the steady clock: the diagnostics say what the aimer waits for also while sim time stands.
        self.diag = common.Diagnostics(self, clock=Clock(clock_type=ClockType.STEADY_TIME))
        self.diag.add("servo", self._check)
        # What this campaign is, for the record (the recorder puts it in the bag's custom data).
        self._campaign = self.create_publisher(String, common.CAMPAIGN, common.LATEST)
        self._publish_campaign()
        base = self.get_fully_qualified_name()
        self.get_logger().info(f"{self.model.name}: {p['command_interface']} commands at "
                               f"{p['velocity_scale']:g} of the rated speeds; services {base}/aim, "
                               f"{base}/run_campaign, {base}/acquire, {base}/cancel, {base}/check_campaign")

    # -- parameters -------------------------------------------------------------------------

    def _configure(self, p: dict):
        """The core objects of a parameter set; InputError (one line) when they do not make sense."""
        try:
            cfg = AimConfig(gain=p["gain"], damping_m_per_rad=p["damping_m_per_rad"],
                            tolerance_m=p["tolerance_m"], max_iterations=p["max_iterations"],
                            max_step_rad=p["max_step_rad"], probe_step_rad=p["probe_step_rad"],
                            move_step_rad=p["move_step_rad"], drift_limit_m=p["drift_limit_m"],
                            limit_margin_rad=p["limit_margin_rad"])
            design = PoseDesign(s_m=tuple(p["design_s_m"]), phi_rad=tuple(p["design_phi_rad"]))
            limits = MotionLimits.from_model(self.model, p["velocity_scale"], p["acceleration_scale"])
            acquire = AcquireConfig(radius_m=p["acquire_radius_m"], angle_rad=p["acquire_angle_rad"],
                                    standoff_m=p["acquire_standoff_m"])
        except CalibError as exc:
            raise InputError(f"aimer parameters: {exc}") from None
        return cfg, design, limits, acquire

    def _validate_parameters(self, changes: dict) -> str:
        self._configure({**self.p, **changes})          # raises InputError with the reason
        return ""

    def _apply_parameters(self, changes: dict) -> None:
        new = {**self.p, **changes}
        self.cfg, self.design, self.limits, self.acquire_cfg = self._configure(new)
        self.p = new
        self.fine_below_m = 10 * new["tolerance_m"]
        if not self._busy.locked():
            self._design_used = (self.design, False)
            self._publish_campaign()

    # -- time -----------------------------------------------------------------------------

    def _clock_changed(self) -> None:
        """use_sim_time set at run time: rclpy switched the node's clock; from the next wait on, this one.
        (Arrival times taken on the other clock look stale until new messages come.)"""
        self.time = common.node_timebase(self)

    def _stop_reason(self) -> str:
        """Why a wait must end now ('' = it goes on): the node shuts down, or a cancel came while sim
        time stands still (a running clock lets the move end, as a cancel always waits for it to)."""
        if not self._cancel.is_set():
            return ""
        if not self.context.ok():
            return "the node is shutting down"
        if self.time.standing():
            return f"cancelled while sim time stood still at {self.time.now_s():.3f} s"
        return ""

    def _halt_if_stopped(self) -> None:
        if why := self._stop_reason():
            raise CampaignCancelled(why)

    def _sleep_until(self, tb: Timebase, t_s: float) -> None:
        try:
            tb.sleep_until(t_s, self._stop_reason)
        except WaitEnded as exc:
            raise CampaignCancelled(str(exc)) from None

    # -- inputs ---------------------------------------------------------------------------

    def _on_joints(self, msg: JointState) -> None:
        try:
            q = self._joints.positions(msg.name, msg.position)
            qd = self._joints.velocities(msg.name, msg.velocity)
        except JointStateError as exc:
            self.n_bad_joint_states += 1
            self.get_logger().warning(f"{exc}; dropped", throttle_duration_sec=5.0)
            return
        qd = np.zeros(6) if qd is None else qd
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self._cond:
            self._q, self._qd, self._joint_t, self._joint_stamp = q, qd, self.time.now_s(), stamp

    def _on_spot(self, k: int, msg: PointStamped) -> None:
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self._cond:
            pair = self._pairer.add(k, stamp, msg.point.x, msg.point.y)
            if pair is None:
                return
            # No notify: the waiting side polls (a wake-up per sample would starve the executor).
            self._n_spots += 1
            self._spots.append((self._n_spots, self.time.now_s(), pair, stamp))

    # -- what the core aimer drives -------------------------------------------------------

    def _reading(self) -> np.ndarray | None:
        with self._cond:
            return None if self._q is None else self._q.copy()

    def _publish_position(self, q: np.ndarray) -> None:
        if self._last_command is not None:
            self.max_command_step_rad = max(self.max_command_step_rad,
                                            float(np.max(np.abs(q - self._last_command))))
        self._last_command = q.copy()
        self.n_commands += 1
        self._cmd.publish(Float64MultiArray(data=[float(v) for v in q]))

    def _start_of_move(self) -> np.ndarray:
        """Where a move starts: the last set point if the arm is there, else where the arm is."""
        cur = self._reading()
        if cur is None:
            raise AimingError("no joint_states from the robot: not moving it blindly")
        last = self._last_command
        if last is not None and np.max(np.abs(last - cur)) <= 4 * self.p["arrive_tolerance_rad"]:
            return last
        self._last_command = None          # a new stream from where the arm is (someone else moved it)
        return cur

    def _command(self, q: np.ndarray) -> None:
        """Drive to q under the speed and acceleration limits; returns once the last set point is out."""
        move = JointMove.plan(self._start_of_move(), q, self.limits)
        period = 1.0 / self.p["command_rate_hz"]
        if self.p["command_interface"] == "trajectory":
            times, points = move.timed_points(10 * period)
            self._cmd.publish(JointTrajectory(joint_names=list(self.model.joint_names), points=[
                JointTrajectoryPoint(positions=[float(v) for v in pt],
                                     time_from_start=Duration(sec=int(t), nanosec=int(round((t % 1) * 1e9))))
                for t, pt in zip(times, points)]))
            self._last_command = np.asarray(q, dtype=float).copy()
            tb = self.time
            self._sleep_until(tb, tb.now_s() + move.duration_s)
            return
        # One set point per period of the aimer's clock: the steady clock, or sim time, which is what a
        # simulator's controllers follow (a faster or slower simulation gets them as fast, or as slow).
        streamer = CommandStreamer(move, self.limits, period)
        tb = self.time
        tick = tb.now_s()
        while not streamer.done:
            self._publish_position(streamer.next(self._reading()))
            tick += period
            self._sleep_until(tb, tick)
            if tb.now_s() - tick > 5 * period:          # fell behind (a stalled process, a clock jump): re-phase
                tick = tb.now_s()

    def move(self, q: np.ndarray) -> None:
        """Command q and return once the arm is still there."""
        q = np.asarray(q, dtype=float)
        self._command(q)
        arrival = ArrivalDetector(q, self.p["arrive_tolerance_rad"], self.p["still_velocity_rad_s"])
        tb = self.time
        deadline = tb.now_s() + self.p["move_timeout_s"]
        period = 1.0 / self.p["command_rate_hz"]
        next_hold = tb.now_s() + period
        with self._cond:
            while True:
                if self.p["command_interface"] == "position" and tb.now_s() >= next_hold:
                    # Keep streaming the goal, as EGM wants a set point every period.
                    self._cond.release()
                    try:
                        self._publish_position(q)
                    finally:
                        self._cond.acquire()
                    next_hold += period
                if arrival.judge(self._joint_stamp, self._q, self._qd):
                    self._arrived_stamp = self._joint_stamp
                    break
                now = tb.now_s()
                left = deadline - now
                self._halt_if_stopped()
                if left <= 0:
                    raise AimingError(f"the robot did not reach the commanded pose within {self.p['move_timeout_s']} s;"
                                      " is the driver running, and on the same command interface?")
                self._cond.wait(tb.wall_timeout(min(left, 0.004, next_hold - now)))

    def measure(self) -> np.ndarray:
        """The spots where the arm now is (core.settling.SpotSettler over fresh pairs).

        Only pairs stamped after the arm was seen still count, so a sample the PSD computed from an
        older joint state (transport latency under load) cannot slip in. A serial device's samples are
        stamped at reception, so a few of the arm before it stopped can lead: the settler's agreeing
        blocks, and its lost verdict on the newest blocks only, keep them out.
        """
        settler = SpotSettler(self.p["spot_samples"], self.p["stable_tolerance_m"], self.fine_below_m,
                              NAN_CONFIRM_S)
        tb = self.time
        deadline = tb.now_s() + self.p["spot_timeout_s"]
        seen = 0                                        # arrival number of the last pair taken
        while True:
            with self._cond:
                new = []
                for n, _t, pair, st in reversed(self._spots):   # newest first: only what came since
                    if n <= seen:
                        break
                    if st > self._arrived_stamp:
                        new.append((n, pair, st))
                new.reverse()
            if new:
                seen = new[-1][0]
                settler.add((pair for _n, pair, _st in new), (st for _n, _pair, st in new))
            now = tb.now_s()
            out = settler.result()
            if out is not None:
                return out
            self._halt_if_stopped()
            if now > deadline:
                pairs, blocks = settler.seen
                raise AimingError(f"no settled spots from the PSD driver within {self.p['spot_timeout_s']} s "
                                  f"({pairs} spot pairs of the arm at rest, {blocks} blocks)")
            time.sleep(tb.wall_timeout(0.004))

    def _record_now(self, point: tuple[float, float]) -> None:
        """Ask the recorder to record; retry when it only saw the arm settling or its data lagging.

        The settle waits are on the aimer's clock (sim time with use_sim_time); the recorder's answer
        is a round trip over the network, waited for on the wall clock."""
        tb = self.time
        self._sleep_until(tb, tb.now_s() + self.p["record_settle_s"])
        if not self._record.wait_for_service(timeout_sec=2.0):
            raise AimingError(f"recorder service {self._record.srv_name} is not available")
        for attempt in range(3):
            done = threading.Event()
            fut = self._record.call_async(Trigger.Request())
            fut.add_done_callback(lambda _f: done.set())
            if not done.wait(10.0):
                raise AimingError("the recorder did not answer within 10 s")
            res = fut.result()
            if res.success:
                return
            if code_of(res.message) not in TRANSIENT or attempt == 2:
                break
            self._sleep_until(tb, tb.now_s() + self.p["record_settle_s"])
        raise RecordRefused(f"the recorder refused at s = {point[0]:+.3f} m, phi = {np.degrees(point[1]):+.0f} deg: "
                            f"{res.message}", code=code_of(res.message))

    # -- services ---------------------------------------------------------------------------

    def _core(self) -> Aimer:
        # Right after start-up the topics may still be connecting: wait a little for data. Connecting
        # takes wall time, so the wait is on the wall clock (and ends even if sim time stands still);
        # the ages of the data are on the aimer's clock (sim time: nothing ages while it stands).
        tb = self.time
        deadline = time.monotonic() + self.p["spot_timeout_s"]
        with self._cond:
            while True:
                now = tb.now_s()
                q = None if self._q is None else self._q.copy()
                fresh = bool(self._spots) and now - self._spots[-1][1] < 0.5
                # The reading must be of now (its stamp, not only its arrival): a backlog would start
                # the search or the servo from where the arm was a moment ago.
                current = self.get_clock().now().nanoseconds - self._joint_stamp < 0.1e9
                if (q is not None and now - self._joint_t < 0.5 and fresh and current) or \
                        time.monotonic() > deadline:
                    break
                self._cond.wait(0.1)
                self._halt_if_stopped()
        if q is None or tb.now_s() - self._joint_t > 1.0:
            raise Refused(Refusal.NO_JOINT_STATES, "no joint_states from the robot: not moving it blindly")
        if not fresh:
            raise Refused(Refusal.NO_SPOTS, "no spots from the PSD driver: not moving the robot blindly")
        with self._cond:
            # Only spots of the arm as it is now count: someone may have jogged it (or moved the device).
            self._arrived_stamp = self._joint_stamp
        # A new call may follow a new device placement: the sensitivity is measured again, unless
        # predict_moves and the beam is near the last placement's line (then tried, and probed if wrong).
        predict = self.p["predict_moves"]
        self.aimer = Aimer(self.model, self.cfg, self.move, self.measure, q, log=self.get_logger().info,
                           cancelled=self._cancel.is_set, predictor=self._predictor if predict else None,
                           limits=self.limits, prior_sensitivity=self._last_sensitivity if predict else None,
                           probe_mode="deviations" if predict else "joints")
        return self.aimer

    def _publish_campaign(self) -> None:
        design, optimised = self._design_used
        self._campaign.publish(String(data=json.dumps({
            "robot_model": self.model.name,
            "design": {"s_m": [float(v) for v in design.s_m], "phi_rad": [float(v) for v in design.phi_rad],
                       "optimised": optimised},
            "aimer_parameters": {k: np.asarray(v).tolist() if not isinstance(v, str) else v
                                 for k, v in self.p.items()},
            # One entry per campaign run: what was recorded, what was skipped and why.
            "runs": self._runs,
        })))

    def _say(self, text: str) -> None:
        self._progress.publish(String(data=text))
        self.get_logger().info(text)

    async def _run(self, what: str, fn, response):
        """Run a blocking aim/campaign on a worker thread and await it (the service callback); one at a time."""
        if not self._busy.acquire(blocking=False):
            response.success = False
            response.message = Refusal.BUSY.message(f"{what} refused: the aimer is busy ({self.state})")
            return response
        self.state = what
        self._cancel.clear()
        done = Future()

        def work():
            try:
                self._work(what, fn, response)
            finally:
                self.state = "idle"
                self._busy.release()
                done.set_result(response)
                self._wake.trigger()

        self._worker = threading.Thread(target=work, name=f"aimer-{what}", daemon=True)
        self._worker.start()
        return await done

    def _work(self, what: str, fn, response) -> None:
        """fn's outcome as the Trigger response: its text, or a refusal whose first token is its code."""
        try:
            if not self.time.started():
                raise Refused(Refusal.NO_CLOCK, "use_sim_time is true and no /clock has come yet: not moving "
                                                "the robot without a time to go by")
            response.success, response.message = True, fn()
        except Refused as exc:
            response.success, response.message = False, exc.code.message(f"{what} refused: {exc}")
        except CampaignCancelled as exc:
            response.success, response.message = False, Refusal.CANCELLED.message(f"{what}: {exc}")
        except CalibError as exc:
            response.success, response.message = False, Refusal.FAILED.message(f"{what} failed: {exc}")
        except Exception as exc:          # noqa: BLE001 - a fault of ours: said in one line, the node lives on
            if not self.context.ok():     # rclpy refusing a publish or a call after SIGINT: the shutdown's doing
                response.success, response.message = False, Refusal.CANCELLED.message(
                    f"{what}: the node is shutting down")
                return
            response.success, response.message = False, Refusal.INTERNAL.message(
                f"{what} failed: internal error (please report it): {type(exc).__name__}: {one_line(exc)}")
            self.get_logger().error(response.message)
        self.last, self.last_level = response.message, (OK if response.success else WARN)
        # (rclpy ties one severity to each logging call site: two separate calls.)
        if response.success:
            self.get_logger().info(response.message)
        else:
            self.get_logger().warning(response.message)

    async def _srv_aim(self, _req, response):
        def go():
            aimer = self._core()
            rep = aimer.aim()
            return (f"aimed in {rep.iterations} iterations ({aimer.probes} probe): spots "
                    f"{np.hypot(*rep.spots_m[:2]) * 1e6:.2f} / {np.hypot(*rep.spots_m[2:]) * 1e6:.2f} um")
        return await self._run("aim", go, response)

    def _acquire(self, aimer: Aimer) -> str:
        return self._say_acquired(aimer.acquire(self.acquire_cfg))

    def _say_acquired(self, rep) -> str:
        text = rep.summary() if rep.moves else "both spots already valid"
        self._say(f"acquire: {text}; aimed")
        return text

    async def _srv_acquire(self, _req, response):
        def go():
            aimer = self._core()
            text = self._acquire(aimer)
            return f"acquired: {text}; aimed ({aimer.moves} moves, {aimer.probes} probe)"
        return await self._run("acquire", go, response)

    async def _srv_campaign(self, _req, response):
        def go():
            aimer = self._core()
            tb = self.time
            t0 = tb.now_s()
            if self.p["auto_acquire"] and not np.isfinite(self.measure()).all():
                self._acquire(aimer)
            design = self.design
            if self.p["design_optimise"]:
                # Aim first: the design is chosen from this placement's first aimed pose. Spots that looked
                # valid above can be of a moment ago (samples stamped at reception): acquire if they were.
                if self.p["auto_acquire"]:
                    aimer.aim_or_acquire(self.acquire_cfg, self._say_acquired)
                else:
                    aimer.aim()
                try:
                    choice = optimise_design(self.model, aimer.q, levels=(len(design.s_m), len(design.phi_rad)),
                                             criterion=self.p["design_criterion"])
                except CalibError as exc:
                    raise AimingError(f"design optimisation: {exc}") from None
                design = choice.design
                self._design_used = (design, True)
                self._publish_campaign()
                self._say(f"optimised design ({choice.criterion}): s = "
                          f"{', '.join(f'{v * 1e3:+.0f}' for v in design.s_m)} mm, phi = "
                          f"{', '.join(f'{np.degrees(v):+.0f}' for v in design.phi_rad)} deg")
            run = {"design": {"s_m": list(design.s_m), "phi_rad": list(design.phi_rad)}, "recorded": [],
                   "skipped": [], "cancelled": False, "stopped": ""}
            self._runs.append(run)
            n_points = len(design.grid())
            self._poses = (0, 0, n_points)

            def skipped(p):
                run["skipped"].append(p.to_dict())
                self._poses = (len(run["recorded"]), len(run["skipped"]), n_points)
                self._say(f"skipped s = {p.s_m:+.3f} m, phi = {np.degrees(p.phi_rad):+.0f} deg: {p.reason}")
                self._publish_campaign()

            def progress(k, total, sp):
                run["recorded"].append({"s_m": sp[0], "phi_rad": sp[1]})
                self._poses = (len(run["recorded"]), len(run["skipped"]), n_points)
                self._say(f"pose {k}/{total} recorded (s = {sp[0]:+.3f} m, phi = {np.degrees(sp[1]):+.0f} deg; "
                          f"{aimer.moves} moves, {aimer.probes} probe, {aimer.iterations} servo iterations so far)")

            try:
                rep = aimer.run_campaign(design, self._record_now, progress=progress, on_skip=skipped,
                                         min_poses=self.p["min_poses_per_placement"],
                                         auto_acquire=self.p["auto_acquire"], acquire_config=self.acquire_cfg,
                                         on_acquired=self._say_acquired)
            except AimingError as exc:
                run["stopped"] = str(exc)
                raise
            finally:
                self._last_sensitivity = aimer.sensitivity
                self._publish_campaign()
            run.update(rep.to_dict())
            self._publish_campaign()
            if rep.cancelled:
                raise CampaignCancelled(f"{rep.summary()}; what was recorded stays")
            return (f"campaign done: {rep.summary()} in {tb.now_s() - t0:.1f} s{' of sim time' if tb.sim else ''} "
                    f"({aimer.moves} moves, {aimer.probes} probe, {aimer.iterations} servo iterations, "
                    f"{aimer.predicted_moves} predicted moves, planned motion {aimer.motion_s:.1f} s)")
        return await self._run("campaign", go, response)

    def _srv_cancel(self, _req, response):
        if not self._busy.locked():
            response.success, response.message = False, Refusal.IDLE.message("nothing to cancel")
            return response
        self._cancel.set()
        response.success, response.message = True, f"cancelling the {self.state}: the arm stops after this move"
        self.get_logger().warning(response.message)
        return response

    def _srv_check(self, _req, response):
        """Walk the configured design from where the arm is (aimed) on the nominal model, without moving."""
        q = self._reading()
        if q is None:
            response.success = False
            response.message = Refusal.NO_JOINT_STATES.message("no joint_states from the robot")
            return response
        try:
            check = check_design(self.model, q, self.design)
        except CalibError as exc:
            response.success, response.message = False, Refusal.FAILED.message(f"check_campaign: {exc}")
            return response
        ok = check.predicted_std is not None and len(check.reachable) >= self.p["min_poses_per_placement"]
        response.success = ok
        text = "check_campaign from the current pose: " + check.summary()
        response.message = text if ok else Refusal.UNREACHABLE.message(text)
        self._say(response.message)
        return response

    def shutdown(self) -> None:
        """At node shutdown: a running aim or campaign stops at once (every wait of it checks)."""
        self._cancel.set()
        worker = self._worker
        # The worker must be out of rclpy before the node goes: a thread still inside rclpy when the
        # process exits aborted it ('terminate called without an active exception', exit -6).
        if worker is not None and worker.is_alive():
            worker.join(timeout=5.0)
            if worker.is_alive():
                self.get_logger().error(f"the {self.state} did not stop within 5 s of shutdown")

    def _check(self):
        tb = self.time
        now = tb.now_s()
        with self._cond:
            age = now - self._joint_t if self._q is not None else float("inf")
            spot_age = now - self._spots[-1][1] if self._spots else float("inf")
        level, text = self.last_level, f"{self.state}; last: {self.last}"
        if age > 1.0 or spot_age > 1.0:
            level = ERROR if self.state != "idle" else WARN
        t, n = time.monotonic(), self._n_spots
        t0, n0 = self._rate_mark
        self._rate_mark = (t, n)
        clock = "steady"
        if tb.sim:
            clock = f"sim time {now:.3f} s" if tb.started() else "sim time, no /clock yet"
            if not tb.started():
                level, text = WARN, f"{text}; use_sim_time is true and no /clock has come yet: nothing is commanded"
            elif tb.standing():
                clock += " (standing still)"
        recorded, skipped, points = self._poses
        return level, text, {
            # What a display shows, as values of their own (the message is for people): the state, the
            # last outcome, the running (or last) campaign's poses.
            "state": self.state, "last": self.last,
            "poses_recorded": recorded, "poses_skipped": skipped, "poses_total": points,
            "joint_states_age_s": f"{age:.3f}", "spots_age_s": f"{spot_age:.3f}",
            "clock": clock,
            "command_interface": self.p["command_interface"], "velocity_scale": f"{self.p['velocity_scale']:g}",
            "position_commands_sent": self.n_commands,
            "largest_command_step_rad": f"{self.max_command_step_rad:.6f}",
            "joint_states_dropped": self.n_bad_joint_states,
            # Pairs matched from both PSDs per second of the steady clock: the PSD driver's rate_hz when none is lost.
            "spot_pairs_received": n, "spot_pairs_per_s": f"{(n - n0) / max(t - t0, 1e-9):.1f}",
            # Halves whose other half never came (given up), and halves that came twice.
            "spot_halves_unpaired": self._pairer.dropped, "spot_halves_duplicated": self._pairer.duplicates}


class Refused(AimingError):
    """The aimer will not start: a stable code for callers, and the reason."""

    def __init__(self, code: Refusal, text: str):
        super().__init__(text)
        self.code = code


def main(args: list[str] | None = None) -> None:
    sys.exit(run(AimerNode, args))


if __name__ == "__main__":
    main()
