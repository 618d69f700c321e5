"""``bag_replay``: publishes a recorded bag's topics with their original timing.

    ros2 run dual_psd_calib bag_replay BAG [--rate R] [--loop] [--ros-args ...]

(or the parameters ``bag``, ``rate``, ``loop``). Each topic is published
with its recorded type; topics the bag offered transient-local (the joint
sets) are published latched, with a history deep enough for all of their
messages, so a ``calibration_service`` started before, during or after the
replay receives every joint set. The messages go out as recorded (the
bytes are not decoded), so a replayed experiment is identified exactly as
it was live. When the bag has been played the node keeps the latched topics
up until it is stopped (``exit_at_end``: exit instead).
"""

from __future__ import annotations

import argparse
import importlib
import sys
import threading
from pathlib import Path

import rclpy
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.utilities import remove_ros_args

from ..errors import CalibError, InputError
from ..io.bagfile import open_bag
from ..io.replay import ReplayConfig, ReplayStats, replay_bag, topics_to_replay
from .common import (
    CAMPAIGN,
    ERROR,
    JOINT_SETS,
    OK,
    WARN,
    CalibNode,
    Diagnostics,
    ParameterSpec,
    ParameterTable,
    RuntimeParameters,
    declare_table,
    run,
)

# The command line (``BAG --rate R ...``, main()) wins over these.
PARAMETERS: ParameterTable = (
    ParameterSpec("bag", "", "the bag to replay (a rosbag2 directory or a .mcap / .db3 file)"),
    ParameterSpec("rate", 1.0, "replay speed, x real time", lo=0.01, hi=1000.0),
    ParameterSpec("loop", False, "replay again and again until stopped"),
    ParameterSpec("topics", [""], "only these topics (['']: all)"),
    ParameterSpec("exit_at_end", False, "exit when the bag has been played (false: keep latched topics up)"),
    ParameterSpec("clock", False, "publish /clock (rosgraph_msgs/Clock) from the bag's time, at most every 25 ms "
                  "of bag time and before every message, for nodes with use_sim_time:=true"),
    ParameterSpec("start_delay_s", 1.0, "wait this long before the first message, so subscribers are connected "
                  "[s]", lo=0.0, hi=60.0),
    ParameterSpec("wait_for_subscribers", 0, "before the start delay, wait until every replayed topic has at least "
                  "this many subscribers, /clock too (0: do not wait): on a loaded machine discovery can take longer "
                  "than any delay", lo=0, hi=100),
)


def message_class(msgtype: str):
    """The rclpy message class of ``pkg/msg/Name`` (None if that package is not installed)."""
    try:
        pkg, kind, name = msgtype.split("/")
        return getattr(importlib.import_module(f"{pkg}.{kind}"), name)
    except (ValueError, ImportError, AttributeError):
        return None


def parse_cli(argv: list[str]) -> dict:
    """The command-line form: ``BAG [--rate R] [--loop] [--exit-at-end]`` (ROS arguments removed)."""
    parser = argparse.ArgumentParser(prog="bag_replay", description="Publish a bag's topics with their timing.")
    parser.add_argument("bag", nargs="?", help="the bag (a rosbag2 directory or a .mcap / .db3 file)")
    parser.add_argument("--rate", type=float, help="replay speed, x real time (default 1)")
    parser.add_argument("--loop", action="store_true", default=None, help="replay again and again")
    parser.add_argument("--exit-at-end", action="store_true", default=None, dest="exit_at_end",
                        help="exit when the bag has been played (default: keep latched topics up)")
    parser.add_argument("--topics", nargs="+", help="only these topics (default: all)")
    parser.add_argument("--clock", action="store_true", default=None,
                        help="publish /clock from the bag's time (for nodes with use_sim_time:=true)")
    args = parser.parse_args(remove_ros_args(argv)[1:])
    return {k: v for k, v in vars(args).items() if v is not None}


