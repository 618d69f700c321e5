"""``fake_psd_device``: the dual-PSD device, simulated, on a pseudo-terminal.

For tests and for users without the hardware. It creates a pty, prints the
port path (and points ``link`` at it), and writes the contract's frames to
it at ``rate_hz``: the spots of the same virtual device as psd_driver's
``mode`` = ``sim`` (the sim cell, looking at sim_robot's true joint
positions), as ``$PSD2`` positions or ``$PSQ`` quadrant currents, with a
fraction ``corrupt_fraction`` of the lines damaged on purpose. Run
psd_driver with ``mode:=serial port:=<that path>`` and the aimer cannot tell
the difference. Also ``dual-psd-calib fake-device``.
"""

from __future__ import annotations

import sys

import numpy as np

from ..device.fake import PtyDevice, corrupt, sample_line
from ..device.spots import FORMATS
from ..errors import InputError
from .common import OK, WARN, CalibNode, Diagnostics, ParameterSpec, ParameterTable, declare_table, run
from .spot_sources import QUADRANT_MODEL, SIM_SOURCE, quadrant_models, sim_source

DEVICE: ParameterTable = (
    ParameterSpec("frame_format", "psd2", "frames to write", choices=FORMATS, read_only=True),
    ParameterSpec("corrupt_fraction", 0.0, "fraction of the lines damaged on purpose (run-time changeable)",
                  lo=0.0, hi=1.0),
    ParameterSpec("intensity", 1000.0, "sum signal of a lit PSD (0 when the spot is off it)", lo=0.0, hi=1e9,
                  read_only=True),
    ParameterSpec("link", "", "also make this symlink point at the pty ('' = none)", read_only=True),
) + QUADRANT_MODEL + (
    ParameterSpec("corruption_seed", 7, "seed of the damage", lo=0, hi=2**31 - 1, read_only=True),
)
#: Everything the node declares (its params file): its own, then the sim source's.
PARAMETERS: ParameterTable = DEVICE + SIM_SOURCE


class FakePSDDevice(CalibNode):
    NODE_NAME = "fake_psd_device"

    def __init__(self, **kwargs):
        super().__init__(self.NODE_NAME, **kwargs)
        p = declare_table(self, DEVICE)
        self.frame_format, self.corrupt_fraction = p["frame_format"], p["corrupt_fraction"]
        self.intensity, link = p["intensity"], p["link"]
        self.quadrants = quadrant_models(p)
        self._rng = np.random.default_rng(p["corruption_seed"])
        try:
            self.device = PtyDevice(link or None)
        except OSError as exc:
            raise InputError(f"cannot create the pseudo-terminal{f' / link {link}' if link else ''}: {exc}") from None
        self.seq = 0
        self.corrupted = 0
        # The virtual device of psd_driver's sim mode, emitting into the pty instead of onto topics.
        # corrupt_fraction is the device's own run-time parameter (applied in _post_set_parameters).
        self.source = sim_source(self, self._write, extra_runtime=frozenset({"corrupt_fraction"}))
        self.add_on_set_parameters_callback(self.source.check_parameters)
        self.add_post_set_parameters_callback(self.source.apply_parameters)
        self.add_post_set_parameters_callback(self._post_set_parameters)
        self.diagnostics = Diagnostics(self, 1.0, hardware_id="fake_dual_psd_device")
        self.diagnostics.add("device", self._check)
        print(f"fake PSD device on {self.device.slave_path}" +
              (f" (link {self.device.link})" if self.device.link else ""), flush=True)
        self.get_logger().info(f"writing {self.frame_format} frames at {self.source.expected_rate_hz():g} Hz to "
                               f"{self.device.path}; corrupt fraction {self.corrupt_fraction:g}")
        self.source.start()

    def _write(self, s1, s2, stamp_ns=None) -> None:
        line = sample_line(self.frame_format, self.seq, s1, s2, intensity=self.intensity,
                           quadrant1=self.quadrants[0], quadrant2=self.quadrants[1])
        self.seq += 1
        if self.corrupt_fraction > 0 and self._rng.random() < self.corrupt_fraction:
            line = corrupt(line, self._rng)
            self.corrupted += 1
        self.device.write(line)

    def _check(self):
        level, msg, values = self.source.status()
        values.update(port=self.device.slave_path, lines=self.device.written, dropped=self.device.dropped,
                      corrupted=self.corrupted)
        if level == OK and self.device.dropped:
            return WARN, f"{self.device.dropped} lines not written (nobody reading the port?)", values
        return level, msg or "writing frames", values

    def _post_set_parameters(self, params) -> None:
        for p in params:
            if p.name == "corrupt_fraction":
                self.corrupt_fraction = float(p.value)

    def shutdown(self) -> None:
        self.source.close()
        self.device.close()


def main(args: list[str] | None = None) -> int:
    return run(FakePSDDevice, args)


if __name__ == "__main__":
    sys.exit(main())
