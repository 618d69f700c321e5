"""Benchmarks of the node graph (part of `make bench`): servo, PSD driver rate and latency, the demo."""

from __future__ import annotations

import statistics
import time

import numpy as np

from dual_psd_calib.cli.demo import ros_client

# The spot rate of the graph benches (the demo's; psd_driver's own default is 500 Hz).
PSD_RATE_HZ = 250.0


def _spin_for(ex, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        ex.spin_once(timeout_sec=0.01)


def psd_rate_and_latency(rate_hz: float, seconds: float = 5.0) -> dict:
    """psd_driver in sim mode publishing at rate_hz; a subscriber in another process measures."""
    from geometry_msgs.msg import PointStamped

    from dual_psd_calib.cli.graph import Graph
    from dual_psd_calib.nodes.common import STREAM
    graph = Graph.create()
    graph.start("sim_robot", {"rate_hz": 250.0})
    graph.start("psd_driver", {"rate_hz": float(rate_hz)})
    rclpy, ctx, node, ex = ros_client(graph)
    rx = []
    try:
        node.create_subscription(PointStamped, "/psd1/spot",
                                 lambda m: rx.append((time.time_ns(),
                                                      m.header.stamp.sec * 10 ** 9 + m.header.stamp.nanosec,
                                                      np.isfinite(m.point.x))), STREAM)
        t_end = time.monotonic() + 30
        while not (rx and rx[-1][2]) and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        rx.clear()
        _spin_for(ex, seconds)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        graph.stop()
    lat = np.array([(r - s) * 1e-6 for r, s, _ in rx])
    span = (rx[-1][1] - rx[0][1]) * 1e-9 if len(rx) > 1 else float("nan")
    return {"requested_hz": rate_hz, "achieved_hz": (len(rx) - 1) / span if span else float("nan"),
            "ratio": ((len(rx) - 1) / span) / rate_hz if span else float("nan"),
            "latency_ms_median": float(np.median(lat)), "latency_ms_p99": float(np.percentile(lat, 99)),
            "samples": len(rx)}


def aim_over_ros(repeats: int = 3) -> dict:
    """/aimer/aim from the operator's start pose, over topics, with sim_robot and psd_driver."""
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from dual_psd_calib.cli.graph import Graph
    from dual_psd_calib.sim.simcell import load_cell
    cell = load_cell()
    graph = Graph.create()
    graph.start("sim_robot", {"max_acceleration_rad_s2": 60.0, "encoder_noise_rad": 2e-6})
    graph.start("psd_driver", {"rate_hz": PSD_RATE_HZ})
    graph.start("aimer", {})
    rclpy, ctx, node, ex = ros_client(graph)
    out = []
    try:
        cli = node.create_client(Trigger, "/aimer/aim")
        cmd = node.create_publisher(Float64MultiArray, "/forward_position_controller/commands", 10)
        t_end = time.monotonic() + 30
        while not cli.service_is_ready() and time.monotonic() < t_end:
            ex.spin_once(timeout_sec=0.05)
        _spin_for(ex, 3.0)
        start = cell.start_pose(cell.placements[0])
        for _ in range(repeats):
            cmd.publish(Float64MultiArray(data=[float(v) for v in start]))
            _spin_for(ex, 1.5)
            t = time.monotonic()
            fut = cli.call_async(Trigger.Request())
            while not fut.done() and time.monotonic() - t < 60:
                ex.spin_once(timeout_sec=0.01)
            res = fut.result()
            if res is None or not res.success:
                out.append({"ok": False, "message": None if res is None else res.message})
                continue
            out.append({"ok": True, "seconds": time.monotonic() - t,
                        "iterations": int(res.message.split("aimed in ")[1].split(" ")[0])})
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        graph.stop()
    ok = [r for r in out if r["ok"]]
    return {"aims": out, "seconds_median": statistics.median(r["seconds"] for r in ok) if ok else None,
            "iterations_max": max(r["iterations"] for r in ok) if ok else None}


def aim_offline(repeats: int = 20) -> dict:
    """The same servo without ROS: an instant robot and the true optics (the algorithm's own cost)."""
    from dual_psd_calib.core.aiming import AimConfig, Aimer
    from dual_psd_calib.core.kinematics import beam
    from dual_psd_calib.core.optics import spots
    from dual_psd_calib.sim.simcell import load_cell
    cell = load_cell()
    its, times = [], []
    rng = np.random.default_rng(0)
    for k in range(repeats):
        pl = cell.placements[k % len(cell.placements)]
        dev = cell.placed_device(pl)
        state = {"q": cell.start_pose(pl) + rng.normal(0, 2e-4, 6)}

        def move(q, state=state):
            state["q"] = np.array(q)

        def measure(state=state, dev=dev):
            o, d = beam(cell.model, state["q"], cell.offsets_rad, cell.mount)
            return spots(dev, o[None], d[None]).vector[0] + rng.normal(0, 0.6e-6, 4)

        t = time.perf_counter()
        rep = Aimer(cell.model, AimConfig(), move, measure, state["q"]).aim()
        times.append(time.perf_counter() - t)
        its.append(rep.iterations)
    return {"iterations_median": float(np.median(its)), "iterations_max": int(max(its)),
            "ms_median": 1e3 * float(np.median(times))}


def demo_wall() -> dict:
    from dual_psd_calib.cli.demo import run_demo
    from dual_psd_calib.sim.simcell import load_cell
    doc = run_demo(load_cell(), say=lambda _m: None)
    return {"wall_s": doc["wall_s"], "max_abs_error_deg": max(abs(v) for v in doc["errors_deg"].values()),
            "std_over_crlb": {j: doc["result"]["std_deg"][j] / doc["predicted_std_deg"][j] for j in doc["errors_deg"]}}


def _timed_trigger(node, ex, service: str, limit_s: float = 900.0):
    """Call a Trigger service once it is up (and the graph has settled 3 s): (answer or None, wall time)."""
    from std_srvs.srv import Trigger
    cli = node.create_client(Trigger, service)
    t_end = time.monotonic() + 30
    while not cli.service_is_ready() and time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.05)
    _spin_for(ex, 3.0)
    t = time.monotonic()
    fut = cli.call_async(Trigger.Request())
    while not fut.done() and time.monotonic() - t < limit_s:
        ex.spin_once(timeout_sec=0.01)
    return fut.result(), time.monotonic() - t


