"""The raw streams of a recorder's bag, cut to the settle windows in which the arm was still.

The recorder (``record_streams``) writes every ``/joint_states`` and spot message as it arrives
(record time = arrival on its clock) and, for each joint set, the average of the readings over its
settle window, stamped when it was recorded: the window is ``[stamp - settle_window_s, stamp]``,
``settle_window_s`` from the bag's recorder parameters (custom data). A sample's time is its
header.stamp when its stream is stamped on the recorder's clock, else its arrival (core.recording.SampleClock,
the rule the recorder's monitors use). Only these windows are returned: no moving data.
"""

from __future__ import annotations

import json
import math
import struct
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from rosbags.serde import SerdeError

from ..core.joint_state import JointStateError, JointStateMap
from ..core.noise import NoiseEstimate, StillWindow, estimate
from ..core.recording import STAMP_AHEAD_S, STAMP_WINDOW_S, SampleClock
from ..errors import BagError, DataError, InputError
from .bag import JOINT_STATE_TYPE, POINT_TYPE, SPOT_TOPICS, joint_sets_of, read_custom_data
from .bagfile import decode_cdr, open_bag, read_problem
from .cdr import CdrError, point_stamped

__all__ = ["JOINT_STATES_TOPIC", "BagNoise", "measure_noise", "read_still_windows"]

JOINT_STATES_TOPIC = "/joint_states"
RECORDER_PARAMETERS_KEY = "dual_psd_calib.recorder_parameters"
_NS = 1_000_000_000


@dataclass(frozen=True)
class BagNoise:
    """The noise of a bag's still windows and where it came from."""

    bag: str
    settle_window_s: float
    window_source: str                 # "bag" (the recorder's parameters) or "option"
    joint_sets: int
    estimate: NoiseEstimate
    skipped_joint_states: int = 0      # messages without the joint sets' six joints
    recovered: str = ""                # how an interrupted recording was read ("" if it was closed)

    def to_dict(self) -> dict:
        return {"bag": self.bag, "settle_window_s": self.settle_window_s, "settle_window_from": self.window_source,
                "joint_sets": self.joint_sets, "skipped_joint_states": self.skipped_joint_states,
                "recovered": self.recovered, **self.estimate.to_dict()}


def settle_window_of(path: str | Path) -> float | None:
    """The recorder's settle window [s] stored in the bag, or None if it has none."""
    raw = read_custom_data(path).get(RECORDER_PARAMETERS_KEY)
    if raw is None:
        return None
    try:
        value = json.loads(raw).get("settle_window_s")
    except (ValueError, AttributeError):
        raise BagError(f"bag {path}: custom data {RECORDER_PARAMETERS_KEY} is not a JSON mapping") from None
    if value is None:
        return None
    if not isinstance(value, (int, float)) or isinstance(value, bool) or not (math.isfinite(value) and value > 0):
        raise BagError(f"bag {path}: the recorder's settle_window_s is {value!r}, not a positive number")
    return float(value)


def read_still_windows(path: str | Path, window_s: float | None = None) -> tuple[list[StillWindow], dict]:
    """The samples of the settle windows of every joint set in the bag, and what was read (a dict:
    settle_window_s, window_source, joint_sets, joint_names, skipped_joint_states, recovered).

    Raises:
        BagError: the bag is missing or corrupt, has no joint sets, no raw streams, or a message on
            them that cannot be decoded; it does not say its settle window and none is given.
        InputError: ``window_s`` is not a positive number.
    """
    p = Path(path)
    if window_s is not None and not (math.isfinite(window_s) and window_s > 0):
        raise InputError(f"--window-s must be a positive number of seconds, got {window_s}")
    recovered: list[str] = []
    with open_bag(p) as bag:
        sets = joint_sets_of(bag, notes=recovered)
        if not len(sets):
            raise DataError(f"bag {p}: no usable joint sets, so no still windows")
        windows, info = _windows(p, bag, sets, window_s)
    return windows, {**info, "joint_sets": len(sets), "joint_names": sets.joint_names,
                     "recovered": "; ".join(recovered)}


