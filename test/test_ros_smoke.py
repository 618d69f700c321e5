"""The ROS test harness itself (an isolated domain, a Context per test, processes reaped), and the guard
every node's callbacks go through."""

import time

import pytest


def test_context_and_node(ros):
    assert ros.node.get_name() == "test_client"
    assert 0 <= int(ros.env["ROS_DOMAIN_ID"]) <= 232
    assert ros.env["ROS_AUTOMATIC_DISCOVERY_RANGE"] == "LOCALHOST"


def test_a_failing_callback_drops_its_message_and_is_counted(ros):
    """common.CalibNode: an exception in a subscription callback never kills the node; diagnostics count it."""
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from std_msgs.msg import String

    from dual_psd_calib.nodes.common import OK, CalibNode, Diagnostics

    class Fragile(CalibNode):
        def __init__(self):
            super().__init__("fragile", context=ros.context)
            self.got = []
            self.create_subscription(String, "/fragile/in", self._on, 10)
            Diagnostics(self, period_s=0.2).add("state", lambda: (OK, "fine", {}))

        def _on(self, msg):
            if msg.data == "bad":
                raise IndexError("list index out of range")
            self.got.append(msg.data)

    node = Fragile()
    ex = SingleThreadedExecutor(context=ros.context)
    ex.add_node(node)
    ex.add_node(ros.node)
    diags = []
    ros.node.create_subscription(DiagnosticArray, "/diagnostics", diags.append, 10)
    pub = ros.node.create_publisher(String, "/fragile/in", 10)
    try:
        end = time.monotonic() + 10
        while pub.get_subscription_count() == 0 and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        for text in ("good", "bad", "bad", "after"):
            pub.publish(String(data=text))
        end = time.monotonic() + 10
        while "after" not in node.got and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        assert node.got == ["good", "after"]                      # the bad ones dropped, the node alive
        assert node.callback_errors == {"/fragile/in": 2} and "IndexError" in node.last_callback_error
        diags.clear()
        end = time.monotonic() + 5
        while not diags and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        values = {v.key: v.value for v in diags[-1].status[0].values}
        assert values["callback errors (messages dropped)"] == "2"
    finally:
        ex.remove_node(ros.node)
        ex.shutdown()
        node.destroy_node()


def test_domain_range_from_the_environment(monkeypatch):
    from dual_psd_calib.cli.graph import DOMAIN_RANGE_ENV, pick_domain_id
    monkeypatch.setenv(DOMAIN_RANGE_ENV, "31-33")
    assert {pick_domain_id() for _ in range(200)} == {31, 32, 33}
    monkeypatch.setenv(DOMAIN_RANGE_ENV, "7-7")
    assert pick_domain_id() == 7
    for bad in ("31", "a-b", "50-40", "200-300"):
        monkeypatch.setenv(DOMAIN_RANGE_ENV, bad)
        with pytest.raises(ValueError, match=DOMAIN_RANGE_ENV):
            pick_domain_id()
    monkeypatch.delenv(DOMAIN_RANGE_ENV)
    assert 1 <= pick_domain_id() <= 100


def test_a_global_node_rename_keeps_the_helper_nodes_apart(ros, tmp_path):
    """`ros2 run ... -r __node:=x` renames every node of the process, helpers too, unless they say otherwise:
    two nodes of one name shared a rosout publisher and the aimer aborted at shutdown (exit -6)."""
    ros.procs.start("aimer", "-r", "__node:=cell_aimer", name="aimer")
    ros.procs.start("calibration_service", "-r", "__node:=cell_calib", "-p", f"output_dir:={tmp_path / 'out'}",
                    name="calibration_service")
    want = {"cell_aimer", "cell_calib", "_cell_calib_view"}
    assert ros.spin_until(lambda: want <= set(ros.node.get_node_names()), 30.0), ros.node.get_node_names()
    # The aimer is one node (the graph lists hidden '_' names too): its streams and services are on it.
    assert not [n for n in ros.node.get_node_names() if "aimer" in n and n != "cell_aimer"], ros.node.get_node_names()
    assert ros.procs.stop_all() == {"aimer": 0, "calibration_service": 0}
    for name in ("aimer", "calibration_service"):
        assert "already registered" not in ros.procs.log(name), ros.procs.log(name)


