"""``dual-psd-calib demo``: the simulated cell end to end, every node its own process.

For each device placement of the cell: the device is (virtually) moved, the
robot jogged to a rough start pose (the aimer acquires the device from
there) or the operator's start pose near the line, ``/aimer/run_campaign`` walks the
pose design and records every aimed joint set; then ``/calibration/identify``
is called as a client would, and the identified offsets are compared with
the cell's hidden truth.
"""

from __future__ import annotations

import json
import time

import numpy as np

from ..core.design import predicted_std
from ..core.identification import IdentificationConfig
from ..core.jointsets import JointSets
from ..core.motion import CommandStreamer, JointMove, MotionLimits
from ..errors import CalibError, one_line
from ..sim.simcell import SimCell, load_cell
from .graph import Graph


class DemoError(CalibError):
    exit_code = 1


# The simulated arm moves at half its rated speeds (a real cell starts at the aimer's default, 0.1),
# and sim_robot runs strict, like a real driver: a set point farther than this from the arm is
# rejected. The aimer's stream leads the arm by at most 4 periods at the scaled speed (0.06 rad here).
DEMO_VELOCITY_SCALE = 0.5
DEMO_ACCELERATION_SCALE = 1.0
DEMO_MAX_COMMAND_STEP_RAD = 0.1
#: The aimer's status in /diagnostics (its node name and check).
AIMER_STATUS = "aimer: servo"


def aimer_hears_its_streams(values: dict) -> bool:
    """Whether the values of the aimer's status say its joint states and spots (NaN ones too) are fresh:
    discovery done on its side, not only on the caller's."""
    return all(float(values.get(k, "inf")) < 0.5 for k in ("spots_age_s", "joint_states_age_s"))


def ros_client(graph: Graph):
    """rclpy, a Context on the graph's domain, a client node and its executor."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    ctx = rclpy.context.Context()
    rclpy.init(context=ctx, domain_id=graph.domain_id)
    node = rclpy.create_node("demo_client", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    return rclpy, ctx, node, ex


class GraphClient:
    """A client node on a graph's domain whose every wait checks that no node died and the deadline holds."""

    def __init__(self, graph: Graph, deadline: float):
        self.graph = graph
        self.deadline = deadline
        self.rclpy, self.ctx, self.node, self.ex = ros_client(graph)

    def spin_until(self, pred, what: str, limit: float = float("inf")) -> None:
        end = min(self.deadline, time.monotonic() + limit)
        while not pred():
            dead = self.graph.dead()
            if dead:
                tail = " / ".join(x.strip() for x in self.graph.log_tail(dead[0], 3).splitlines() if x.strip())
                raise DemoError(one_line(f"node {dead[0]} exited (code {self.graph.procs[dead[0]].returncode}): "
                                         f"{tail or 'no output'}"))
            if time.monotonic() > end:
                raise DemoError(f"timed out waiting for {what}")
            self.ex.spin_once(timeout_sec=0.05)

    def call(self, srv_type, name: str, request, limit: float):
        """Call a service (waiting up to 30 s for it) and return its answer."""
        cli = self.node.create_client(srv_type, name)
        self.spin_until(cli.service_is_ready, f"service {name}", 30.0)
        fut = cli.call_async(request)
        self.spin_until(fut.done, f"the answer of {name}", limit)
        return fut.result()

    def close(self) -> None:
        self.ex.shutdown()
        self.node.destroy_node()
        self.rclpy.try_shutdown(context=self.ctx)


