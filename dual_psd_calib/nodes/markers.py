"""The cell in RViz: core.scene's arrays as a MarkerArray, and the calibrated arm as /robot_description.

:class:`CellView` is what calibration_service adds: it listens to the joint
states and the spots, and publishes (latched) ``calibration/markers`` at most
``rate_hz`` times a second when something changed, and ``robot_description``
(the nominal arm, then the calibrated one after each identification).

The streams come at hundreds of hertz and a picture needs a few: their
subscriptions live on a side node that no executor spins (depth 1, so the
middleware keeps the newest message), and each redraw takes what is there.
A callback per message would cost the service a tenth of a core for
nothing (measured: 6 s of CPU in a 50 s demo at 250 Hz).
"""

from __future__ import annotations

import threading

import numpy as np
from geometry_msgs.msg import Point, PointStamped, Vector3
from rclpy.node import Node
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from std_msgs.msg import ColorRGBA, String
from visualization_msgs.msg import Marker, MarkerArray

from ..core.joint_state import JointStateError, JointStateMap
from ..core.jointsets import JointSets
from ..core.model import RobotModel
from ..core.scene import Scene, build_scene, calibrated_geometry
from ..io.urdf import robot_urdf
from .common import JOINT_STATES, LATEST, PSD1_SPOT, PSD2_SPOT, never_called, side_node, take_waiting

# Best effort (hears reliable and best-effort publishers, like common.STREAM_IN), newest message only.
NEWEST = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT,
                    durability=DurabilityPolicy.VOLATILE)

MARKERS = "calibration/markers"
ROBOT_DESCRIPTION = "robot_description"

# Marker namespaces (what an RViz user ticks on and off, and what the tests look for).
NS_BEAM_NOW = "beam_now"                      # id 0: nominal model, id 1: calibrated
NS_JOINT_SET_BEAMS = "joint_set_beams"        # one LINE_LIST, a segment per recorded joint set
NS_LINES = "fitted_lines"                     # one LINE_STRIP per placement (id: its order)
NS_RESIDUALS = "residuals"                    # one ARROW per joint set and station (id 2j + station)
NS_DEVICE = "device"                          # PSD squares: LINE_STRIP, id 2k (PSD1), 2k + 1 (PSD2 unfolded)
NS_SPOTS = "spots"                            # one SPHERE_LIST
NS_LABELS = "labels"                          # TEXT_VIEW_FACING per placement


def _rgba(r, g, b, a=1.0) -> ColorRGBA:
    return ColorRGBA(r=float(r), g=float(g), b=float(b), a=float(a))


def _points(arr) -> list[Point]:
    return [Point(x=float(p[0]), y=float(p[1]), z=float(p[2])) for p in np.asarray(arr).reshape(-1, 3)]


def scene_markers(scene: Scene, frame_id: str, stamp=None) -> MarkerArray:
    """All of the scene as markers in ``frame_id``; a DELETEALL first, so what is gone disappears."""
    out = MarkerArray()
    clear = Marker()
    clear.action = Marker.DELETEALL
    out.markers.append(clear)

    def marker(ns, mid, kind, color, width, points=(), text=""):
        m = Marker()
        m.header.frame_id = frame_id
        if stamp is not None:
            m.header.stamp = stamp
        m.ns, m.id, m.type, m.action = ns, int(mid), kind, Marker.ADD
        m.pose.orientation.w = 1.0
        m.scale = Vector3(x=float(width), y=float(width), z=float(width))
        m.color = color
        m.points = _points(points) if len(points) else []
        m.text = text
        out.markers.append(m)
        return m

    for mid, seg, color in ((0, scene.beam_now, _rgba(1.0, 0.2, 0.1)),
                            (1, scene.beam_now_calibrated, _rgba(0.1, 0.9, 0.2))):
        if seg is not None:
            marker(NS_BEAM_NOW, mid, Marker.LINE_STRIP, color, 0.002, seg)
    if len(scene.joint_set_beams):
        marker(NS_JOINT_SET_BEAMS, 0, Marker.LINE_LIST, _rgba(1.0, 0.8, 0.0, 0.6), 0.0008, scene.joint_set_beams)
    for k, (label, seg) in enumerate(scene.lines.items()):
        marker(NS_LINES, k, Marker.LINE_STRIP, _rgba(0.2, 0.5, 1.0), 0.0015, seg)
        for s, square in enumerate(scene.squares.get(label, ())):
            marker(NS_DEVICE, 2 * k + s, Marker.LINE_STRIP, _rgba(0.9, 0.9, 0.9), 0.0008, square)
        t = marker(NS_LABELS, k, Marker.TEXT_VIEW_FACING, _rgba(1, 1, 1), 0.015, text=label)
        top = scene.squares[label][0, 0] if label in scene.squares else seg[1]
        t.pose.position = Point(x=float(top[0]), y=float(top[1]), z=float(top[2]) + 0.01)
    for j, stations in enumerate(scene.residual_arrows):
        for s, arrow in enumerate(stations):
            m = marker(NS_RESIDUALS, 2 * j + s, Marker.ARROW, _rgba(1.0, 0.0, 1.0), 0.0, arrow)
            m.scale = Vector3(x=0.0006, y=0.0012, z=0.002)        # shaft, head diameters, head length
    if len(scene.spots):
        marker(NS_SPOTS, 0, Marker.SPHERE_LIST, _rgba(1.0, 0.0, 0.0), 0.002, scene.spots)
    return out