def test_aimer_serves_its_quick_services_while_an_aim_blocks_and_a_fault_in_one_answers_internal(ros):
    """The aimer is one node on one single-threaded executor: an aim's work runs on a worker thread that the
    aim's (coroutine) service callback awaits, so cancel and a second aim answer while it blocks; a fault
    nobody foresaw in it is one '[internal]' line, and the node goes on."""
    import threading

    from std_srvs.srv import Trigger

    from dual_psd_calib.nodes.aimer import AimerNode

    aimer = AimerNode(context=ros.context)
    release = threading.Event()

    def stuck_core():
        assert release.wait(30.0)
        raise ValueError("boom")

    aimer._core = stuck_core
    ros.executor.add_node(aimer)
    try:
        aim = ros.node.create_client(Trigger, "/aimer/aim")
        cancel = ros.node.create_client(Trigger, "/aimer/cancel")
        assert aim.wait_for_service(timeout_sec=10.0)
        first = aim.call_async(Trigger.Request())
        assert ros.spin_until(lambda: aimer.state == "aim", 10.0)
        busy = ros.call(aim, Trigger.Request(), 10.0)
        assert not busy.success and busy.message.startswith("[busy] "), busy.message
        res = ros.call(cancel, Trigger.Request(), 10.0)
        assert res.success and "cancelling the aim" in res.message, res.message
        assert not first.done()
        release.set()
        assert ros.spin_until(first.done, 10.0)
        out = first.result()
        assert not out.success and out.message.startswith("[internal] aim failed: internal error"), out.message
        assert "ValueError: boom" in out.message
        # Idle again: nothing to cancel.
        res = ros.call(cancel, Trigger.Request(), 10.0)
        assert not res.success and res.message.startswith("[idle] "), res.message
    finally:
        release.set()
        ros.executor.remove_node(aimer)
        aimer.shutdown()
        aimer.destroy_node()


def test_call_asks_a_parameter_service_again_when_its_answer_is_lost_and_nothing_else(ros):
    """rostest's call: a parameter service that has not answered in 5 s (rmw_fastrtps can drop the first
    response of a client it has not matched yet) is asked again, and the answer to that is returned; a
    Trigger is asked once, however long it takes."""
    import threading

    import rclpy
    from rcl_interfaces.msg import SetParametersResult
    from rcl_interfaces.srv import SetParameters
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    server = rclpy.create_node("slow_server", context=ros.context, start_parameter_services=False)
    asked = {"set": 0, "trigger": 0}

    def on_set(request, response):
        asked["set"] += 1
        if asked["set"] == 1:
            time.sleep(5.5)                  # the first answer comes too late: as good as lost
        response.results = [SetParametersResult(successful=True, reason=f"answer {asked['set']}")]
        return response

    def on_trigger(request, response):
        asked["trigger"] += 1
        time.sleep(5.5)
        response.success, response.message = True, "once"
        return response

    server.create_service(SetParameters, "/slow_server/set_parameters", on_set)
    server.create_service(Trigger, "/slow_server/trigger", on_trigger)
    ex = SingleThreadedExecutor(context=ros.context)
    ex.add_node(server)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    try:
        r = ros.call(ros.node.create_client(SetParameters, "/slow_server/set_parameters"), SetParameters.Request())
        assert r.results[0].reason == "answer 2" and asked["set"] == 2
        r = ros.call(ros.node.create_client(Trigger, "/slow_server/trigger"), Trigger.Request())
        assert r.message == "once" and asked["trigger"] == 1
    finally:
        ex.shutdown()
        spinner.join(timeout=10)
        server.destroy_node()


def test_an_rclpy_error_while_the_context_goes_down_is_the_end_of_the_spin_not_a_fault(monkeypatch):
    """common.run's judgement of a RuntimeError out of the executor: a context that goes down within the
    grace (a signal's shutdown racing the read; seen once in a fresh-clone run: sim_robot exit 1 with
    "Unable to convert call argument '0'") is the end of the spin; one that stays up is a fault."""
    from dual_psd_calib.nodes import common

    calls = []

    def going_down():
        calls.append(1)
        return len(calls) < 5                  # down after a few polls (some 40 ms)

    monkeypatch.setattr(common.rclpy, "ok", going_down)
    assert not common._stays_running(0.5)
    monkeypatch.setattr(common.rclpy, "ok", lambda: True)
    t = time.monotonic()
    assert common._stays_running(0.2)
    assert time.monotonic() - t >= 0.2