def run_demo(cell: SimCell, *, say=print, workdir=None, timeout_s: float = 600.0, psd: str = "sim",
             optimise_design: bool = False, rough_start: bool = True, model_scope: str = "offsets") -> dict:
    """Run the graph on ``cell`` and return the demo document (see the CLI's --json).

    ``psd``: ``sim`` (psd_driver's virtual device) or ``serial`` (fake_psd_device writing frames to a
    pty, psd_driver reading them in mode serial: the real driver in the loop). ``model_scope``: the
    calibration_service's; with ``full`` the document also holds what the offsets-only fit of the same
    joint sets would have reported (``offsets_only``).
    """
    from diagnostic_msgs.msg import DiagnosticArray
    from geometry_msgs.msg import PointStamped
    from rcl_interfaces.msg import Parameter as ParamMsg
    from rcl_interfaces.msg import ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray, String
    from std_srvs.srv import Trigger

    t0 = time.monotonic()
    graph = Graph.create(workdir)
    try:                      # from the first node on, whatever happens, the graph is stopped
        cell_file = str(cell.path)
        first = cell.placements[0].label
        say(f"starting the graph on ROS domain {graph.domain_id} (logs in {graph.workdir})")
        # 250 Hz joint states and spots keep five Python processes well within two cores.
        graph.start("sim_robot", {"cell_file": cell_file, "initial_placement": first, "max_acceleration_rad_s2": 60.0,
                                  "rate_hz": 250.0, "max_command_step_rad": DEMO_MAX_COMMAND_STEP_RAD,
                                  "encoder_noise_rad": 2e-6, "encoder_bias_rad": float(cell.encoder_noise_rad)})
        if psd == "serial":
            port = graph.workdir / "psd_port"
            graph.start("fake_psd_device", {"cell_file": cell_file, "placement": first, "rate_hz": 250.0,
                                            "link": str(port)})
            graph.start("psd_driver", {"mode": "serial", "port": str(port), "reconnect_period_s": 0.2})
            placement_node = "/fake_psd_device"
        else:
            graph.start("psd_driver", {"cell_file": cell_file, "placement": first, "rate_hz": 250.0})
            placement_node = "/psd_driver"
        graph.start("recorder", {"output_dir": str(graph.workdir / "bags"), "still_tolerance_rad": 4e-5,
                                 "settle_window_s": 0.2, "cell_file": cell_file,
                                 "model_file": str(cell.model_path) if cell.model_path else ""})
        graph.start("calibration_service", {"output_dir": str(graph.workdir / "results"),
                                            "model_scope": model_scope})
        graph.start("aimer", {"design_s_m": list(cell.design.s_m), "design_phi_rad": list(cell.design.phi_rad),
                              "spot_samples": 5, "record_settle_s": 0.22, "drift_limit_m": 2e-3,
                              # Six processes on two cores: a slow moment can cost an iteration or two.
                              "max_iterations": 20, "velocity_scale": DEMO_VELOCITY_SCALE,
                              "acceleration_scale": DEMO_ACCELERATION_SCALE,
                              "design_optimise": bool(optimise_design)})
        client = GraphClient(graph, t0 + timeout_s)
    except BaseException:
        graph.stop()
        raise
    node, spin_until, call = client.node, client.spin_until, client.call
    try:
        latched = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        state = {"q": None, "qd": None, "result": None}
        node.create_subscription(JointState, "/joint_states",
                                 lambda m: state.update(q=np.array(m.position), qd=np.array(m.velocity)), 10)
        node.create_subscription(String, "/calibration/result", lambda m: state.update(result=m.data), latched)
        node.create_subscription(String, "/aimer/progress", lambda m: say(f"  {m.data}"), 10)
        # What RViz would show: calibration_service's markers and robot_description (latched).
        from visualization_msgs.msg import MarkerArray
        view = {"markers": None, "description": ""}
        node.create_subscription(MarkerArray, "/calibration/markers", lambda m: view.update(markers=m), latched)
        node.create_subscription(String, "/robot_description", lambda m: view.update(description=m.data), latched)
        # What the driver and the aimer say of the motion: rejected set points, the largest step sent.
        motion = {"rejected": None, "largest_step": None}
        aimer_status: dict = {}

        def on_diag(msg):
            for st in msg.status:
                kv = {v.key: v.value for v in st.values}
                if st.name == AIMER_STATUS:
                    aimer_status.update(kv)
                if "commands too far from the arm" in kv:
                    motion["rejected"] = int(kv["commands too far from the arm"])
                if "largest_command_step_rad" in kv:
                    motion["largest_step"] = float(kv["largest_command_step_rad"])
        node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
        cmd = node.create_publisher(Float64MultiArray, "/forward_position_controller/commands", 10)
        limits = MotionLimits.from_model(cell.model, DEMO_VELOCITY_SCALE, DEMO_ACCELERATION_SCALE)

        def jog(q_goal, period=1.0 / 250):
            """The operator jogs to the start pose: a limited stream of set points, as the aimer moves."""
            streamer = CommandStreamer(JointMove.plan(state["q"], q_goal, limits), limits, period)
            tick = time.monotonic()
            hold = 2                           # and the goal twice more: the stream ends at rest
            while not streamer.done or hold:
                hold -= streamer.done
                cmd.publish(Float64MultiArray(data=[float(v) for v in streamer.next(state["q"])]))
                tick += period
                spin_until(lambda: time.monotonic() >= tick, "the jog's next period", 5.0)

        # Discovery takes a few seconds: start once valid spots and joint states flow.
        spot = {"valid": False}
        node.create_subscription(PointStamped, "/psd1/spot",
                                 lambda m: spot.update(valid=bool(np.isfinite(m.point.x))), 10)
        spin_until(lambda: spot["valid"] and state["q"] is not None, "valid spots and joint states", 60.0)
        # ... and once the aimer hears them too (its own diagnostics): discovery is pairwise, and on a loaded
        # machine the aimer can match the PSD driver a second after this client does. A campaign asked for
        # before that is refused (no_spots), as it should be; an operator waits for the aimer's status.
        spin_until(lambda: aimer_hears_its_streams(aimer_status),
                   "the aimer's diagnostics to report fresh joint states and spots", 60.0)
        # The operator's rough start at each placement: the beam 9-27 mm from PSD1 and 0.6-2.4 deg off the
        # line (inside the aimer's acquire radius, 30 mm / 3 deg); the campaign acquires from there.
        rng = np.random.default_rng(cell.seed)
        for k, pl in enumerate(cell.placements):
            say(f"placement {k + 1}/{len(cell.placements)} '{pl.label}': device placed, robot jogged to "
                + ("a rough start pose" if rough_start else "the start pose"))
            if k > 0:
                req = SetParameters.Request(parameters=[ParamMsg(name="placement", value=ParameterValue(
                    type=ParameterType.PARAMETER_STRING, string_value=pl.label))])
                res = call(SetParameters, f"{placement_node}/set_parameters", req, 10.0)
                if not res.results[0].successful:
                    raise DemoError(f"{placement_node[1:]} refused placement {pl.label}: {res.results[0].reason}")
                res = call(Trigger, "/recorder/next_placement", Trigger.Request(), 10.0)
                if not res.success:
                    raise DemoError(f"recorder: {res.message}")
            if k > 0 or rough_start:
                q_start = cell.rough_pose(pl, rng.uniform(0.009, 0.027), np.radians(rng.uniform(0.6, 2.4)),
                                          rng.uniform(0, 2 * np.pi), near=state["q"]) if rough_start \
                    else cell.start_pose(pl, near=state["q"])
                jog(q_start)
                spin_until(lambda: state["q"] is not None and np.max(np.abs(state["q"] - q_start)) < 2e-4
                           and np.max(np.abs(state["qd"])) < 1e-3, "the robot to reach the start pose", 30.0)
            res = call(Trigger, "/aimer/run_campaign", Trigger.Request(), 300.0)
            if not res.success:
                raise DemoError(res.message)
            say(f"  {res.message}")
        res = call(Trigger, "/calibration/identify", Trigger.Request(), 60.0)
        if not res.success:
            raise DemoError(f"identify failed: {res.message}")
        say(f"identify: {res.message}")
        spin_until(lambda: state["result"] is not None, "the result on /calibration/result", 10.0)
        result = json.loads(state["result"])
        spin_until(lambda: "calibrated geometry" in view["description"] and view["markers"] is not None
                   and any(m.ns == "residuals" for m in view["markers"].markers),
                   "the calibrated robot_description and markers", 10.0)
        shown: dict[str, int] = {}
        for m in view["markers"].markers:
            if m.ns:
                shown[m.ns] = shown.get(m.ns, 0) + 1
        say("markers on /calibration/markers: " + ", ".join(f"{k} {v}" for k, v in shown.items())
            + f"; /robot_description: the calibrated URDF ({view['description'].count('<joint ')} joints)")
        # One more round of diagnostics (1 Hz), so the figures cover the whole run.
        seen = time.monotonic()
        spin_until(lambda: time.monotonic() - seen > 1.2 and motion["rejected"] is not None
                   and motion["largest_step"] is not None, "the nodes' diagnostics", 10.0)
    finally:
        client.close()
        codes = graph.stop()
    names = cell.model.joint_names
    exact = [cell.designed_poses(p) for p in cell.placements]
    design_sets = JointSets(np.vstack([e.q_rad for e in exact]),
                            tuple(p.label for p, e in zip(cell.placements, exact) for _ in e.q_rad))
    pred = predicted_std(cell.model, design_sets, cell.offsets_rad, cell.mount,
                         IdentificationConfig(parameters=tuple(result["parameters"])))
    bags = sorted((graph.workdir / "bags").glob("calib_*"))
    offsets_only = None
    if model_scope == "full" and bags:
        # Beside it, the paper's model on the same joint sets (from the recorder's bag).
        from ..core.identification import identify
        from ..io.bag import read_joint_sets
        from ..io.results import result_dict
        data = read_joint_sets(bags[-1], joint_names=cell.model.joint_names)
        off = result_dict(identify(cell.model, data), data)
        offsets_only = {"offsets_deg": off["offsets_deg"], "std_deg": off["std_deg"], "adequacy": off["adequacy"],
                        "warnings": off["warnings"],
                        "errors_deg": {names[i]: float(off["offsets_deg"][names[i]] - np.degrees(cell.offsets_rad[i]))
                                       for i in range(1, 6)}}
    return {
        "bag": str(bags[-1]) if bags else None,
        "truth_offsets_deg": {names[i]: float(np.degrees(cell.offsets_rad[i])) for i in range(1, 6)},
        "result": result,
        "errors_deg": {names[i]: float(result["offsets_deg"][names[i]] - np.degrees(cell.offsets_rad[i]))
                       for i in range(1, 6)},
        "predicted_std_deg": {names[i]: float(np.degrees(pred[f"delta_{i + 1}"])) for i in range(1, 6)},
        "wall_s": time.monotonic() - t0,
        "rejected_commands": motion["rejected"],
        "largest_command_step_rad": motion["largest_step"],
        "command_step_limit_rad": float(np.max(limits.velocity_rad_s)) / 250.0,
        "psd": psd,
        "markers": shown,
        "robot_description_joints": view["description"].count("<joint "),
        "workdir": str(graph.workdir),
        "exit_codes": codes,
        "model_scope": model_scope,
        "offsets_only": offsets_only,
    }


