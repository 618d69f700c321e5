"""Helpers for tests over real rclpy: an isolated ROS environment, node processes that are always reaped.

Every test gets its own random ROS_DOMAIN_ID, localhost-only discovery and a
ROS_LOG_DIR in its temp dir; one rclpy Context per test, always shut down.
"""

from __future__ import annotations

import os
import subprocess
import time
from contextlib import contextmanager
from pathlib import Path

import pytest

rclpy = pytest.importorskip("rclpy")
from rclpy.executors import SingleThreadedExecutor  # noqa: E402

from dual_psd_calib.cli.graph import Graph, private_ros_env  # noqa: E402


def ros_env(tmp_path: Path) -> dict:
    env = private_ros_env(tmp_path / "ros_log")
    env["HOME"] = os.environ.get("HOME") or str(tmp_path)
    return env


class NodeProcesses:
    """Node processes of a test, on a :class:`~dual_psd_calib.cli.graph.Graph` (the one the demo uses).

    ``start(module, *ros_args, name=...)``; ``stop(p)`` sends SIGINT, then SIGKILL after a grace period,
    and reaps; ``stop_all()`` does that to every process at once. ``procs``: (name, process, log) in
    start order.
    """

    def __init__(self, env: dict, tmp_path: Path):
        self.env = env
        self.tmp = tmp_path
        self.graph = Graph(tmp_path, env)
        self.procs: list[tuple[str, subprocess.Popen, Path]] = []

    def start(self, module: str, *ros_args: str, name: str | None = None) -> subprocess.Popen:
        name = name or module.rsplit(".", 1)[-1]
        if name in self.graph.procs:                 # the same node twice: one log (and exit code) each
            name = f"{name}_{sum(n.startswith(name) for n, _, _ in self.procs) + 1}"
        p = self.graph.start(module, args=ros_args, name=name)
        self.procs.append((name, p, self.graph.log_path(name)))
        return p

    def log(self, name: str) -> str:
        for n, _, log in self.procs:
            if n == name:
                return log.read_text()
        raise KeyError(name)

    def stop(self, p: subprocess.Popen, timeout: float = 10.0) -> int:
        return self.graph.stop_one(p, timeout)

    def stop_all(self) -> dict[str, int]:
        return self.graph.stop(grace_s=10.0)


# The parameter services of every node: asking them again changes nothing (see call).
_PARAMETER_SERVICES = ("SetParameters", "GetParameters", "DescribeParameters", "ListParameters",
                       "GetParameterTypes", "SetParametersAtomically")


@pytest.fixture
def ros(tmp_path, monkeypatch):
    """An isolated ROS environment, a Context + node for the test, and a process starter.

    Yields an object with .env, .node, .executor, .procs, .spin_until(pred, timeout).
    """
    env = ros_env(tmp_path)
    for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_LOG_DIR", "HOME"):
        monkeypatch.setenv(k, env[k])
    context = rclpy.context.Context()
    rclpy.init(context=context, domain_id=int(env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("test_client", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    procs = NodeProcesses(env, tmp_path)

    class R:
        pass

    r = R()
    r.env, r.node, r.executor, r.procs, r.context, r.tmp = env, node, executor, procs, context, tmp_path

    def spin_until(pred, timeout: float = 10.0, step: float = 0.02) -> bool:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            executor.spin_once(timeout_sec=step)
            if pred():
                return True
        return bool(pred())

    def call(client, request, timeout: float = 30.0):
        assert client.wait_for_service(timeout_sec=timeout), f"service {client.srv_name} not available"
        # rmw_fastrtps drops a response whose client it has not matched yet ("failed to send response
        # (timeout): client will not receive response", ros2/ros2#1253, rmw_fastrtps#842): a service can
        # be available before its response reaches us, and the first answer is lost. A parameter service
        # is asked again after 5 s without an answer (setting or reading a parameter twice is the same);
        # any other request once, as the test would make it.
        idempotent = type(request).__name__.split("_")[0] in _PARAMETER_SERVICES
        end = time.monotonic() + timeout
        while True:
            fut = client.call_async(request)
            left = end - time.monotonic()
            if spin_until(fut.done, min(left, 5.0) if idempotent else left) or time.monotonic() >= end \
                    or not idempotent:
                break
            client.remove_pending_request(fut)
        assert fut.done(), f"service {client.srv_name} did not answer in {timeout} s"
        return fut.result()

    r.spin_until = spin_until
    r.call = call
    try:
        yield r
    finally:
        codes = procs.stop_all()
        executor.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=context)
        r.exit_codes = codes


def wait_aimer_hears_its_streams(ros, timeout: float = 60.0) -> None:
    """Wait for a new report of the aimer's own diagnostics saying its joint states and spots (NaN ones
    too) are fresh: discovery done on its side, not only on the test's. On a loaded machine the aimer
    can hear the PSD driver seconds after the test does, and an aim called meanwhile is refused
    (no_spots), as it should be."""
    from diagnostic_msgs.msg import DiagnosticArray

    from dual_psd_calib.cli.demo import AIMER_STATUS, aimer_hears_its_streams
    seen: dict = {}

    def diag(msg):
        for st in msg.status:
            if st.name == AIMER_STATUS:
                seen.update({v.key: v.value for v in st.values})
    sub = ros.node.create_subscription(DiagnosticArray, "/diagnostics", diag, 50)
    try:
        assert ros.spin_until(lambda: aimer_hears_its_streams(seen), timeout), seen
    finally:
        ros.node.destroy_subscription(sub)


@contextmanager
def timeout_guard(seconds: float):
    start = time.monotonic()
    yield
    assert time.monotonic() - start < seconds