class BagReplay(CalibNode):
    NODE_NAME = "bag_replay"
    CLI: dict = {}            # set by main() from the command line; wins over the parameters

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        cli = dict(self.CLI)
        p = declare_table(self, PARAMETERS)
        bag, rate, loop, topics, clock = p["bag"], p["rate"], p["loop"], p["topics"], p["clock"]
        delay, self.wait_for_subscribers = p["start_delay_s"], p["wait_for_subscribers"]
        self.exit_at_end = bool(cli.get("exit_at_end", p["exit_at_end"]))
        # A replay is set up once: every change at run time is refused, with the reason.
        self.parameters = RuntimeParameters(self, (), apply=lambda _changes: None)
        bag = cli.get("bag", bag)
        if not bag:
            raise InputError("no bag given: bag_replay BAG, or the parameter bag")
        topics = [t for t in cli.get("topics", topics) if t]
        self.config = ReplayConfig(rate=float(cli.get("rate", rate)), loop=bool(cli.get("loop", loop)),
                                   topics=tuple(topics))
        self.path = Path(bag).expanduser()

        with open_bag(self.path) as b:     # a bad bag fails here, with one line and exit code 2
            chosen = topics_to_replay(b.topics, self.config.topics)
            self.recovered = b.recovered
        self.pubs = {}
        skipped = []
        for t in chosen:
            cls = message_class(t.msgtype)
            if cls is None:
                skipped.append(f"{t.name} ({t.msgtype})")
                continue
            # The contract's latched topics are offered latched whatever the bag recorded (a bag written
            # without QoS metadata): a late subscriber, the calibration_service, must get every joint set.
            if t.latched or t.name.lstrip("/") in ALWAYS_LATCHED:
                qos = QoSProfile(depth=max(t.depth, t.count, 1), history=HistoryPolicy.KEEP_LAST,
                                 reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
            else:
                qos = QoSProfile(depth=max(t.depth, 100), history=HistoryPolicy.KEEP_LAST,
                                 reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.VOLATILE)
            self.pubs[t.name] = self.create_publisher(cls, t.name, qos)
        if not self.pubs:
            raise InputError(f"bag {self.path}: nothing to replay" + (f" (unknown types: {', '.join(skipped)})"
                                                                      if skipped else ""))
        if skipped:
            self.get_logger().warning(f"not replayed, message types not installed: {', '.join(skipped)}")
        if self.recovered:
            self.get_logger().warning(f"bag {self.path}: {self.recovered}")

        self._clock_pub = None
        self._clock_ns = None
        if bool(cli.get("clock", clock)):
            from rosgraph_msgs.msg import Clock
            self._clock_msg = Clock
            self._clock_pub = self.create_publisher(Clock, "/clock", 10)
        self.stats: ReplayStats | None = None
        self.error = ""
        self.exit_code = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._play, args=(delay,), name="bag_replay", daemon=True)
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add("replay", self._diagnose)
        self.get_logger().info(
            f"replaying {self.path}: {len(self.pubs)} topics at {self.config.rate:g}x"
            + (", looping" if self.config.loop else "") + f", starting in {delay:g} s")
        self._thread.start()

    def _publish(self, topic: str, data: bytes) -> None:
        self.pubs[topic].publish(data)

    def _on_time(self, t_ns: int) -> None:
        # Clocks only go forward: a loop starts the bag's time again, so /clock holds until it passes.
        if self._clock_ns is not None and t_ns < self._clock_ns + 25_000_000:
            return
        self._clock_ns = t_ns
        msg = self._clock_msg()
        msg.clock.sec, msg.clock.nanosec = divmod(int(t_ns), 1_000_000_000)
        self._clock_pub.publish(msg)

    def _subscribed(self) -> bool:
        pubs = [*self.pubs.values(), *([self._clock_pub] if self._clock_pub is not None else [])]
        return all(pub.get_subscription_count() >= self.wait_for_subscribers for pub in pubs)

    def _play(self, delay: float) -> None:
        if self.wait_for_subscribers and not self._subscribed():
            self.get_logger().info(f"waiting for {self.wait_for_subscribers} subscriber(s) on every replayed topic")
            while not self._subscribed():
                if self._stop.wait(0.05):
                    return
        if self._stop.wait(delay):
            return
        try:
            self.stats = replay_bag(self.path, self._publish, self.config, stop=self._stop,
                                    on_time=self._on_time if self._clock_pub is not None else None)
        except CalibError as exc:
            self.error = str(exc)
            self.exit_code = exc.exit_code
            self.get_logger().error(self.error)
        else:
            s = self.stats
            if not s.stopped:
                self.get_logger().info(
                    f"replayed {s.messages} messages ({s.bag_span_s:.3f} s of bag) in {s.wall_s:.3f} s; "
                    f"max lag {s.max_lag_s * 1e3:.1f} ms"
                    + ("" if self.exit_at_end else "; latched topics stay up until stopped"))
        if self.exit_at_end and not self._stop.is_set():
            rclpy.try_shutdown(context=self.context)

    def _diagnose(self):
        values = {"bag": str(self.path), "rate": self.config.rate, "loop": self.config.loop}
        if self.error:
            return ERROR, self.error, values
        if self.stats is None:
            return OK, "replaying", values
        values.update(messages=self.stats.messages, wall_s=f"{self.stats.wall_s:.2f}",
                      max_lag_ms=f"{self.stats.max_lag_s * 1e3:.1f}")
        if self.recovered:
            return WARN, f"replayed; {self.recovered}", values
        return OK, "replayed", values

    def shutdown(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)


ALWAYS_LATCHED = frozenset({JOINT_SETS, CAMPAIGN})


def main(args: list[str] | None = None) -> int:
    from rclpy.impl.implementation_singleton import rclpy_implementation
    RCLError = rclpy_implementation.RCLError
    argv = list(args if args is not None else sys.argv)
    try:
        BagReplay.CLI = parse_cli(argv)
    except SystemExit as exc:         # argparse: --help, or a usage error (already printed)
        return int(exc.code or 0)
    except RCLError:                  # unparsable ROS arguments: run() says so, in one line, at rclpy.init
        pass
    except rclpy_implementation.UnknownROSArgsError as exc:     # e.g. the bag given after --ros-args
        print(f"[bag_replay] fatal: not ROS arguments: {exc} (give the bag before --ros-args, or -p bag:=...)",
              file=sys.stderr)
        return 2
    code = run(BagReplay, argv)
    return code


if __name__ == "__main__":
    sys.exit(main())