# The time model of a real arm (campaign_over_ros): each move costs its planned motion time (the aimer's
# JointMove under its limits), the servo's settling after the stop and one settled measurement; each recorded
# pose the aimer's record_settle_s more. Settling: sim_robot's settle_time_s (0.2 s, a realistic servo);
# measuring: 4 blocks of spot_samples pairs at the PSD's 250 Hz (the settler near the centre).
BENCH_SETTLE_S = 0.2
BENCH_SPOT_SAMPLES = 5
BENCH_RECORD_SETTLE_S = 0.22
BENCH_MEASURE_S = 4 * BENCH_SPOT_SAMPLES / 250.0


def real_arm_estimate_s(moves: int, motion_s: float, recorded: int) -> float:
    """Seconds on a real arm: planned motion + moves x (settle + measure) + recorded x record_settle_s."""
    return motion_s + moves * (BENCH_SETTLE_S + BENCH_MEASURE_S) + recorded * BENCH_RECORD_SETTLE_S


def _jog(node, ex, cmd, state, q_goal, limits):
    """Stream limited set points to q_goal (sim_robot is strict), as an operator's jog; wait until still there."""
    from std_msgs.msg import Float64MultiArray

    from dual_psd_calib.core.motion import CommandStreamer, JointMove
    streamer = CommandStreamer(JointMove.plan(state["q"], q_goal, limits), limits, 1.0 / 250)
    hold = 2
    tick = time.monotonic()
    while not streamer.done or hold:
        hold -= streamer.done
        cmd.publish(Float64MultiArray(data=[float(v) for v in streamer.next(state["q"])]))
        tick += 1.0 / 250
        while time.monotonic() < tick:
            ex.spin_once(timeout_sec=0.001)
    t_end = time.monotonic() + 60
    while time.monotonic() < t_end and not (np.max(np.abs(state["q"] - q_goal)) < 2e-4
                                            and np.max(np.abs(state["qd"])) < 1e-3):
        ex.spin_once(timeout_sec=0.01)


