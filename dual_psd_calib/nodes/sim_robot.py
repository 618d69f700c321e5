"""``sim_robot``: a simulated IRB120 behind ros2_control-style command topics.

Stands in for a robot driver: takes position commands
(``forward_position_controller/commands``) or joint trajectories
(``joint_trajectory_controller/joint_trajectory``), moves a simulated arm
within its velocity, acceleration and joint limits (ringing down for
``settle_time_s`` after each stop, like a real servo), and publishes the noisy
encoder readings on ``joint_states`` and the noise-free positions on
``sim/true_joint_states`` (for the virtual PSD), at ``rate_hz``.
The true joint offsets of the sim cell are not used here.

The arm moves on the node's clock (:class:`~dual_psd_calib.core.timebase.StepPacer`): the steady
clock, or with ``use_sim_time:=true`` sim time, so a slower ``/clock`` gives a slower arm and a
standing one a standing arm (and before the first ``/clock`` it stands).
"""

from __future__ import annotations

import sys

import numpy as np
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray
from trajectory_msgs.msg import JointTrajectory

from ..core.joint_state import JointStateError, JointStateMap
from ..core.timebase import StepPacer
from ..errors import InputError
from ..sim.robot_sim import EncoderModel, JointFollower
from ..sim.simcell import load_cell
from . import common
from .common import ERROR, OK, WARN, CalibNode, ParameterSpec, ParameterTable, declare_table, run

# At most this many integration steps per timer callback: if the process
# stalls for longer, the simulation drops the backlog instead of racing.
MAX_CATCH_UP_STEPS = 50

PARAMETERS: ParameterTable = (
    ParameterSpec("cell_file", "", "sim cell YAML ('' = the packaged sim cell)", read_only=True),
    ParameterSpec("rate_hz", 250.0, "simulation and joint_states publish rate [Hz]", lo=10.0, hi=2000.0,
                  read_only=True),
    ParameterSpec("command_interface", "position", "which command topic to follow",
                  choices=("position", "trajectory"), read_only=True),
    ParameterSpec("max_acceleration_rad_s2", 30.0, "acceleration limit of every joint [rad/s^2]", lo=0.1,
                  hi=1000.0, read_only=True),
    ParameterSpec("velocity_scale", 1.0, "fraction of the model's rated joint speeds", lo=0.01, hi=1.0,
                  read_only=True),
    ParameterSpec("settle_time_s", 0.2, "after each stop the arm rings down for this long, like a real servo (a "
                  "damped 10 Hz oscillation from the move's tracking lag, 0.2 ms at its peak speed), in the "
                  "readings and the true positions [s]; 0 = stops dead", lo=0.0, hi=5.0, read_only=True),
    ParameterSpec("encoder_noise_rad", 1e-5, "white noise std of each joint reading, per sample [rad]", lo=0.0,
                  hi=0.01, read_only=True),
    ParameterSpec("encoder_bias_rad", 1.7453292519943295e-05, "std of the reading bias, redrawn each time the arm "
                  "comes to rest [rad]", lo=0.0, hi=0.01, read_only=True),
    ParameterSpec("encoder_resolution_rad", 0.0, "reading quantisation step [rad] (0 = none)", lo=0.0, hi=0.01,
                  read_only=True),
    ParameterSpec("initial_placement", "", "start at this sim-cell placement's start pose ('' = the first "
                  "placement)", read_only=True),
    ParameterSpec("initial_positions", Parameter.Type.DOUBLE_ARRAY, "six start joint readings [rad] (empty = the "
                  "placement's start pose)", read_only=True),
    ParameterSpec("seed", 0, "seed of the encoder noise generator", read_only=True),
    ParameterSpec("max_command_step_rad", 0.0, "strict mode, like a real driver: a position command farther than "
                  "this from where the arm is is rejected (ERROR in /diagnostics) [rad]; 0 = off, every set point "
                  "is ramped to", lo=0.0, hi=10.0, read_only=True),
)


