"""``calibration_service``: collects the latched joint sets and identifies the joint zero offsets on request.

``calibration/identify`` (Trigger) runs the core identification on every
joint set received so far; on success the offsets go out latched on
``calibration/offsets``, the full result JSON on ``calibration/result`` and
the result YAML into a new file in ``output_dir`` (with the URDF fragment, the
correction table and the kinematics YAML beside it). ``calibration/markers``
and ``robot_description`` show the cell and the arm (nodes/markers.py).
"""

from __future__ import annotations

import math
import os
import sys
import threading
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
from sensor_msgs.msg import JointState
from std_msgs.msg import String
from std_srvs.srv import Trigger

from ..core.identification import LOSSES, METHODS, OPTION_DEFAULTS, IdentificationConfig, identify_scope
from ..core.joint_state import JointStateError, JointStateMap
from ..core.jointsets import JointSetFilter, JointSets
from ..core.model import load_model
from ..core.refusals import Refusal
from ..core.scene import calibrated_geometry
from ..errors import CalibError, InputError
from ..io.outputs import correction_table, urdf_fragment
from ..io.results import dumps, result_dict, result_yaml, write_new
from ..io.urdf import kinematics_yaml, robot_urdf
from ..process import keep_heap_top
from .common import (
    IDENTIFY,
    JOINT_SETS,
    LATCHED,
    LATEST,
    OFFSETS,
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
from .markers import CellView

RESULT = "calibration/result"
CLEAR = "calibration/clear"
DEFAULT_OUTPUT_DIR = "~/.ros/dual_psd_calib/results"


def identification_config(*, estimate_mount: bool, method: str, sigma_q_rad: float, sigma_psd_m: float,
                          psd1_clearance_m: float, separation_m: float, loss: str,
                          loss_scale: float) -> IdentificationConfig:
    """The IdentificationConfig of these parameters (sigma_q_rad < 0: the model's), as the CLI builds it."""
    if not math.isfinite(sigma_q_rad):
        raise InputError(f"parameter sigma_q_rad must be a number (< 0: the model's), got {sigma_q_rad}")
    try:
        return IdentificationConfig.from_options(
            estimate_mount=estimate_mount, method=method, sigma_q_rad=None if sigma_q_rad < 0 else sigma_q_rad,
            sigma_psd_m=sigma_psd_m, psd1_clearance_m=psd1_clearance_m, separation_m=separation_m, loss=loss,
            loss_scale=loss_scale)
    except CalibError as exc:
        raise InputError(f"parameters: {exc}") from None


def summary(res, path: Path | None = None) -> str:
    """The one-line answer: offsets, 1-sigma, condition, residual, where the YAML went."""
    names = res.joint_names
    parts = []
    for i in range(1, 6):
        p = f"delta_{i + 1}"
        sd = res.std_of(p) if p in res.parameters else 0.0
        parts.append(f"{names[i]} {np.degrees(res.offsets_rad[i]):+.4f} deg (1s {np.degrees(sd):.4f})")
    text = (f"identified {res.n_joint_sets} joint sets, {res.n_placements} placement"
            f"{'s' if res.n_placements != 1 else ''}: " + ", ".join(parts))
    if res.mount_estimated:
        mp = res.mount.params
        text += f"; mount b2 {mp['b2']:+.6f}, oy {mp['oy'] * 1e3:+.4f} mm, oz {mp['oz'] * 1e3:+.4f} mm"
    text += f"; cond {res.condition_number:.1f}, rms {res.residual_rms_m * 1e6:.1f} um"
    if path is not None:
        text += f"; wrote {path}"
    if res.warnings:
        text += "; warning: " + "; ".join(res.warnings)
    return text


_ID = OPTION_DEFAULTS                              # the defaults, shared with the CLI

PARAMETERS: ParameterTable = (
    ParameterSpec("model_file", "", "robot model YAML ('' = the packaged IRB120)", read_only=True),
    ParameterSpec("estimate_mount", _ID["estimate_mount"], "also identify the laser mount (b2, oy, oz; b1 is "
                  "absorbed by joint_6)"),
    ParameterSpec("method", _ID["method"], "residual: symmetric line deviations, or the paper's ratios",
                  choices=METHODS),
    # A parameter cannot be None: < 0 stands for "the model's".
    ParameterSpec("sigma_q_rad", -1.0 if _ID["sigma_q_rad"] is None else _ID["sigma_q_rad"],
                  "encoder noise per joint [rad] (< 0: the model's)", lo=-1.0, hi=0.1),
    ParameterSpec("sigma_psd_m", _ID["sigma_psd_m"], "PSD spot noise [m]", lo=1e-9, hi=1e-2),
    ParameterSpec("psd1_clearance_m", _ID["psd1_clearance_m"], "PSD1 distance beyond the closest laser position "
                  "[m]", lo=1e-3, hi=10.0),
    ParameterSpec("separation_m", _ID["separation_m"], "PSD1 to PSD2 distance of the device [m]", lo=1e-3, hi=10.0),
    ParameterSpec("output_dir", DEFAULT_OUTPUT_DIR, "directory for the result YAML files, one new file per "
                  "identification (~ expanded; created if missing)"),
    ParameterSpec("loss", _ID["loss"], "robust loss of each joint set's whitened residual (huber/cauchy: one bad "
                  "aim cannot spoil the fit)", choices=LOSSES),
    ParameterSpec("loss_scale", _ID["loss_scale"], "where the robust loss leaves the quadratic, in whitened units (1 = "
                  "one noise sigma)", lo=0.1, hi=100.0),
    ParameterSpec("model_scope", "offsets", "offsets: the joint zero offsets; full: the identifiable base "
                  "parameters of the geometric model and the laser mount", choices=("offsets", "full")),
    ParameterSpec("min_joint_sets", 3, "identify refuses with fewer joint sets than this", lo=3, hi=1_000_000),
    ParameterSpec("base_frame", "base_link", "frame id of calibration/markers (the robot's base frame, "
                  "robot_description's root)", read_only=True),
)

RUNTIME = ("estimate_mount", "method", "sigma_q_rad", "sigma_psd_m", "psd1_clearance_m", "separation_m", "loss",
           "loss_scale", "min_joint_sets", "output_dir", "model_scope")


def _output_dir(text: str) -> Path:
    """The result directory (~ expanded, created if missing, writable), or InputError."""
    path = Path(os.path.expanduser(text))
    try:
        path.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise InputError(f"parameter output_dir: cannot create {path}: {exc.strerror or exc}") from None
    if not os.access(path, os.W_OK | os.X_OK):
        raise InputError(f"parameter output_dir: {path} is not writable")
    return path


class CalibrationService(CalibNode):
    NODE_NAME = "calibration_service"

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        p = declare_table(self, PARAMETERS)
        self.model_scope, self.min_sets, self.base_frame = p["model_scope"], p["min_joint_sets"], p["base_frame"]

        self.model = load_model(p["model_file"] or None)
        self.config = identification_config(
            estimate_mount=p["estimate_mount"], method=p["method"], sigma_q_rad=p["sigma_q_rad"],
            sigma_psd_m=p["sigma_psd_m"], psd1_clearance_m=p["psd1_clearance_m"], separation_m=p["separation_m"],
            loss=p["loss"], loss_scale=p["loss_scale"])
        self.output_dir = _output_dir(p["output_dir"])
        # Everything but the model can be changed at run time; used from the next identify on.
        self.parameters = RuntimeParameters(self, RUNTIME, apply=self._apply_parameters,
                                            validate=self._validate_parameters)

        self._lock = threading.Lock()
        self.rows: list[np.ndarray] = []
        self.labels: list[str] = []
        self.stamps: list[int] = []
        self._filter = JointSetFilter(self.model.joint_names, self.model.lower_rad, self.model.upper_rad)
        self._joints = JointStateMap(self.model.joint_names, exact=True)
        self.rejected = 0
        self.duplicates = 0
        self.last_summary = "no identification yet"
        self.last_ok: bool | None = None

        self.offsets_pub = self.create_publisher(JointState, OFFSETS, LATEST)
        self.result_pub = self.create_publisher(String, RESULT, LATEST)
        self.sub = self.create_subscription(JointState, JOINT_SETS, self._on_joint_set, LATCHED)
        self.create_service(Trigger, IDENTIFY, self._identify)
        self.create_service(Trigger, CLEAR, self._clear)
        self.view = CellView(self, self.model, self.base_frame, self._data)
        self.diagnostics = Diagnostics(self)
        self.diagnostics.add("identification", self._diagnose)
        self.get_logger().info(
            f"model {self.model.name}; method {self.config.method}; parameters {', '.join(self.config.parameters)}; "
            f"results into {self.output_dir}")

    # ---------------------------------------------------------- parameters

    def _settings(self, changes: dict):
        v = self.parameters.current(changes)
        config = identification_config(
            estimate_mount=v["estimate_mount"], method=v["method"], sigma_q_rad=v["sigma_q_rad"],
            sigma_psd_m=v["sigma_psd_m"], psd1_clearance_m=v["psd1_clearance_m"], separation_m=v["separation_m"],
            loss=v["loss"], loss_scale=v["loss_scale"])
        return config, v

    def _validate_parameters(self, changes: dict) -> str:
        self._settings(changes)                       # raises InputError with the reason
        if "output_dir" in changes:
            _output_dir(changes["output_dir"])
        return ""

    def _apply_parameters(self, changes: dict) -> None:
        config, v = self._settings(changes)
        with self._lock:
            self.config = config
            self.min_sets = int(v["min_joint_sets"])
            self.model_scope = v["model_scope"]
            if "output_dir" in changes:
                self.output_dir = _output_dir(changes["output_dir"])

    # ---------------------------------------------------------- joint sets

    def _reject(self, why: str) -> None:
        with self._lock:
            self.rejected += 1
            n = self.rejected
        self.get_logger().warning(f"rejected a joint set on {self.sub.topic_name}: {why} ({n} rejected so far)",
                                  throttle_duration_sec=5.0)

    def _on_joint_set(self, msg: JointState) -> None:
        # A message that is no joint set is rejected and counted here; anything else unforeseen is the
        # common guard's (CalibNode: dropped, logged, counted as a callback error in /diagnostics).
        label = str(msg.header.frame_id)
        stamp = int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)
        try:
            # Non-finite readings are the filter's to judge, with bag reading's words.
            row = np.asarray(msg.position, dtype=float)[self._joints.index(msg.name, len(msg.position))]
        except JointStateError as exc:
            return self._reject(str(exc))
        if not label.strip():
            return self._reject("empty header.frame_id (the placement label)")
        with self._lock:
            # The rule of bag reading: unusable readings rejected, repeats dropped and counted.
            problem = self._filter.check(stamp, label, row)
            if problem == JointSetFilter.DUPLICATE:
                self.duplicates += 1
                dup = self.duplicates
                self.get_logger().info(f"ignored a duplicate joint set ({label}; {dup} so far)",
                                       throttle_duration_sec=5.0)
                return None
        if problem:
            return self._reject(problem)
        with self._lock:
            self.rows.append(row)
            self.labels.append(label)
            self.stamps.append(stamp)
            n = len(self.rows)
        self.get_logger().info(f"joint set {n} received ({label})")
        self.view.joint_sets_changed()
        return None

    def _data(self) -> JointSets | None:
        with self._lock:
            if not self.rows:
                return None
            return JointSets(q_rad=np.vstack(self.rows), placements=tuple(self.labels),
                             joint_names=self.model.joint_names, stamps_ns=tuple(self.stamps))

    # ------------------------------------------------------------ services

    def _fail(self, response, code: Refusal, message: str):
        response.success = False
        response.message = code.message(message)
        self.last_ok = False
        self.last_summary = message
        self.get_logger().warning(f"identify: {message}")
        return response

    def _identify(self, request, response):
        try:
            return self._identify_inner(response)
        except Exception as exc:  # noqa: BLE001 - the service answers, whatever happens
            self.get_logger().error(f"identify: internal error: {type(exc).__name__}: {exc}")
            return self._fail(response, Refusal.INTERNAL, f"internal error ({type(exc).__name__}: {exc})")

    def _identify_inner(self, response):
        data = self._data()
        n = 0 if data is None else len(data)
        if n < self.min_sets:
            return self._fail(response, Refusal.TOO_FEW_SETS,
                              f"{n} joint set{'s' if n != 1 else ''} received on {self.sub.topic_name}; "
                              f"at least {self.min_sets} are needed")
        try:
            res = identify_scope(self.model, data, self.config, self.model_scope)
        except CalibError as exc:
            return self._fail(response, Refusal.BAD_DATA, str(exc))
        doc = result_dict(res, data)
        self.result_pub.publish(String(data=dumps(doc)))
        if not res.ok:
            return self._fail(response, Refusal.NOT_USABLE,
                              "not usable: " + "; ".join(res.warnings) + " (" + summary(res) + ")")
        try:
            path = self._write(result_yaml(res, model_name=self.model.name,
                                           source=f"topic {self.sub.topic_name} ({n} joint sets)",
                                           model=self.model, data=data))
            # What a controller takes, beside it: the calibrated URDF origins and the correction table.
            write_new(path.with_suffix(".urdf"), urdf_fragment(self.model, res))
            write_new(path.with_name(path.stem + "_corrections.csv"), correction_table(res))
            geometry, note = calibrated_geometry(self.model, res), f"result {path.name}"
            write_new(path.with_name(path.stem + "_kinematics.yaml"), kinematics_yaml(self.model, *geometry, note=note))
            write_new(path.with_name(path.stem + "_robot.urdf"), robot_urdf(self.model, *geometry, note=note))
        except CalibError as exc:
            return self._fail(response, Refusal.NOT_SAVED, f"{summary(res)}; but the result was not saved: {exc}")
        msg = JointState()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.name = list(self.model.joint_names[1:6])
        msg.position = [float(v) for v in res.offsets_rad[1:6]]
        self.offsets_pub.publish(msg)
        self.view.set_result(res, data, self.config.station_offsets_m, note)
        response.success = True
        response.message = summary(res, path)
        self.last_ok = True
        self.last_summary = response.message
        self.get_logger().info(response.message)
        return response

    def _write(self, text: str) -> Path:
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        for counter in range(1, 10_000):
            path = self.output_dir / f"calibration_{stamp}_{counter:03d}.yaml"
            if path.exists():
                continue
            try:
                return write_new(path, text)
            except InputError:
                if path.exists():        # taken meanwhile: the next name
                    continue
                raise
        raise InputError(f"{self.output_dir}: no free result file name for {stamp}")

    def _clear(self, request, response):
        with self._lock:
            n = len(self.rows)
            self.rows.clear()
            self.labels.clear()
            self.stamps.clear()
            # Keep the filter's memory: a publisher's latched history must not bring forgotten sets back.
        response.success = True
        self.view.joint_sets_changed()
        response.message = f"forgot {n} joint set{'s' if n != 1 else ''}"
        self.get_logger().info(response.message)
        return response

    # --------------------------------------------------------- diagnostics

    def _diagnose(self):
        with self._lock:
            n, rej, dup = len(self.rows), self.rejected, self.duplicates
            placements = len(set(self.labels))
        values = {"sets received": n, "placements": placements, "rejected": rej, "duplicates ignored": dup,
                  "last result": self.last_summary}
        if self.last_ok is False:
            return WARN, f"{n} joint sets; last identify failed: {self.last_summary}", values
        if rej:
            return WARN, f"{n} joint sets; {rej} malformed joint-set message(s) rejected", values
        return OK, f"{n} joint sets, {placements} placement(s); {self.last_summary}", values

    def shutdown(self) -> None:
        self.view.close()


def main(args: list[str] | None = None) -> int:
    keep_heap_top()         # its fits' temporaries reuse their pages (dual_psd_calib.process)
    return run(CalibrationService, args)


if __name__ == "__main__":
    sys.exit(main())
