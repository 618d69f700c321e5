"""Benchmarks of the serial PSD path (part of `make bench`).

- the parser on one core, $PSD2 and $PSQ lines, against a straightforward
  parser (str split + float + a byte-loop checksum) measured in the same run;
- psd_driver in mode serial reading a pty at 2, 5 and 10 kHz for 5 s:
  frames published / frames written, and the driver's CPU time per frame.
"""

from __future__ import annotations

import functools
import operator
import os
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from dual_psd_calib.device.fake import PtyDevice, corrupt, sample_line
from dual_psd_calib.device.protocol import FrameError, parse_line


def naive_parse(line: bytes):
    text = line.decode("ascii").strip()
    body, hh = text[1:].split("*")
    if functools.reduce(operator.xor, body.encode(), 0) != int(hh, 16):
        raise ValueError("checksum")
    fields = body.split(",")
    return int(fields[1]), [float(f) for f in fields[2:]]


def parser(n: int = 200_000) -> dict:
    rng = np.random.default_rng(1)
    psd2 = [sample_line("psd2", i, rng.uniform(-5e-3, 5e-3, 2), rng.uniform(-5e-3, 5e-3, 2)) for i in range(1000)]
    psq = [sample_line("quadrant", i, rng.uniform(-4e-4, 4e-4, 2), rng.uniform(-4e-4, 4e-4, 2)) for i in range(1000)]
    mixed = [corrupt(x, rng) if rng.random() < 0.1 else x for x in psd2]
    out = {}
    for name, lines in (("psd2", psd2), ("psq", psq), ("psd2_10pct_corrupt", mixed)):
        t0 = time.perf_counter()
        for i in range(n):
            try:
                parse_line(lines[i % 1000])
            except FrameError:
                pass
        ours = n / (time.perf_counter() - t0)
        out[name] = {"lines_s": ours}
        if name != "psd2_10pct_corrupt":
            t0 = time.perf_counter()
            for i in range(n):
                naive_parse(lines[i % 1000])
            base = n / (time.perf_counter() - t0)
            out[name].update(naive_lines_s=base, ratio=ours / base)
    return out


def driver_rate(rate_hz: float, seconds: float = 5.0) -> dict:
    from diagnostic_msgs.msg import DiagnosticArray

    from dual_psd_calib.cli.demo import ros_client
    from dual_psd_calib.cli.graph import Graph
    graph = Graph.create()
    link = Path(tempfile.mkdtemp()) / "psd_port"
    dev = PtyDevice(link)
    graph.start("psd_driver", {"mode": "serial", "port": str(link), "reconnect_period_s": 0.2})
    rclpy, ctx, node, ex = ros_client(graph)
    diag = {}

    def on_diag(msg):
        for s in msg.status:
            if s.name.startswith("psd_driver"):
                diag.update({kv.key: kv.value for kv in s.values})
    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    try:
        end = time.monotonic() + 20
        while diag.get("port_state") != "open" and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        pid = graph.procs["psd_driver"].pid
        cpu0 = _cpu_s(pid)
        n = int(rate_hz * seconds)
        lines = [sample_line("psd2", i, (i * 1e-9, 0.0), (0.0, 0.0)) for i in range(n)]
        t0 = time.monotonic()

        def stream():
            for i, line in enumerate(lines):
                due = t0 + i / rate_hz
                while time.monotonic() < due:
                    time.sleep(0.0001)
                dev.write(line)
        th = threading.Thread(target=stream, daemon=True)
        th.start()
        th.join(seconds * 3 + 10)
        wall = time.monotonic() - t0
        end = time.monotonic() + 5
        while int(diag.get("frames_ok", 0)) < n and time.monotonic() < end:
            ex.spin_once(timeout_sec=0.05)
        cpu = _cpu_s(pid) - cpu0
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown(context=ctx)
        graph.stop()
        dev.close()
    got = int(diag.get("frames_ok", 0))
    return {"rate_hz": rate_hz, "written": n - dev.dropped, "published": got, "lost": n - dev.dropped - got,
            "write_wall_s": wall, "driver_cpu_us_per_frame": cpu / max(got, 1) * 1e6}


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