def cmd_demo(args) -> int:
    cell = load_cell(args.cell)
    quiet = args.json
    say = (lambda _m: None) if quiet else (lambda m: print(m, flush=True))
    doc = run_demo(cell, say=say, psd=args.psd, optimise_design=args.optimise_design, rough_start=args.rough_start,
                   model_scope=getattr(args, "model_scope", "offsets"))
    if args.json:
        print(json.dumps(doc, indent=2, allow_nan=False))
        return 0
    r = doc["result"]
    print()
    print(f"{'joint':<9}{'true [deg]':>12}{'identified':>13}{'error':>11}{'1-sigma':>10}{'CRLB':>10}")
    for j in doc["errors_deg"]:
        print(f"{j:<9}{doc['truth_offsets_deg'][j]:>12.5f}{r['offsets_deg'][j]:>13.5f}{doc['errors_deg'][j]:>+11.5f}"
              f"{r['std_deg'][j]:>10.5f}{doc['predicted_std_deg'][j]:>10.5f}")
    print(f"{r['n_joint_sets']} joint sets, {r['n_placements']} placements, condition number "
          f"{r['condition_number']:.1f}, residual rms {r['residual_rms_m'] * 1e6:.2f} um; "
          f"max |error| {max(abs(v) for v in doc['errors_deg'].values()):.5f} deg; wall {doc['wall_s']:.1f} s")
    print(f"motion: largest step between consecutive position commands {doc['largest_command_step_rad']:.5f} rad "
          f"(one period at the scaled speed: {doc['command_step_limit_rad']:.5f}); "
          f"{doc['rejected_commands']} set point(s) rejected by the strict driver")
    off = doc.get("offsets_only")
    if off is not None:
        a = off["adequacy"]
        if a is None:
            verdict = "no adequacy test"
        elif a["passed"]:
            verdict = "adequacy test passed"
        else:
            verdict = f"adequacy test FAILED, chi-square {a['statistic']:.0f} > {a['threshold']:.0f}"
        print(f"\nthe offsets-only fit of the same joint sets would have reported ({verdict}):")
        print(f"{'joint':<9}{'identified':>13}{'error':>11}{'1-sigma':>10}")
        for j in off["errors_deg"]:
            print(f"{j:<9}{off['offsets_deg'][j]:>13.5f}{off['errors_deg'][j]:>+11.5f}{off['std_deg'][j]:>10.5f}")
    if doc["bag"]:
        print(f"recorded: {doc['bag']}\n  re-identify offline: dual-psd-calib identify {doc['bag']}\n"
              f"  replay into the graph: dual-psd-calib replay {doc['bag']}")
    return 0