def campaign_over_ros(velocity_scale: float, predict: bool = True, placements: int = 3) -> dict:
    """The default campaign over ROS at each placement in turn (psd_driver's placement switched, the recorder's
    next placement, the arm jogged to the placement's start pose, then /aimer/run_campaign): sim_robot strict at
    its default settle_time_s, psd_driver, recorder, aimer at velocity_scale with predict_moves. Per placement:
    wall time, moves, probes, servo iterations, predicted moves, planned motion time and the real-arm estimate;
    then the largest command step and the strict driver's rejections."""
    import re

    from diagnostic_msgs.msg import DiagnosticArray
    from rcl_interfaces.msg import Parameter as ParamMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from std_srvs.srv import Trigger

    from dual_psd_calib.cli.graph import Graph
    from dual_psd_calib.core.motion import LEAD_PERIODS, MotionLimits
    from dual_psd_calib.sim.simcell import load_cell
    cell = load_cell()
    vmax = float(np.max(cell.model.max_velocity_rad_s)) * velocity_scale
    graph = Graph.create()
    graph.start("sim_robot", {"max_acceleration_rad_s2": 60.0, "encoder_noise_rad": 2e-6,
                              "settle_time_s": BENCH_SETTLE_S,
                              "max_command_step_rad": (LEAD_PERIODS + 2) * vmax / 250.0 + 2e-3})
    graph.start("psd_driver", {"rate_hz": PSD_RATE_HZ})
    graph.start("recorder", {"output_dir": str(graph.workdir / "bags"), "still_tolerance_rad": 4e-5,
                             "settle_window_s": 0.2})
    graph.start("aimer", {"velocity_scale": velocity_scale, "acceleration_scale": 1.0,
                          "spot_samples": BENCH_SPOT_SAMPLES, "record_settle_s": BENCH_RECORD_SETTLE_S,
                          "drift_limit_m": 2e-3, "max_iterations": 20, "move_timeout_s": 60.0,
                          "predict_moves": bool(predict)})
    rclpy, ctx, node, ex = ros_client(graph)
    diag, state, busy_rates = {}, {"q": None, "qd": None}, []

    def on_diag(msg):
        for st in msg.status:
            diag[st.name] = {v.key: v.value for v in st.values}
            aim = diag.get("aimer: servo", {})
            if st.name == "aimer: servo" and aim.get("state", "idle") != "idle" and "spot_pairs_per_s" in aim:
                busy_rates.append(float(aim["spot_pairs_per_s"]))      # what the aimer takes in while it works

    def on_joints(m):
        state.update(q=np.array(m.position), qd=np.array(m.velocity))

    rows, failed = [], None
    try:
        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
        node.create_subscription(JointState, "/joint_states", on_joints, 10)
        cmd = node.create_publisher(Float64MultiArray, "/forward_position_controller/commands", 10)
        set_placement = node.create_client(SetParameters, "/psd_driver/set_parameters")
        next_placement = node.create_client(Trigger, "/recorder/next_placement")
        # The jog at the campaign's speed: the strict driver's step limit is set for it.
        jog_limits = MotionLimits.from_model(cell.model, velocity_scale, 1.0)

        def rejected_now():
            """The strict driver's count of rejected set points, from a diagnostics message after now."""
            diag.pop("sim_robot: robot", None)
            t_end = time.monotonic() + 5.0
            while "sim_robot: robot" not in diag and time.monotonic() < t_end:
                ex.spin_once(timeout_sec=0.05)
            return int(diag.get("sim_robot: robot", {}).get("commands too far from the arm", "-1"))
        for k, pl in enumerate(cell.placements[:placements]):
            if k:
                req = SetParameters.Request(parameters=[ParamMsg(name="placement", value=ParameterValue(
                    type=ParameterType.PARAMETER_STRING, string_value=pl.label))])
                for cli, r in ((set_placement, req), (next_placement, Trigger.Request())):
                    fut = cli.call_async(r)
                    while not fut.done():
                        ex.spin_once(timeout_sec=0.01)
                _jog(node, ex, cmd, state, cell.start_pose(pl, near=state["q"]), jog_limits)
            before = rejected_now()
            res, wall = _timed_trigger(node, ex, "/aimer/run_campaign")
            after = rejected_now()
            if res is None or not res.success:
                failed = f"placement {pl.label}: {None if res is None else res.message}"
                break
            m = re.search(r"(\d+) of (\d+) poses recorded.*\((\d+) moves, (\d+) probe, (\d+) servo iterations, "
                          r"(\d+) predicted moves, planned motion ([\d.]+) s\)", res.message)
            recorded, moves, probes, its, predicted, motion = (int(m.group(1)), int(m.group(3)), int(m.group(4)),
                                                               int(m.group(5)), int(m.group(6)), float(m.group(7)))
            rows.append({"placement": pl.label, "wall_s": wall, "recorded": recorded, "moves": moves,
                         "probes": probes, "servo_iterations": its, "predicted_moves": predicted,
                         "planned_motion_s": motion, "rejected_during_campaign": after - before,
                         "real_arm_estimate_s": real_arm_estimate_s(moves, motion, recorded)})
        _spin_for(ex, 2.2)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        graph.stop()
    aim, sim = diag.get("aimer: servo", {}), diag.get("sim_robot: robot", {})
    out = {"velocity_scale": velocity_scale, "predict_moves": bool(predict), "ok": failed is None and bool(rows),
           "message": failed, "placements": rows,
           "largest_command_step_rad": float(aim.get("largest_command_step_rad", "nan")),
           "one_period_at_scale_rad": vmax / 250.0,
           "rejected_by_strict_driver": int(sim.get("commands too far from the arm", "-1")),
           "aimer_spot_pairs_per_s_while_busy": {
               "median": statistics.median(busy_rates) if busy_rates else None,
               "min": min(busy_rates) if busy_rates else None, "n": len(busy_rates), "published_hz": PSD_RATE_HZ},
           "time_model": {"settle_s": BENCH_SETTLE_S, "measure_s": BENCH_MEASURE_S,
                          "record_s": BENCH_RECORD_SETTLE_S}}
    if rows:
        n = sum(r["recorded"] for r in rows)
        out.update(recorded=n, moves=sum(r["moves"] for r in rows), wall_s=sum(r["wall_s"] for r in rows),
                   moves_per_pose=sum(r["moves"] for r in rows) / n,
                   servo_iterations=sum(r["servo_iterations"] for r in rows),
                   real_arm_estimate_s=sum(r["real_arm_estimate_s"] for r in rows))
    return out


