"""``dual-psd-calib paper``: the paper's Section III as a table to hold next to it."""

from __future__ import annotations

import numpy as np

from ..core.model import load_model
from ..core.paper import TABLE3_OFFSETS_DEG, reproduce
from ..io.results import dumps, result_dict


def run(args) -> int:
    model = load_model()
    cases = reproduce(model)
    if args.json:
        print(dumps({"table3_offsets_deg": TABLE3_OFFSETS_DEG[1:].tolist(),
                     "cases": [{"data": c.label, "method": c.method, "n": c.n,
                                "errors_deg": c.errors_deg.tolist(), "result": result_dict(c.result)}
                               for c in cases]}))
        return 0
    print("Paper Section III: IRB120, synthetic offsets of Table 3 (deg):",
          "  ".join(f"d{i + 2} {v:+.2f}" for i, v in enumerate(TABLE3_OFFSETS_DEG[1:])))
    print()
    hdr = f"{'data':<40}{'method':<10}{'N':>2}{'iter':>5}{'cond':>9}   " + \
        "".join(f"{'d' + str(i) + ' [deg]':>11}" for i in range(2, 7))
    print(hdr)
    print("-" * len(hdr))
    for c in cases:
        r = c.result
        vals = "".join(f"{np.degrees(v):>11.5f}" for v in r.offsets_rad[1:])
        errs = "".join(f"{e:>+11.2e}" if abs(e) < 1e-3 else f"{e:>+11.4f}" for e in c.errors_deg)
        sd = "".join(f"{np.degrees(s):>11.4f}" for s in r.std)
        print(f"{c.label:<40}{c.method:<10}{c.n:>2}{r.iterations:>5}{r.condition_number:>9.1f}   {vals}")
        print(f"{'':<40}{'':<10}{'':>2}{'':>5}{'error':>9}   {errs}")
        if c.label.startswith("published"):
            print(f"{'':<40}{'':<10}{'':>2}{'':>5}{'1-sigma':>9}   {sd}")
        for w in r.warnings:
            print(f"{'':<40}warning: {w}")
    print()
    print("Exact joint sets on the Table 2 line recover Table 3 to round-off with either residual, as the")
    print("paper reports. The published angles are rounded to 0.01 deg; that design (s +-60 mm, no roll) turns")
    print("the rounding into offset errors of about 0.1-0.3 deg, which the 1-sigma column (reading noise =")
    print("rounding, 0.0029 deg) predicts. The paper's ratio residuals, on the same rounded data, converge to a")
    print("distant minimum: they are kept only to compare with the paper.")
    return 0