def _windows(p: Path, bag, sets, window_s: float | None) -> tuple[list[StillWindow], dict]:
    """read_still_windows on the open ``bag`` whose joint sets are ``sets``."""
    ends = np.array(sorted(sets.stamps_ns), dtype=np.int64)
    names = sets.joint_names
    joints = JointStateMap(names)
    spot_t: list[list[list[float]]] = [[[] for _ in ends] for _ in SPOT_TOPICS]
    spot_xy: list[list[list[tuple[float, float]]]] = [[[] for _ in ends] for _ in SPOT_TOPICS]
    joint_t: list[list[float]] = [[] for _ in ends]
    joint_q: list[list[np.ndarray]] = [[] for _ in ends]
    skipped = 0

    def window_of(t_ns: int) -> int:
        i = int(np.searchsorted(ends, t_ns, side="left"))     # the first window ending at or after t
        return i if i < len(ends) and t_ns >= ends[i] - w_ns else -1

    early, late = int(STAMP_AHEAD_S * _NS), int(STAMP_WINDOW_S * _NS)
    wanted = {JOINT_STATES_TOPIC: JOINT_STATE_TYPE, **{t: POINT_TYPE for t in SPOT_TOPICS}}
    present = [t for t in bag.topics if t.name in wanted]
    for t in present:
        if t.msgtype != wanted[t.name]:
            raise BagError(f"bag {p}: topic {t.name} has type {t.msgtype}, expected {wanted[t.name]}")
    if not present:
        raise BagError(f"bag {p}: no raw streams ({', '.join(wanted)}): recorded without record_streams?")
    source = "option"
    if window_s is None:
        window_s, source = settle_window_of(p), "bag"
        if window_s is None:
            raise BagError(f"bag {p}: it does not say its settle window (no settle_window_s in the custom data "
                           f"{RECORDER_PARAMETERS_KEY}); give --window-s")
    w_ns = int(round(window_s * _NS))
    counts = dict.fromkeys(wanted, 0)
    clocks = {t: SampleClock() for t in wanted}
    for topic, t_rec, data in bag.messages(sorted({t.name for t in present})):
        counts[topic.name] += 1
        # Only what arrived within [start - STAMP_AHEAD_S, end + STAMP_WINDOW_S] of a window is looked at
        # (a sample that queued longer belongs to its stamp's time, but arrived after the recorder had
        # judged that window): skip, undecoded, the rest.
        i = int(np.searchsorted(ends, t_rec - late, side="left"))
        if i >= len(ends) or t_rec < ends[i] - w_ns - early:
            continue
        if topic.name == JOINT_STATES_TOPIC:
            try:
                msg = decode_cdr(data, JOINT_STATE_TYPE)
                stamp = int(msg.header.stamp.sec) * _NS + int(msg.header.stamp.nanosec)
                got = [str(n) for n in msg.name]
                pos = np.asarray(msg.position, dtype=float)
            except (SerdeError, struct.error, IndexError, ValueError) as exc:
                raise BagError(f"bag {p}: message {counts[topic.name]} on {topic.name}: cannot decode: "
                               f"{read_problem(exc)}") from exc
            t = clocks[topic.name](stamp, t_rec)
            k = window_of(int(round(t * _NS)))
            if k < 0:
                continue
            try:
                if not got:
                    raise JointStateError("positions without joint names")
                idx = joints.index(got, len(pos))     # the project's one set of rules (duplicates too)
            except JointStateError:
                skipped += 1                          # another publisher's joints (a gripper), or broken
                continue
            joint_t[k].append(t)
            joint_q[k].append(pos[idx])
        else:
            try:
                stamp, x, y = point_stamped(data)
            except CdrError as exc:
                raise BagError(f"bag {p}: message {counts[topic.name]} on {topic.name}: cannot decode: "
                               f"{read_problem(exc)}") from exc
            t = clocks[topic.name](stamp, t_rec)
            k = window_of(int(round(t * _NS)))
            if k >= 0:
                psd = SPOT_TOPICS.index(topic.name)
                spot_t[psd][k].append(t)
                spot_xy[psd][k].append((x, y))
    labels = dict(zip(sets.stamps_ns, sets.placements))
    windows = []
    for k, end in enumerate(ends):
        order = [np.argsort(spot_t[i][k], kind="stable") for i in (0, 1)]
        jorder = np.argsort(joint_t[k], kind="stable")
        windows.append(StillWindow(
            label=labels[int(end)], end_s=end / _NS,
            spot_t_s=tuple(np.asarray(spot_t[i][k], float)[order[i]] for i in (0, 1)),
            spot_xy_m=tuple(np.asarray(spot_xy[i][k], float).reshape(-1, 2)[order[i]] for i in (0, 1)),
            joint_t_s=np.asarray(joint_t[k], float)[jorder],
            q_rad=np.asarray(joint_q[k], float).reshape(-1, len(names))[jorder]))
    return windows, {"settle_window_s": float(window_s), "window_source": source, "skipped_joint_states": skipped}


def measure_noise(path: str | Path, window_s: float | None = None) -> BagNoise:
    """The noise of the spots and joint readings in the bag's still windows (see core.noise).

    Raises BagError / DataError / InputError as :func:`read_still_windows`, and DataError when the
    windows hold no raw samples at all.
    """
    windows, info = read_still_windows(path, window_s)
    est = estimate(windows, info["joint_names"])
    return BagNoise(str(path), info["settle_window_s"], info["window_source"], info["joint_sets"], est,
                    info["skipped_joint_states"], info["recovered"])