def acquire_offline(n: int = 60) -> dict:
    """Moves to acquire from random rough poses (beam <= 29 mm from PSD1, <= 2.9 deg off the line), no ROS."""
    from dual_psd_calib.core.aiming import AimConfig, Aimer
    from dual_psd_calib.core.kinematics import beam
    from dual_psd_calib.core.optics import spots
    from dual_psd_calib.errors import CalibError
    from dual_psd_calib.sim.simcell import load_cell
    cell = load_cell()
    rng = np.random.default_rng(11)
    moves, found = [], 0
    for i in range(n):
        pl = cell.placements[i % len(cell.placements)]
        dev = cell.placed_device(pl)
        q0 = cell.rough_pose(pl, np.sqrt(rng.uniform()) * 0.029, rng.uniform(0, np.radians(2.9)),
                             rng.uniform(0, 2 * np.pi))
        state = {"q": q0}

        def move(q, state=state):
            state["q"] = np.array(q)

        def measure(state=state, dev=dev):
            o, d = beam(cell.model, state["q"], cell.offsets_rad, cell.mount)
            return spots(dev, o[None], d[None]).vector[0] + rng.normal(0, 0.6e-6, 4)

        try:
            rep = Aimer(cell.model, AimConfig(), move, measure, q0).acquire()
        except CalibError:                     # counted as not found
            continue
        found += 1
        moves.append(rep.moves)
    return {"n": n, "found": found, "moves_median": float(np.median(moves)), "moves_max": int(max(moves))}


def acquire_over_ros(velocity_scale: float = 0.1, cases=((0, 0.02, 2.0), (1, 0.013, 1.1), (2, 0.028, 2.6))) -> dict:
    """/aimer/acquire from rough poses over ROS at velocity_scale: search moves and wall time to aimed."""
    import re

    from dual_psd_calib.cli.graph import Graph
    from dual_psd_calib.sim.simcell import load_cell
    cell = load_cell()
    runs = []
    for k, offset, tilt_deg in cases:
        pl = cell.placements[k]
        q0 = cell.rough_pose(pl, offset, np.radians(tilt_deg), 0.9 * k)
        graph = Graph.create()
        graph.start("sim_robot", {"initial_positions": [float(v) for v in q0], "max_acceleration_rad_s2": 60.0,
                                  "encoder_noise_rad": 2e-6})
        graph.start("psd_driver", {"placement": pl.label, "rate_hz": 250.0})
        graph.start("aimer", {"velocity_scale": velocity_scale, "acceleration_scale": 1.0, "spot_samples": 5,
                              "move_timeout_s": 60.0})
        rclpy, ctx, node, ex = ros_client(graph)
        try:
            res, wall = _timed_trigger(node, ex, "/aimer/acquire")
        finally:
            ex.shutdown()
            node.destroy_node()
            rclpy.try_shutdown(context=ctx)
            graph.stop()
        m = re.search(r"acquired in (\d+) moves.*\((\d+) moves, (\d+) probe\)", res.message if res else "")
        runs.append({"placement": pl.label, "offset_mm": offset * 1e3, "tilt_deg": tilt_deg,
                     "ok": bool(res and res.success and m), "wall_s": wall,
                     "search_moves": int(m.group(1)) if m else None, "moves": int(m.group(2)) if m else None,
                     "message": None if res is None else res.message})
    ok = [r for r in runs if r["ok"]]
    return {"velocity_scale": velocity_scale, "runs": runs,
            "wall_s_median": float(np.median([r["wall_s"] for r in ok])) if ok else None,
            "wall_s_max": max(r["wall_s"] for r in ok) if ok else None,
            "moves_median": float(np.median([r["moves"] for r in ok])) if ok else None,
            "moves_max": max(r["moves"] for r in ok) if ok else None}
