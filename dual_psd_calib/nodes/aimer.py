"""``aimer``: the visual servo that aims the beam at both PSD centres, and walks the pose design.

A thin shell around :mod:`dual_psd_calib.core.aiming`: it turns "move to q"
into position (or trajectory) commands and waits until the arm is still
there, and "measure" into an average of fresh spot pairs. It never knows
the device pose; it refuses (``success=false``) when the spots are lost, a
joint limit is ahead, the robot does not follow, or aiming does not
converge within its budget.
"""

from __future__ import annotations

import json
import sys
import threading
import time
from collections import deque

import numpy as np
import rclpy
from builtin_interfaces.msg import Duration
from geometry_msgs.msg import PointStamped
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, String
from std_srvs.srv import Trigger
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from ..core.aiming import AimConfig, Aimer
from ..core.design import AIMER_DESIGN, PoseDesign, optimise_design
from ..core.model import load_model
from ..errors import AimingError, CalibError, InputError
from . import common
from .common import ERROR, OK, WARN, declare, run

# Spots NaN for this long (not just a blanked sample or two) mean the beam is off a sensor.
NAN_CONFIRM_S = 0.3


class AimerNode(Node):
    NODE_NAME = "aimer"

    def __init__(self):
        super().__init__(self.NODE_NAME)
        d = AimConfig()
        self.p = p = {
            "model_file": declare(self, "model_file", "", "robot model YAML ('' = the packaged IRB120)", read_only=True),
            "command_interface": declare(self, "command_interface", "position", "command topic to drive",
                                         choices=("position", "trajectory"), read_only=True),
            "gain": declare(self, "gain", d.gain, "servo gain lambda", lo=0.05, hi=1.5),
            "damping_m_per_rad": declare(self, "damping_m_per_rad", d.damping_m_per_rad,
                                         "damped least squares mu [m/rad]", lo=0.0, hi=1.0),
            "tolerance_m": declare(self, "tolerance_m", d.tolerance_m,
                                   "aimed when every spot coordinate is within this [m]", lo=1e-7, hi=1e-3),
            "max_iterations": declare(self, "max_iterations", d.max_iterations, "servo budget of one aim",
                                      lo=1, hi=100),
            "max_step_rad": declare(self, "max_step_rad", d.max_step_rad, "cap of one servo step per joint [rad]",
                                    lo=1e-5, hi=0.2),
            "probe_step_rad": declare(self, "probe_step_rad", d.probe_step_rad,
                                      "probing move of each joint to measure the image Jacobian [rad]",
                                      lo=1e-6, hi=0.01),
            "move_step_rad": declare(self, "move_step_rad", d.move_step_rad,
                                     "largest joint step of a move along/about the beam [rad]", lo=0.001, hi=0.5),
            "drift_limit_m": declare(self, "drift_limit_m", d.drift_limit_m,
                                     "moves shorten their steps when the spots drift further [m]", lo=1e-5, hi=4e-3),
            "limit_margin_rad": declare(self, "limit_margin_rad", d.limit_margin_rad,
                                        "keep this far from every joint limit [rad]", lo=0.0, hi=0.5),
            "design_s_m": declare(self, "design_s_m", list(AIMER_DESIGN.s_m),
                                  "campaign: slides along the beam from the first aimed pose [m]"),
            "design_phi_rad": declare(self, "design_phi_rad", list(AIMER_DESIGN.phi_rad),
                                      "campaign: rolls about the beam from the first aimed pose [rad]"),
            "design_optimise": declare(self, "design_optimise", False,
                                       "campaign: choose the (s, phi) extents from the first aimed pose that minimise "
                                       "the predicted std (reachable within the limits; as many levels as "
                                       "design_s_m / design_phi_rad have)"),
            "design_criterion": declare(self, "design_criterion", "A", "design_optimise: A (sum of variances) or "
                                        "D (determinant)", choices=("A", "D")),
            "spot_samples": declare(self, "spot_samples", 10, "spot pairs averaged per measurement", lo=1, hi=1000),
            "stable_tolerance_m": declare(self, "stable_tolerance_m", 4e-6,
                                          "two consecutive spot averages agree within this: settled [m]",
                                          lo=1e-8, hi=1e-3),
            "arrive_tolerance_rad": declare(self, "arrive_tolerance_rad", 1e-4,
                                            "the arm has arrived when every reading is this close [rad]",
                                            lo=1e-6, hi=0.05),
            "still_velocity_rad_s": declare(self, "still_velocity_rad_s", 2e-3,
                                            "and every joint velocity below this [rad/s]", lo=1e-6, hi=1.0),
            "move_timeout_s": declare(self, "move_timeout_s", 10.0, "give up when the arm does not arrive [s]",
                                      lo=0.1, hi=120.0),
            "spot_timeout_s": declare(self, "spot_timeout_s", 2.0, "give up without fresh spots [s]",
                                      lo=0.05, hi=60.0),
            "record_service": declare(self, "record_service", "recorder/record",
                                      "service that records a joint set (std_srvs/Trigger)", read_only=True),
            "record_settle_s": declare(self, "record_settle_s", 0.4,
                                       "wait this long still before asking to record [s]", lo=0.0, hi=10.0),
        }
        self.model = load_model(p["model_file"] or None)
        self.fine_below_m = 10 * p["tolerance_m"]
        try:
            self.cfg = AimConfig(gain=p["gain"], damping_m_per_rad=p["damping_m_per_rad"],
                                 tolerance_m=p["tolerance_m"], max_iterations=p["max_iterations"],
                                 max_step_rad=p["max_step_rad"], probe_step_rad=p["probe_step_rad"],
                                 move_step_rad=p["move_step_rad"], drift_limit_m=p["drift_limit_m"],
                                 limit_margin_rad=p["limit_margin_rad"])
            self.design = PoseDesign(s_m=tuple(p["design_s_m"]), phi_rad=tuple(p["design_phi_rad"]))
        except CalibError as exc:
            raise InputError(f"aimer parameters: {exc}") from None

        self._cond = threading.Condition()
        self._q: np.ndarray | None = None
        self._qd = np.zeros(6)
        self._joint_t = 0.0
        self._joint_stamp = 0
        self._arrived_stamp = 0
        self._pending: dict[tuple[int, int], np.ndarray] = {}
        self._spots: deque[tuple[float, np.ndarray]] = deque(maxlen=1000)
        self._index = {n: i for i, n in enumerate(self.model.joint_names)}
        self.state = "idle"
        self.last = "no aim yet"
        self.last_level = OK
        self.aimer: Aimer | None = None

        self.create_subscription(JointState, common.JOINT_STATES, self._on_joints, common.STREAM)
        self.create_subscription(PointStamped, common.PSD1_SPOT, lambda m: self._on_spot(0, m), common.STREAM)
        self.create_subscription(PointStamped, common.PSD2_SPOT, lambda m: self._on_spot(1, m), common.STREAM)
        if p["command_interface"] == "position":
            self._cmd = self.create_publisher(Float64MultiArray, common.POSITION_COMMANDS, 10)
        else:
            self._cmd = self.create_publisher(JointTrajectory, common.TRAJECTORY_COMMANDS, 10)
        self._progress = self.create_publisher(String, "~/progress", 10)
        self._record = self.create_client(Trigger, p["record_service"])
        self._busy = threading.Lock()                      # one aim or campaign at a time
        # The services block for seconds: they live on a second node that common.run()
        # spins on its own thread, under this node's name (/aimer/aim, /aimer/run_campaign).
        self.service_node = rclpy.create_node(f"{self.get_name()}_services", context=self.context,
                                              namespace=self.get_namespace())
        base = self.get_fully_qualified_name()
        self.service_node.create_service(Trigger, f"{base}/aim", self._srv_aim)
        self.service_node.create_service(Trigger, f"{base}/run_campaign", self._srv_campaign)
        self.extra_nodes = [self.service_node]
        self.diag = common.Diagnostics(self)
        self.diag.add("servo", self._check)
        # What this campaign is, for the record (the recorder puts it in the bag's custom data).
        self._campaign = self.create_publisher(String, common.CAMPAIGN, common.LATEST)
        self._publish_campaign(self.design)
        self.get_logger().info(f"{self.model.name}: {p['command_interface']} commands; services {base}/aim, "
                               f"{base}/run_campaign")

    # -- inputs ---------------------------------------------------------------------------

    def _on_joints(self, msg: JointState) -> None:
        try:
            idx = [msg.name.index(n) for n in self.model.joint_names]
        except ValueError:
            self.get_logger().warning("joint_states without the model's joint names; ignored",
                                      throttle_duration_sec=5.0)
            return
        q = np.array([msg.position[i] for i in idx])
        qd = np.array([msg.velocity[i] for i in idx]) if len(msg.velocity) == len(msg.name) else np.zeros(6)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        with self._cond:
            self._q, self._qd, self._joint_t, self._joint_stamp = q, qd, time.monotonic(), stamp

    def _on_spot(self, k: int, msg: PointStamped) -> None:
        key = (msg.header.stamp.sec, msg.header.stamp.nanosec)
        with self._cond:
            other = self._pending.pop(key, None)
            xy = np.array([msg.point.x, msg.point.y])
            if other is None:
                self._pending[key] = (k, xy)
                if len(self._pending) > 100:               # an unmatched half: drop the oldest
                    self._pending.pop(next(iter(self._pending)))
                return
            pair = np.concatenate([xy, other[1]] if k == 0 else [other[1], xy])
            # No notify: the waiting side polls (a wake-up per sample would starve the executor).
            self._spots.append((time.monotonic(), pair, key[0] * 1_000_000_000 + key[1]))

    # -- what the core aimer drives -------------------------------------------------------

    def _command(self, q: np.ndarray) -> None:
        if self.p["command_interface"] == "position":
            self._cmd.publish(Float64MultiArray(data=[float(v) for v in q]))
        else:
            with self._cond:
                cur = self._q if self._q is not None else q
            # Time for the largest joint move at 80 % of its rated speed.
            t = float(max(0.02, np.max(np.abs(q - cur) / (0.8 * self.model.max_velocity_rad_s))))
            pt = JointTrajectoryPoint(positions=[float(v) for v in q],
                                      time_from_start=Duration(sec=int(t), nanosec=int((t % 1) * 1e9)))
            self._cmd.publish(JointTrajectory(joint_names=list(self.model.joint_names), points=[pt]))

    def move(self, q: np.ndarray) -> None:
        """Command q and return once the arm is still there."""
        self._command(q)
        tol, vtol = self.p["arrive_tolerance_rad"], self.p["still_velocity_rad_s"]
        deadline = time.monotonic() + self.p["move_timeout_s"]
        still, last = 0, None
        with self._cond:
            while True:
                if self._joint_stamp != last:              # judge each joint_states message once
                    last = self._joint_stamp
                    if self._q is not None and np.max(np.abs(self._q - q)) < tol and np.max(np.abs(self._qd)) < vtol:
                        still += 1
                        if still >= 2:
                            self._arrived_stamp = self._joint_stamp
                            break
                    else:
                        still = 0
                left = deadline - time.monotonic()
                if left <= 0:
                    raise AimingError(f"the robot did not reach the commanded pose within {self.p['move_timeout_s']} s;"
                                      " is the driver running, and on the same command interface?")
                self._cond.wait(min(left, 0.004))       # poll at ~the joint_states rate

    def measure(self) -> np.ndarray:
        """The spots where the arm now is: a mean of spot pairs, once it stops changing.

        Only pairs stamped after the arm was seen still count, and two
        consecutive blocks of ``spot_samples`` must agree, so a sample the PSD
        computed from an older joint state (transport latency under load)
        cannot slip in. Near the centre three blocks are averaged: there the
        aimed/not-aimed decision is against the sensor noise.
        """
        n = self.p["spot_samples"]
        tol = self.p["stable_tolerance_m"]
        deadline = time.monotonic() + self.p["spot_timeout_s"]
        fresh: list[np.ndarray] = []
        seen = 0.0                                      # receive time of the last pair taken
        blocks: list[np.ndarray] = []
        nan_since = None
        while True:
            with self._cond:
                new = []
                for t, pair, st in reversed(self._spots):   # newest first: only what came since
                    if t <= seen:
                        break
                    if st > self._arrived_stamp:
                        new.append((t, pair))
                new.reverse()
            if new:
                seen = new[-1][0]
                fresh.extend(pair for _t, pair in new)
            while len(fresh) >= (len(blocks) + 1) * n:
                blocks.append(np.mean(fresh[len(blocks) * n:(len(blocks) + 1) * n], axis=0))
            for k in range(1, len(blocks)):
                a, b = blocks[k - 1], blocks[k]
                if not (np.isfinite(a).all() or np.isfinite(b).all()):
                    # NaN twice running. Lost (the core refuses it) once that lasts NAN_CONFIRM_S: a loaded
                    # machine can stall the joint states long enough for the driver to blank a few samples.
                    nan_since = nan_since if nan_since is not None else time.monotonic()
                    if time.monotonic() - nan_since >= NAN_CONFIRM_S:
                        return b
                    continue
                if np.isfinite(a).all() and np.isfinite(b).all() and \
                        np.max(np.abs(b - a)) <= max(tol, 0.02 * np.max(np.abs(b))):
                    if np.max(np.abs(b)) > self.fine_below_m:
                        return b
                    if len(blocks) >= k + 3:
                        return np.mean(blocks[k:k + 3], axis=0)
                    break                              # settled near the centre: wait for more samples
            if time.monotonic() > deadline:
                raise AimingError(f"no settled spots from the PSD driver within {self.p['spot_timeout_s']} s")
            time.sleep(0.004)

    def _record_now(self, point: tuple[float, float]) -> None:
        """Ask the recorder to record; retry when it only saw the arm settling or its data lagging."""
        time.sleep(self.p["record_settle_s"])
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
            transient = any(w in res.message for w in ("moving", "stale", "window", "no joint", "no spots"))
            if not transient or attempt == 2:
                break
            time.sleep(self.p["record_settle_s"])
        raise AimingError(f"the recorder refused at s = {point[0]:+.3f} m, phi = {np.degrees(point[1]):+.0f} deg: "
                          f"{res.message}")

    # -- services ---------------------------------------------------------------------------

    def _core(self) -> Aimer:
        # Right after start-up the topics may still be connecting: wait a little for data.
        deadline = time.monotonic() + self.p["spot_timeout_s"]
        with self._cond:
            while True:
                now = time.monotonic()
                q = None if self._q is None else self._q.copy()
                fresh = bool(self._spots) and now - self._spots[-1][0] < 0.5
                if (q is not None and now - self._joint_t < 0.5 and fresh) or now > deadline:
                    break
                self._cond.wait(0.1)
        if q is None or time.monotonic() - self._joint_t > 1.0:
            raise AimingError("no joint_states from the robot: not moving it blindly")
        if not fresh:
            raise AimingError("no spots from the PSD driver: not moving the robot blindly")
        # A new call may follow a new device placement: measure the sensitivity again.
        self.aimer = Aimer(self.model, self.cfg, self.move, self.measure, q, log=self.get_logger().info)
        return self.aimer

    def _publish_campaign(self, design: PoseDesign, optimised: bool = False) -> None:
        self._campaign.publish(String(data=json.dumps({
            "robot_model": self.model.name,
            "design": {"s_m": [float(v) for v in design.s_m], "phi_rad": [float(v) for v in design.phi_rad],
                       "optimised": optimised},
            "aimer_parameters": {k: np.asarray(v).tolist() if not isinstance(v, str) else v
                                 for k, v in self.p.items()},
        })))

    def _say(self, text: str) -> None:
        self._progress.publish(String(data=text))
        self.get_logger().info(text)

    def _run(self, what: str, fn, response):
        """Run a blocking aim/campaign. It runs on the service node's own executor thread, so the
        main executor keeps delivering joint states and spots meanwhile."""
        if not self._busy.acquire(blocking=False):
            response.success, response.message = False, f"{what} refused: the aimer is busy ({self.state})"
            return response
        self.state = what
        try:
            response.success, response.message = True, fn()
        except CalibError as exc:
            response.success, response.message = False, f"{what} failed: {exc}"
        finally:
            self.state = "idle"
            self._busy.release()
        self.last, self.last_level = response.message, (OK if response.success else WARN)
        # (rclpy ties one severity to each logging call site: two separate calls.)
        if response.success:
            self.get_logger().info(response.message)
        else:
            self.get_logger().warning(response.message)
        return response

    def _srv_aim(self, _req, response):
        def go():
            aimer = self._core()
            rep = aimer.aim()
            return (f"aimed in {rep.iterations} iterations ({aimer.probes} probe): spots "
                    f"{np.hypot(*rep.spots_m[:2]) * 1e6:.2f} / {np.hypot(*rep.spots_m[2:]) * 1e6:.2f} um")
        return self._run("aim", go, response)

    def _srv_campaign(self, _req, response):
        def go():
            aimer = self._core()
            t0 = time.monotonic()
            design = self.design
            if self.p["design_optimise"]:
                # Aim first: the design is chosen from this placement's first aimed pose.
                aimer.aim()
                try:
                    choice = optimise_design(self.model, aimer.q, levels=(len(design.s_m), len(design.phi_rad)),
                                             criterion=self.p["design_criterion"])
                except CalibError as exc:
                    raise AimingError(f"design optimisation: {exc}") from None
                design = choice.design
                self._publish_campaign(design, optimised=True)
                self._say(f"optimised design ({choice.criterion}): s = "
                          f"{', '.join(f'{v * 1e3:+.0f}' for v in design.s_m)} mm, phi = "
                          f"{', '.join(f'{np.degrees(v):+.0f}' for v in design.phi_rad)} deg")
            n = aimer.run_campaign(design, self._record_now,
                                   progress=lambda k, total, sp: self._say(
                                       f"pose {k}/{total} recorded (s = {sp[0]:+.3f} m, phi = {np.degrees(sp[1]):+.0f} deg)"))
            return (f"campaign done: {n} joint sets recorded in {time.monotonic() - t0:.1f} s "
                    f"({aimer.moves} moves, {aimer.probes} probe)")
        return self._run("campaign", go, response)

    def _check(self):
        with self._cond:
            age = time.monotonic() - self._joint_t if self._q is not None else float("inf")
            spot_age = time.monotonic() - self._spots[-1][0] if self._spots else float("inf")
        level = self.last_level
        if age > 1.0 or spot_age > 1.0:
            level = ERROR if self.state != "idle" else WARN
        return level, f"{self.state}; last: {self.last}", {
            "state": self.state, "joint_states_age_s": f"{age:.3f}", "spots_age_s": f"{spot_age:.3f}",
            "command_interface": self.p["command_interface"]}


def main(args: list[str] | None = None) -> None:
    sys.exit(run(AimerNode, args))


if __name__ == "__main__":
    main()