class CellView:
    """Markers and robot_description of a calibration_service node (see the module doc)."""

    def __init__(self, node: Node, model: RobotModel, base_frame: str, joint_sets, rate_hz: float = 5.0):
        self.node, self.model, self.base_frame = node, model, base_frame
        self.separation_m = 0.06        # set with each result: the stations its identification measured at
        self._joint_sets = joint_sets          # callable -> JointSets | None (the service's received sets)
        self._map = JointStateMap(model.joint_names)
        self._lock = threading.Lock()
        self._q: np.ndarray | None = None
        self._spots = np.full((2, 2), np.nan)
        self._result = None
        self._result_data: JointSets | None = None
        self._note = ""
        self._dirty = True
        self.markers_pub = node.create_publisher(MarkerArray, MARKERS, LATEST)
        self.description_pub = node.create_publisher(String, ROBOT_DESCRIPTION, LATEST)
        self._side = side_node(node, "view", start_parameter_services=False, enable_rosout=False)
        self._streams = [self._side.create_subscription(t, topic, never_called, NEWEST) for t, topic in (
            (JointState, JOINT_STATES), (PointStamped, PSD1_SPOT), (PointStamped, PSD2_SPOT))]
        node.create_timer(1.0 / rate_hz, self.publish)
        self.publish_description()

    @staticmethod
    def _newest(sub):
        """The newest message waiting on a stream's subscription, or None."""
        waiting = take_waiting(sub)
        return waiting[-1][0] if waiting else None

    def _take_streams(self) -> None:
        joints, spot1, spot2 = (self._newest(s) for s in self._streams)
        if joints is not None:
            try:
                q = self._map.positions(joints.name, joints.position)
            except JointStateError as exc:
                self.node.get_logger().warning(f"markers: {exc}", throttle_duration_sec=10.0)
            else:
                with self._lock:
                    self._dirty |= self._q is None or not np.array_equal(q, self._q)
                    self._q = q
        for k, msg in enumerate((spot1, spot2)):
            if msg is not None:
                xy = np.array([msg.point.x, msg.point.y], dtype=float)
                with self._lock:
                    self._dirty |= not np.array_equal(xy, self._spots[k], equal_nan=True)
                    self._spots[k] = xy

    def close(self) -> None:
        self._side.destroy_node()

    def joint_sets_changed(self) -> None:
        with self._lock:
            self._dirty = True

    def set_result(self, result, data: JointSets, station_offsets_m: tuple[float, float], note: str = "") -> None:
        """A usable identification: the markers and robot_description show its geometry from now on.

        ``station_offsets_m``: the identification's (its config's); ``note`` goes into the URDF's comment."""
        with self._lock:
            self._result, self._result_data, self._note, self._dirty = result, data, note, True
            self.separation_m = float(station_offsets_m[1] - station_offsets_m[0])
        self.publish_description()

    def publish_description(self) -> None:
        with self._lock:
            result, note = self._result, self._note
        calibrated, delta, mount = calibrated_geometry(self.model, result)
        self.description_pub.publish(String(data=robot_urdf(
            self.model, calibrated if result is not None else None, delta, mount, note=note)))

    def publish(self) -> None:
        self._take_streams()
        with self._lock:
            if not self._dirty:
                return
            self._dirty = False
            q, spots, result = self._q, self._spots.copy(), self._result
            rdata, sep = self._result_data, self.separation_m
        data = self._joint_sets()
        current = data.placements[-1] if data is not None and len(data) else None
        try:
            scene = build_scene(self.model, q_now=q, data=data, result=result, result_data=rdata,
                                separation_m=sep, spots_m=spots, current_placement=current)
        except Exception as exc:  # noqa: BLE001 - a picture must never take the service down
            self.node.get_logger().warning(f"markers: cannot draw the scene ({type(exc).__name__}: {exc})",
                                           throttle_duration_sec=10.0)
            return
        self.markers_pub.publish(scene_markers(scene, self.base_frame, self.node.get_clock().now().to_msg()))
