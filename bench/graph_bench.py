"""Benchmarks of the node graph (part of `make bench`): servo, PSD driver rate and latency, the demo."""

from __future__ import annotations

import statistics
import time

import numpy as np

from dual_psd_calib.cli.demo import ros_client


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
    graph.start("psd_driver", {"rate_hz": 250.0})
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


def campaign_over_ros(velocity_scale: float, placement: int = 0) -> dict:
    """One placement's default campaign over ROS: sim_robot (strict, rated speeds x velocity_scale) + psd_driver
    + recorder + aimer at the same velocity_scale. Wall time, moves per recorded pose, largest command step."""
    import re

    from diagnostic_msgs.msg import DiagnosticArray

    from dual_psd_calib.cli.graph import Graph
    from dual_psd_calib.core.motion import LEAD_PERIODS
    from dual_psd_calib.sim.simcell import load_cell
    cell = load_cell()
    pl = cell.placements[placement]
    vmax = float(np.max(cell.model.max_velocity_rad_s)) * velocity_scale
    graph = Graph.create()
    graph.start("sim_robot", {"initial_placement": pl.label, "max_acceleration_rad_s2": 60.0, "encoder_noise_rad": 2e-6,
                              "max_command_step_rad": (LEAD_PERIODS + 2) * vmax / 250.0 + 2e-3})
    graph.start("psd_driver", {"placement": pl.label, "rate_hz": 250.0})
    graph.start("recorder", {"output_dir": str(graph.workdir / "bags"), "still_tolerance_rad": 4e-5,
                             "settle_window_s": 0.2})
    graph.start("aimer", {"velocity_scale": velocity_scale, "acceleration_scale": 1.0, "spot_samples": 5,
                          "record_settle_s": 0.22, "drift_limit_m": 2e-3, "max_iterations": 20,
                          "move_timeout_s": 60.0})
    rclpy, ctx, node, ex = ros_client(graph)
    diag = {}

    def on_diag(msg):
        for st in msg.status:
            diag[st.name] = {v.key: v.value for v in st.values}
    try:
        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
        res, wall = _timed_trigger(node, ex, "/aimer/run_campaign")
        _spin_for(ex, 2.2)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        graph.stop()
    if res is None or not res.success:
        return {"velocity_scale": velocity_scale, "ok": False, "message": None if res is None else res.message}
    m = re.search(r"(\d+) of (\d+) poses recorded.*\((\d+) moves, (\d+) probe\)", res.message)
    recorded, moves = int(m.group(1)), int(m.group(3))
    aim, sim = diag.get("aimer: servo", {}), diag.get("sim_robot: robot", {})
    return {"velocity_scale": velocity_scale, "ok": True, "wall_s": wall, "recorded": recorded, "moves": moves,
            "moves_per_pose": moves / recorded,
            "largest_command_step_rad": float(aim.get("largest_command_step_rad", "nan")),
            "one_period_at_scale_rad": vmax / 250.0,
            "rejected_by_strict_driver": int(sim.get("commands too far from the arm", "-1"))}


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
