"""psd_driver: publishes the spots of the dual-PSD device on psd1/spot and psd2/spot.

Spot sources (parameter ``mode``):

* ``sim`` -- a :class:`~dual_psd_calib.sim.virtual_psd.VirtualPSD` in the
  simulated cell, driven by the arm's true joint positions
  (``sim/true_joint_states`` from sim_robot), sampled at ``rate_hz`` by a
  timer thread (:class:`~dual_psd_calib.sim.spot_source.SimSpotSource`),
  one ``measure`` call per tick, on the node's clock: the steady clock, or with
  ``use_sim_time:=true`` sim time (``rate_hz`` per second of it, none while it stands).
  With no joint state yet, or one older than ``stale_timeout_s``, it
  publishes NaN spots (never stale ones).
* ``serial`` -- the real device over a serial line (contract: ``$PSD2`` /
  ``$PSQ`` frames, :class:`~dual_psd_calib.device.serial_source.SerialSpotSource`):
  a reader thread that reconnects by itself, one sample per valid line stamped at reception,
  every dropped line counted by cause in ``/diagnostics``. The device samples in real time,
  whatever the node's clock.

The sources (plain Python, built from the node's parameters by
:mod:`.spot_sources`) call ``emit(spot1, spot2, stamp_ns)`` once per sample,
stamped on the node's clock (sim time with ``use_sim_time:=true``); this node
owns the publishers, the shared stamp, the rate and validity statistics and
``/diagnostics`` (the publish rate per second of the clock the source samples on).
A new source registers in ``SOURCES``.
"""

from __future__ import annotations

import math
import sys
import threading

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PointStamped

from .common import (
    OK,
    PSD1_SPOT,
    PSD2_SPOT,
    STREAM,
    WARN,
    CalibNode,
    Diagnostics,
    ParameterSpec,
    ParameterTable,
    declare_table,
    run,
)
from .spot_sources import SERIAL_SOURCE, SIM_SOURCE, SOURCES, NodeSource

NODE_NAME = "psd_driver"
FRAME_IDS = ("psd1", "psd2")
MODES = ("sim", "serial")

# Declared in every mode, the serial line's too; the sim source declares its own in mode sim.
DRIVER: ParameterTable = (
    ParameterSpec("mode", "sim", "spot source", choices=MODES, read_only=True),
) + SERIAL_SOURCE
#: What the node declares in its default mode (sim): its params file.
PARAMETERS: ParameterTable = DRIVER + SIM_SOURCE


class PSDDriver(CalibNode):
    """Publishes psd1/spot and psd2/spot (PointStamped, same stamp per pair) and /diagnostics."""

    NODE_NAME = NODE_NAME

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        self._lock = threading.Lock()
        self._n = 0                 # samples published since the last diagnostics
        self._n_valid = 0
        self.source: NodeSource | None = None
        p = declare_table(self, DRIVER)
        self.mode = p["mode"]
        self._pub1 = self.create_publisher(PointStamped, PSD1_SPOT, STREAM)
        self._pub2 = self.create_publisher(PointStamped, PSD2_SPOT, STREAM)
        self._msgs = tuple(PointStamped() for _ in FRAME_IDS)
        for m, frame in zip(self._msgs, FRAME_IDS):
            m.header.frame_id = frame
            m.point.z = 0.0
        self.source = SOURCES[self.mode](self, self._emit, p)
        self.add_on_set_parameters_callback(self.source.check_parameters)
        self.add_post_set_parameters_callback(self.source.apply_parameters)
        self._window = (self.source.time, self.source.time.now_s())   # (clock, its time) the rate window began
        self._diag = Diagnostics(self, 1.0, hardware_id="dual_psd_device")
        self._diag.add("spots", self._check)
        self.source.start()
        self.get_logger().info(f"mode {self.mode}: publishing {self._pub1.topic_name}, {self._pub2.topic_name}")

    # -- publishing ------------------------------------------------------

    def _emit(self, s1: np.ndarray, s2: np.ndarray, stamp_ns: int | None = None) -> None:
        """Publish one sample: both spots with one stamp. Called by one thread at a time (the source's)."""
        if stamp_ns is None:
            stamp_ns = self.get_clock().now().nanoseconds
        stamp = Time(sec=stamp_ns // 1_000_000_000, nanosec=stamp_ns % 1_000_000_000)
        m1, m2 = self._msgs          # reused: publish() serialises at once
        x1, y1, x2, y2 = float(s1[0]), float(s1[1]), float(s2[0]), float(s2[1])
        m1.header.stamp = stamp
        m2.header.stamp = stamp
        m1.point.x, m1.point.y = x1, y1
        m2.point.x, m2.point.y = x2, y2
        self._pub1.publish(m1)
        self._pub2.publish(m2)
        valid = math.isfinite(x1) and math.isfinite(y1) and math.isfinite(x2) and math.isfinite(y2)
        with self._lock:
            self._n += 1
            self._n_valid += valid

    # -- diagnostics -----------------------------------------------------

    def _check(self) -> tuple[int, str, dict]:
        tb = self.source.time
        now = tb.now_s()
        with self._lock:
            n, n_valid = self._n, self._n_valid
            self._n = self._n_valid = 0
        start_tb, start = self._window
        self._window = (tb, now)
        # Per second of the source's clock. No rate: the clock changed (use_sim_time set), has not started
        # (a mark at sim time 0 is no start), or stood still all along.
        rate = n / (now - start) if start_tb is tb and start > 0 and now > start else None
        level, msg, src_values = self.source.status()
        msgs = [msg] if msg else []
        frac = n_valid / n if n else 0.0
        if level == OK and n and n_valid < n:
            level = WARN
            msgs.append("no valid spot" if n_valid == 0 else f"spots invalid in {100 * (1 - frac):.0f} % of samples")
        expected = self.source.expected_rate_hz()
        if expected and rate is not None and rate < 0.8 * expected:
            level = max(level, WARN)
            msgs.append(f"publishing at {rate:.0f} Hz, below the {expected:g} Hz asked for")
        values = {"mode": self.mode, "placement": src_values.pop("placement", ""),
                  "publish_rate_hz": "n/a" if rate is None else f"{rate:.1f}", "valid_fraction": f"{frac:.3f}",
                  "joint_state_age_s": src_values.pop("joint_state_age_s", "n/a"),
                  "rate_hz": expected if expected else "device", **src_values}
        return level, "; ".join(msgs) if msgs else "spots valid", values

    def shutdown(self) -> None:
        if self.source is not None:
            self.source.close()


def main(args: list[str] | None = None) -> None:
    sys.exit(run(PSDDriver, args))


if __name__ == "__main__":
    main()
