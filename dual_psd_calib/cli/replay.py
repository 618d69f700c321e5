"""``dual-psd-calib replay BAG``: re-identify a recorded experiment through the live graph.

Starts ``bag_replay`` and a fresh ``calibration_service`` on a private ROS
domain, waits until the service has every joint set of the bag, calls
``/calibration/identify`` as a client would and returns the result JSON the
service published. On a ROS install this is
``ros2 launch dual_psd_calib replay.launch.py bag:=BAG`` plus
``ros2 service call /calibration/identify std_srvs/srv/Trigger``.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

from ..core.model import load_model
from ..errors import InputError
from ..io.bag import read_screened
from .demo import DemoError, GraphClient
from .graph import Graph

# Beyond the bag's own span (at the replay rate): start-up, discovery, the identification itself.
MARGIN_S = 60.0


def bag_span_s(bag: Path) -> float:
    """From the first to the last record of the bag [s] (what bag_replay takes at rate 1)."""
    from ..io.bagfile import open_bag
    first = last = None
    with open_bag(bag) as b:
        for _, t, _ in b.messages():
            first = t if first is None else min(first, t)
            last = t if last is None else max(last, t)
    return 0.0 if first is None else (last - first) / 1e9


def replay_identify(bag: str | Path, *, rate: float = 1.0, workdir=None, say=print,
                    timeout_s: float | None = None) -> dict:
    """Replay ``bag`` into a fresh calibration_service and identify; returns ``{result, message, ...}``.

    Waits at most the bag's span at ``rate`` plus MARGIN_S (and at most ``timeout_s`` if given).

    Raises BagError for a bad bag (before anything is started), DemoError
    if a node dies, times out or identification fails.
    """
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    if not (rate > 0 and rate < float("inf")):
        raise InputError(f"--rate must be a positive number, got {rate}")
    bag = Path(bag).resolve()
    # What the service must receive: the bag's usable sets, once each (the service's own rule).
    n_sets = len(read_screened(bag, load_model()).data)
    limit = bag_span_s(bag) / rate + MARGIN_S
    timeout_s = limit if timeout_s is None else min(timeout_s, limit)
    t0 = time.monotonic()
    graph = Graph.create(workdir)
    say(f"replaying {bag} at {rate:g}x into a fresh calibration_service on ROS domain {graph.domain_id}")
    deadline = t0 + timeout_s
    try:                      # from the first node on, whatever happens, the graph is stopped
        graph.start("calibration_service", {"output_dir": str(graph.workdir / "results")})
        graph.start("bag_replay", {"bag": str(bag), "rate": float(rate), "start_delay_s": 0.5})
        client = GraphClient(graph, deadline)
    except BaseException:
        graph.stop()
        raise
    node, spin_until = client.node, client.spin_until
    try:
        latched = QoSProfile(depth=max(n_sets, 1), reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        state = {"sets": set(), "result": None}
        node.create_subscription(
            JointState, "/calibration/joint_sets",
            lambda m: state["sets"].add((m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id)), latched)
        node.create_subscription(String, "/calibration/result", lambda m: state.update(result=m.data),
                                 QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                                            durability=DurabilityPolicy.TRANSIENT_LOCAL))

        spin_until(lambda: len(state["sets"]) >= n_sets, f"the {n_sets} joint sets of the bag")
        cli = node.create_client(Trigger, "/calibration/identify")
        spin_until(cli.service_is_ready, "the calibration_service")
        # The service may still be taking the last joint sets: ask again until it used them all.
        while True:
            state["result"] = None
            fut = cli.call_async(Trigger.Request())
            spin_until(fut.done, "the answer of /calibration/identify")
            res = fut.result()
            # How many sets it used: from the result it published (JSON), not from the answer's prose.
            if res.success:
                spin_until(lambda: state["result"] is not None, "the result on /calibration/result")
            used = json.loads(state["result"])["n_joint_sets"] if res.success else None
            if not res.success or used >= n_sets:
                break
            if time.monotonic() > deadline:
                raise DemoError(f"timed out: the service has {used} of {n_sets} joint sets")
            time.sleep(0.3)
        if not res.success:
            raise DemoError(f"identify failed: {res.message}")
        spin_until(lambda: state["result"] is not None and json.loads(state["result"])["n_joint_sets"] == n_sets,
                   "the result on /calibration/result")
        result = json.loads(state["result"])
        say(f"identify: {res.message}")
    finally:
        client.close()
        codes = graph.stop()
    return {"bag": str(bag), "result": result, "message": res.message, "wall_s": time.monotonic() - t0,
            "workdir": str(graph.workdir), "exit_codes": codes}


def cmd_replay(args) -> int:
    quiet = args.json
    doc = replay_identify(args.bag, rate=args.rate, say=(lambda _m: None) if quiet else print)
    if args.json:
        print(json.dumps(doc, indent=2, allow_nan=False))
    else:
        r = doc["result"]
        for j, v in r["offsets_deg"].items():
            print(f"{j:<9}{v:>+12.5f} deg  (1-sigma {r['std_deg'][j]:.5f})")
        print(f"{r['n_joint_sets']} joint sets; wall {doc['wall_s']:.1f} s")
    return 0 if doc["result"]["converged"] else 3