class SimRobot(CalibNode):
    NODE_NAME = "sim_robot"

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        self.params = p = declare_table(self, PARAMETERS)     # a bad override: InputError, one line, exit code 2

        self.cell = load_cell(p["cell_file"] or None)
        self.model = self.cell.model
        self.joint_names = list(self.model.joint_names)
        # A trajectory names exactly the arm's joints (in any order), as ros2_control's controller wants.
        self._joints = JointStateMap(self.joint_names, exact=True)
        q0 = self._initial_positions(p)
        self.follower = JointFollower.from_model(self.model, q0, velocity_scale=p["velocity_scale"],
                                                 max_acceleration_rad_s2=p["max_acceleration_rad_s2"],
                                                 settle_s=p["settle_time_s"])
        self.encoder = EncoderModel(n_joints=len(self.joint_names), noise_rad=p["encoder_noise_rad"],
                                    bias_rad=p["encoder_bias_rad"], resolution_rad=p["encoder_resolution_rad"],
                                    seed=p["seed"])

        self.dt = 1.0 / p["rate_hz"]
        # Motion, the command stream's pace and the publish rate: on the steady clock, or sim time.
        self.time = common.node_timebase(self)
        self._pacer = StepPacer(self.dt, MAX_CATCH_UP_STEPS)
        common.on_clock_change(self, self._clock_changed)
        self.n_received = self.n_rejected = self.n_clamped = self.n_too_far = 0
        self.largest_step_rad = 0.0              # largest distance of a position command from the arm
        self._last_command: tuple[float, np.ndarray] | None = None    # (time [s], set point)
        self._n_published = 0
        self._last_diag = (self.time.now_s(), 0, 0, 0)      # time, published, rejected, clamped
        self._too_far_seen = 0

        self.pub_states = self.create_publisher(JointState, common.JOINT_STATES, common.STREAM)
        self.pub_true = self.create_publisher(JointState, common.SIM_TRUE_JOINT_STATES, common.STREAM)
        if p["command_interface"] == "position":
            self.sub = self.create_subscription(Float64MultiArray, common.POSITION_COMMANDS, self._on_position,
                                                common.STREAM)
        else:
            self.sub = self.create_subscription(JointTrajectory, common.TRAJECTORY_COMMANDS, self._on_trajectory,
                                                common.STREAM)
        self.diagnostics = common.Diagnostics(self, 1.0)
        self.diagnostics.add("robot", self._check)

        # Said before the first joint state goes out: whoever hears the arm can read what it started from
        # (a SIGINT right after the first message ended the node before this line, once).
        self.get_logger().info(
            f"{self.model.name}: {p['command_interface']} interface at {p['rate_hz']:g} Hz, start "
            f"[{', '.join(f'{v:.4f}' for v in self.follower.q)}] rad ({self._start_from})")
        self._publish()
        self.timer = self.create_timer(self.dt, self._tick)

    def _initial_positions(self, p: dict) -> np.ndarray:
        if len(p["initial_positions"]):
            q0 = np.asarray(p["initial_positions"], dtype=float)
            if q0.shape != (len(self.joint_names),) or not np.isfinite(q0).all():
                raise InputError(f"parameter initial_positions: needs {len(self.joint_names)} finite values "
                                 f"[rad], has {q0.size}")
            if not self.model.within_limits(q0):
                raise InputError("parameter initial_positions: outside the joint limits of " + self.model.name)
            self._start_from = "initial_positions"
            return q0
        placement = self.cell.placement(p["initial_placement"]) if p["initial_placement"] else self.cell.placements[0]
        self._start_from = f"placement '{placement.label}'"
        return np.clip(self.cell.start_pose(placement), self.model.lower_rad, self.model.upper_rad)

    # -------------------------------------------------------------- commands
    def _reject(self, why: str) -> None:
        self.n_rejected += 1
        self.get_logger().warning(f"command ignored: {why}", throttle_duration_sec=2.0)

    def _clamped(self) -> None:
        self.n_clamped += 1
        names = [n for n, c in zip(self.joint_names, self.follower.last_clamped) if c]
        self.get_logger().warning(f"command clamped to the joint limits ({', '.join(names)})",
                                  throttle_duration_sec=2.0)

    def _on_position(self, msg: Float64MultiArray) -> None:
        self.n_received += 1
        q = np.asarray(msg.data, dtype=float)
        if q.shape != (len(self.joint_names),):
            return self._reject(f"{q.size} values, expected {len(self.joint_names)}")
        if not np.isfinite(q).all():
            return self._reject("non-finite value")
        f = self.follower
        step = float(np.max(np.abs(q - f.q)))
        self.largest_step_rad = max(self.largest_step_rad, step)
        limit = self.params["max_command_step_rad"]
        if limit > 0 and step > limit:
            self.n_too_far += 1
            self._last_command = None
            return self._reject(f"set point {step:.4f} rad from the arm, over max_command_step_rad {limit:g}")
        # A stream of set points moves: feed its velocity forward (for about one command period), so the
        # arm follows the stream rather than stopping at each set point.
        velocity, hold, now = None, 0.0, self.time.now_s()
        if self._last_command is not None:
            gap = now - self._last_command[0]
            if 1e-4 < gap <= 0.1:
                velocity, hold = (q - self._last_command[1]) / gap, 1.5 * gap
        self._last_command = (now, q)
        if f.set_target(q, velocity, hold):
            self._clamped()

    def _on_trajectory(self, msg: JointTrajectory) -> None:
        self.n_received += 1
        names = list(msg.joint_names)
        if not msg.points:
            if names:
                try:
                    self._joints.index(names, len(names))
                except JointStateError as exc:
                    return self._reject(str(exc))
            self.follower.stop()            # ros2_control: an empty trajectory means stop and hold
            return
        times, points = [], []
        for k, pt in enumerate(msg.points):
            try:
                order = self._joints.index(names, len(pt.positions))
            except JointStateError as exc:
                return self._reject(f"point {k}: {exc}")
            times.append(pt.time_from_start.sec + pt.time_from_start.nanosec * 1e-9)
            points.append([pt.positions[i] for i in order])
        times = np.asarray(times)
        points = np.asarray(points, dtype=float)
        if not np.isfinite(points).all():
            return self._reject("non-finite position")
        # A stamp in the future delays the start; zero (or past) starts now.
        stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
        if stamp > 0:
            delay = stamp - self.get_clock().now().nanoseconds * 1e-9
            if delay > 0:
                times = times + delay
        if (times < 0).any() or (np.diff(times) <= 0).any():
            return self._reject("time_from_start must be >= 0 and strictly increasing")
        try:
            clamped = self.follower.set_trajectory(times, points)
        except InputError as exc:
            return self._reject(str(exc))
        if clamped:
            self._clamped()

    # ------------------------------------------------------------ simulation
    def _clock_changed(self) -> None:
        """use_sim_time set at run time: rclpy switched the node's clock; the arm goes on from where it
        is, on the new one (times taken on the old one mean nothing on it)."""
        self.time = common.node_timebase(self)
        self._pacer.restart()
        self._last_command = None
        self._last_diag = (self.time.now_s(), self._n_published, *self._last_diag[2:])

    def _tick(self) -> None:
        if not self.time.started():            # sim time before the first /clock: nothing to step by
            return
        n = self._pacer.due(self.time.now_s())
        if n <= 0:
            return
        for _ in range(n):
            self.follower.step(self.dt)
        self._publish()

    def _publish(self) -> None:
        f = self.follower
        moving = f.moving
        stamp = self.get_clock().now().to_msg()
        ring_q, ring_qd = f.residual()                  # the ring-down after a stop (settle_time_s)
        q = f.q + ring_q
        velocity = (f.qd + ring_qd).tolist()
        readings = JointState(name=self.joint_names, position=self.encoder.read(q, moving).tolist(),
                              velocity=velocity)
        truth = JointState(name=self.joint_names, position=q.tolist(), velocity=velocity)
        readings.header.stamp = truth.header.stamp = stamp
        self.pub_states.publish(readings)
        self.pub_true.publish(truth)
        self._n_published += 1

    # ----------------------------------------------------------- diagnostics
    def _check(self) -> tuple[int, str, dict]:
        now = self.time.now_s()
        t, published, rejected, clamped = self._last_diag
        self._last_diag = (now, self._n_published, self.n_rejected, self.n_clamped)
        # Per second of the node's clock; a mark at sim time 0 (before the first /clock) is no start.
        rate = (self._n_published - published) / max(now - t, 1e-9) if t > 0 else 0.0
        new_rejected, new_clamped = self.n_rejected - rejected, self.n_clamped - clamped
        problems = []
        too_far = self.n_too_far - self._too_far_seen
        self._too_far_seen = self.n_too_far
        if too_far:
            problems.append(f"{too_far} position command(s) farther than max_command_step_rad from the arm")
        if new_rejected:
            problems.append(f"{new_rejected} command(s) rejected")
        if new_clamped:
            problems.append(f"{new_clamped} command(s) clamped to the joint limits")
        level, text = (WARN, "; ".join(problems)) if problems else (OK, "moving" if self.follower.moving else "at rest")
        if too_far:
            level = ERROR
        if self.n_too_far:
            text += f" ({self.n_too_far} too-far command(s) rejected since start)"
        return level, text, {
            "moving": self.follower.moving,
            "commands received": self.n_received,
            "commands rejected": self.n_rejected,
            "commands clamped": self.n_clamped,
            "commands too far from the arm": self.n_too_far,
            "largest command step [rad]": f"{self.largest_step_rad:.6f}",
            "publish rate achieved [Hz]": f"{rate:.1f}",
            "publish rate requested [Hz]": f"{self.params['rate_hz']:g}",
            "command interface": self.params["command_interface"],
            "settled for [s]": f"{self.follower.settled_for_s:.3f}",
            "settling": self.follower.settling,
        }


def main(args: list[str] | None = None) -> None:
    sys.exit(run(SimRobot, args))


if __name__ == "__main__":
    main()
