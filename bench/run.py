"""`make bench`: solver speed against scipy on the same residual, and scaling in N.

Ratios are measured in this run, against a baseline measured in this run.
Writes bench/results.json and prints a table.
"""

from __future__ import annotations

import os

# BLAS on one thread, for ours and scipy alike (set before numpy loads; an explicit setting wins): on the
# shared 2-core machine, OpenBLAS's spin-waiting threads made the solver figures 2-5x slower and noisier.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import dataclasses
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
import scipy
from scipy.optimize import least_squares

from dual_psd_calib.core.design import PoseDesign
from dual_psd_calib.core.identification import identify, residual_functions
from dual_psd_calib.process import HEAP_TOP_PAD_MIB, keep_heap_top
from dual_psd_calib.sim.simcell import load_cell, simulate_campaign

# What issue 15 asks of the solver: >= 20x scipy's FD on the 27-set campaign, <= 10 us per set at 10 000.
TARGET_RATIO = 20.0
TARGET_US_PER_SET = 10.0


def median_time(fn, repeats: int) -> tuple[float, object]:
    out = fn()                               # warm-up (imports, caches)
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t)
    return statistics.median(times), out


def paired_ratios(ours, baseline, rounds: int, ours_repeats: int) -> dict:
    """The baseline's time over ours, measured in turns: each round times one baseline run, then the
    median of ``ours_repeats`` of ours (ours is ~20x shorter), so that both see the same machine; the
    ratio of each round, and their median and range. On a shared machine the load changes between
    seconds: timing all of one and then all of the other let that change land in the ratio. Also returns
    the outputs of the untimed warm-up runs."""
    ours_out, baseline_out = ours(), baseline()          # warm-up (imports, caches)
    t_ours, t_base, ratios = [], [], []
    for _ in range(rounds):
        t = time.perf_counter()
        baseline()
        t_base.append(time.perf_counter() - t)
        times = []
        for _ in range(ours_repeats):
            t = time.perf_counter()
            ours()
            times.append(time.perf_counter() - t)
        t_ours.append(statistics.median(times))
        ratios.append(t_base[-1] / t_ours[-1])
    return {"ours_s": statistics.median(t_ours), "baseline_s": statistics.median(t_base),
            "ratio": statistics.median(ratios), "ratio_min": min(ratios), "ratio_max": max(ratios),
            "rounds": rounds, "ours_out": ours_out, "baseline_out": baseline_out}


def bench_solver(cell) -> dict:
    data = simulate_campaign(cell, np.random.default_rng(11)).joint_sets
    reduced, full, n_lines = residual_functions(cell.model, data)
    x0 = np.zeros(5)
    opts = dict(method="trf", jac="2-point", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=2000)
    pair_full = paired_ratios(lambda: identify(cell.model, data),
                              lambda: least_squares(full, np.zeros(5 + n_lines), **opts), 20, 9)
    pair_red = paired_ratios(lambda: identify(cell.model, data), lambda: least_squares(reduced, x0, **opts), 10, 5)
    res, sol_full, sol_red = pair_full["ours_out"], pair_full["baseline_out"], pair_red["baseline_out"]
    t_ours, t_full, t_red = pair_full["ours_s"], pair_full["baseline_s"], pair_red["baseline_s"]
    # The scipy runs minimise with frames/weights frozen at the nominal model; ours
    # re-weights every iteration. Compare solutions at the same weighting too:
    reduced_at, _, _ = residual_functions(cell.model, data, at=res.values)
    sol_same = least_squares(reduced_at, res.values, **opts)
    return {
        "n_joint_sets": len(data), "n_placements": 3,
        "ours_s": t_ours, "ours_iterations": res.iterations,
        # What the baseline's time is made of: its iterations end where rounding stops the progress (tolerances
        # 1e-15), so a residual the same to rounding can take a few more or fewer; each FD Jacobian costs one
        # residual evaluation per unknown.
        "scipy_fd_full_s": t_full, "scipy_fd_full_nfev": int(sol_full.nfev), "scipy_fd_full_njev": int(sol_full.njev),
        "scipy_fd_full_evaluations": int(sol_full.nfev) + int(sol_full.njev) * (5 + n_lines),
        "scipy_fd_reduced_s": t_red, "scipy_fd_reduced_nfev": int(sol_red.nfev),
        "scipy_fd_reduced_njev": int(sol_red.njev),
        "scipy_fd_reduced_evaluations": int(sol_red.nfev) + int(sol_red.njev) * 5,
        # Median of the paired rounds' ratios, with their range (see paired_ratios).
        "ratio_vs_full": pair_full["ratio"], "ratio_vs_full_min": pair_full["ratio_min"],
        "ratio_vs_full_max": pair_full["ratio_max"], "ratio_rounds": pair_full["rounds"],
        "ratio_vs_reduced": pair_red["ratio"],
        "max_solution_diff_rad_full": float(np.abs(sol_full.x[:5] - res.values).max()),
        "max_solution_diff_rad_reduced": float(np.abs(sol_red.x - res.values).max()),
        "max_solution_diff_rad_same_weights": float(np.abs(sol_same.x - res.values).max()),
    }


def bench_scaling(cell) -> list[dict]:
    big = dataclasses.replace(cell, design=PoseDesign(s_m=tuple(np.linspace(-0.12, 0.12, 37)),
                                                      phi_rad=tuple(np.linspace(-np.pi / 2, np.pi / 2, 91))))
    data = simulate_campaign(big, np.random.default_rng(5)).joint_sets
    rows = []
    rng = np.random.default_rng(0)
    for n in (1000, 3000, 10000):
        idx = np.sort(rng.choice(len(data), size=min(n, len(data)), replace=False))
        sub = data.subset(idx)
        t, res = median_time(lambda: identify(cell.model, sub), 5)
        rows.append({"n_joint_sets": len(sub), "seconds": t, "iterations": res.iterations,
                     "us_per_joint_set": 1e6 * t / len(sub),
                     "max_error_deg": float(np.degrees(np.abs(res.offsets_rad - cell.offsets_rad)).max())})
    return rows


def bench_full_scope() -> list[dict]:
    """Full-scope identification (21 base parameters) of the DH-error cell at 100 and 1000 joint sets,
    against scipy's least_squares with finite differences on the same (line-eliminated) residual."""
    from dual_psd_calib.core.identification import IdentificationConfig, identify_scope
    cell = load_cell(Path(__file__).resolve().parent.parent / "config" / "sim_cell_dh_errors.yaml")
    big = dataclasses.replace(cell, design=PoseDesign(s_m=tuple(np.linspace(-0.12, 0.12, 15)),
                                                      phi_rad=tuple(np.linspace(-np.pi / 2, np.pi / 2, 15))))
    data = simulate_campaign(big, np.random.default_rng(5)).joint_sets
    rows = []
    rng = np.random.default_rng(0)
    opts = dict(method="trf", jac="2-point", x_scale="jac", xtol=1e-15, ftol=1e-15, gtol=1e-15, max_nfev=5000)
    for n in (100, 1000):
        idx = np.sort(rng.choice(len(data), size=min(n, len(data)), replace=False))
        sub = data.subset(idx)
        # Everything `identify --model-scope full` does: the offsets fit it starts from, the QR selection, GN.
        t_all, res = median_time(lambda: identify_scope(cell.model, sub, None, "full"), 5)
        start = identify_scope(cell.model, sub, None, "offsets")
        init = {p: start.value(p) for p in start.parameters}
        cfg = IdentificationConfig(parameters=res.parameters, initial=init)
        x0 = np.array([init.get(p, 0.0) for p in res.parameters])
        reduced, full, n_lines = residual_functions(cell.model, sub, cfg, at=x0)
        # Paired like the 27-set figure (each round one scipy run, then ours): against the line-eliminated
        # residual, and the 27-set figure's baseline, the lines as unknowns (4 per placement, from 0).
        gn = lambda: identify(cell.model, sub, cfg)          # noqa: E731
        pair = paired_ratios(gn, lambda: least_squares(reduced, x0, **opts), 7, 5)
        pair_lines = paired_ratios(gn, lambda: least_squares(full, np.r_[x0, np.zeros(n_lines)], **opts), 7, 5)
        t_gn, res_gn = statistics.median([pair["ours_s"], pair_lines["ours_s"]]), pair["ours_out"]
        # The evaluations and solutions of a timed-like run, not of the warm-up: the first residual of x0 comes
        # from the cached linearisation of residual_functions (the same to 1e-16), and at tolerances of 1e-15
        # scipy's path there is another (124 vs 214 evaluations at 100 sets).
        t_sp, sol = pair["baseline_s"], least_squares(reduced, x0, **opts)
        t_sp_lines, sol_lines = pair_lines["baseline_s"], least_squares(full, np.r_[x0, np.zeros(n_lines)], **opts)
        # One residual evaluation as scipy makes them (a new x each time: nothing cached), the unit to count
        # ours in: scipy's FD fit costs nfev of them and its own overhead.
        moved = iter(range(1, 10 ** 6))
        t_eval, _ = median_time(lambda: reduced(x0 + 1e-12 * next(moved)), 30)
        rows.append({"n_joint_sets": len(sub), "n_parameters": len(res.parameters),
                     "ours_full_scope_s": t_all, "ours_gn_only_s": t_gn, "ours_iterations": res_gn.iterations,
                     "scipy_fd_s": t_sp, "scipy_fd_nfev": int(sol.nfev) + int(sol.njev) * len(x0),
                     "ratio_vs_gn": pair["ratio"], "ratio_vs_gn_min": pair["ratio_min"],
                     "ratio_vs_gn_max": pair["ratio_max"], "ratio_rounds": pair["rounds"],
                     "residual_evaluation_s": t_eval,
                     "scipy_fd_lines_s": t_sp_lines, "scipy_fd_lines_parameters": len(x0) + n_lines,
                     "scipy_fd_lines_nfev": int(sol_lines.nfev) + int(sol_lines.njev) * (len(x0) + n_lines),
                     "ratio_vs_gn_lines": pair_lines["ratio"], "ratio_vs_gn_lines_min": pair_lines["ratio_min"],
                     "ratio_vs_gn_lines_max": pair_lines["ratio_max"],
                     "max_solution_diff_deg_lines":
                         float(np.degrees(np.abs(sol_lines.x[:5] - res_gn.values[:5]).max())),
                     "ours_gn_in_evaluations": t_gn / t_eval,
                     "ratio_vs_full_scope": t_sp / t_all,
                     "max_solution_diff_deg": float(np.degrees(np.abs(sol.x[:5] - res_gn.values[:5]).max())),
                     "max_offset_error_deg": float(np.degrees(np.abs(res.offsets_rad - cell.offsets_rad)).max())})
    return rows


def _print_solver_summary(s, scaling) -> None:
    print("scaling")
    for r in scaling:
        print(f"  N = {r['n_joint_sets']:6d}  {r['seconds'] * 1e3:8.1f} ms  {r['us_per_joint_set']:6.1f} us/set"
              f"  {r['iterations']} iterations  max error {r['max_error_deg']:.2e} deg")
    big = max(scaling, key=lambda r: r["n_joint_sets"])
    print(f"  against issue 15: ratio vs scipy FD {s['ratio_vs_full']:.1f}x at {s['n_joint_sets']} sets (asked "
          f">= {TARGET_RATIO:g}x); {big['us_per_joint_set']:.1f} us per set at {big['n_joint_sets']} sets, "
          f"{big['seconds'] * 1e3:.0f} ms (asked <= {TARGET_US_PER_SET:g} us) "
          f"[OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}]")


def _print_solver(s) -> None:
    print(f"identification, {s['n_placements']} placements x 9 = {s['n_joint_sets']} joint sets (medians of "
          f"{s['ratio_rounds']} rounds, each one scipy run and then ours; ratio range "
          f"{s['ratio_vs_full_min']:.1f}-{s['ratio_vs_full_max']:.1f}x)")
    print(f"  ours (analytic GN, lines eliminated)   {s['ours_s'] * 1e3:9.2f} ms  {s['ours_iterations']} iterations")
    for key, what in (("full", "lines as unknowns (17 par.)"), ("reduced", "lines eliminated (5 par.)  ")):
        print(f"  scipy FD, {what}  {s[f'scipy_fd_{key}_s'] * 1e3:9.2f} ms  {s[f'scipy_fd_{key}_evaluations']:4d} "
              f"residual evaluations ({s[f'scipy_fd_{key}_nfev']} + {s[f'scipy_fd_{key}_njev']} Jacobians)"
              f"  ratio {s[f'ratio_vs_{key}']:6.1f}x  max |dx| {s[f'max_solution_diff_rad_{key}']:.1e} rad")
    print(f"  same weights as ours: max |dx| {s['max_solution_diff_rad_same_weights']:.1e} rad")


def _print_full_scope(rows) -> None:
    print("full model scope (DH-error cell, 21 base parameters; scipy least_squares FD on the same residual; "
          "ratios: medians of paired rounds, range)")
    for r in rows:
        print(f"  N = {r['n_joint_sets']:5d}  ours {r['ours_full_scope_s'] * 1e3:8.1f} ms all in "
              f"({r['ours_gn_only_s'] * 1e3:7.1f} ms GN alone, {r['ours_iterations']} iterations); scipy FD "
              f"{r['scipy_fd_s'] * 1e3:8.1f} ms ({r['scipy_fd_nfev']} residual evaluations), "
              f"ratio {r['ratio_vs_gn']:5.1f}x ({r['ratio_vs_gn_min']:.1f}-{r['ratio_vs_gn_max']:.1f}) "
              f"vs GN, {r['ratio_vs_full_scope']:5.1f}x vs all in; max |d delta| {r['max_solution_diff_deg']:.1e} deg, "
              f"max error {r['max_offset_error_deg']:.4f} deg")
        print(f"            scipy FD with the lines as unknowns ({r['scipy_fd_lines_parameters']} parameters, the "
              f"27-set figure's baseline) {r['scipy_fd_lines_s'] * 1e3:8.1f} ms ({r['scipy_fd_lines_nfev']} "
              f"evaluations), ratio {r['ratio_vs_gn_lines']:5.1f}x ({r['ratio_vs_gn_lines_min']:.1f}-"
              f"{r['ratio_vs_gn_lines_max']:.1f}) vs GN; max |d delta| "
              f"{r['max_solution_diff_deg_lines']:.1e} deg")
        print(f"            one residual evaluation {r['residual_evaluation_s'] * 1e3:.3f} ms: our GN costs "
              f"{r['ours_gn_in_evaluations']:.1f} of them, scipy's fit {r['scipy_fd_nfev']} and its overhead")


def _campaign_runs(graph_bench) -> list[dict]:
    """The 3-placement campaign over ROS: predicted moves and the former walk at velocity_scale 0.1, in one run;
    predicted at 1.0."""
    return [graph_bench.campaign_over_ros(0.1, predict=True), graph_bench.campaign_over_ros(0.1, predict=False),
            graph_bench.campaign_over_ros(1.0, predict=True)]


def _print_campaign(campaign) -> None:
    tm = campaign[0]["time_model"]
    print("campaign over ROS, 3 placements x 9 poses, sim_robot strict (settles "
          f"{tm['settle_s']:g} s per stop), aimer streaming at velocity_scale; real-arm estimate = planned motion + "
          f"moves x (settle {tm['settle_s']:g} s + measure {tm['measure_s']:g} s) + poses x record "
          f"{tm['record_s']:g} s")
    for c in campaign:
        what = f"  {c['velocity_scale']:4g} {'predicted' if c['predict_moves'] else 'walked step-wise'}"
        if not c["ok"]:
            print(f"{what}: FAILED {c['message']}")
            continue
        for r in c["placements"]:
            print(f"    {r['placement']:<6} {r['wall_s']:6.1f} s wall, {r['recorded']} poses, {r['moves']:4d} moves "
                  f"({r['moves'] / r['recorded']:.1f} per pose, {r['probes']} probe), {r['servo_iterations']:3d} servo "
                  f"iterations, {r['predicted_moves']} predicted; planned motion {r['planned_motion_s']:6.1f} s, "
                  f"real arm ~{r['real_arm_estimate_s']:6.1f} s; {r['rejected_during_campaign']} set points rejected")
        print(f"{what}: {c['wall_s']:6.1f} s wall, {c['recorded']} poses, {c['moves']} moves "
              f"({c['moves_per_pose']:.1f} per pose), {c['servo_iterations']} servo iterations; whole campaign on a "
              f"real arm ~{c['real_arm_estimate_s']:.0f} s; largest step between set points "
              f"{c['largest_command_step_rad']:.5f} rad (one period at that speed {c['one_period_at_scale_rad']:.5f}), "
              f"{c['rejected_by_strict_driver']} rejected")
        r = c["aimer_spot_pairs_per_s_while_busy"]
        if r["n"]:
            print(f"      the aimer took in {r['median']:.0f} spot pairs/s (median, lowest {r['min']:.0f}, over "
                  f"{r['n']} diagnostics while busy) of {r['published_hz']:g} published")


def main() -> int:
    # What the package's programs do at their start (dual_psd_calib.process), for ours and scipy alike.
    heap_pad = keep_heap_top()
    print(f"[OPENBLAS_NUM_THREADS={os.environ['OPENBLAS_NUM_THREADS']}, heap top pad "
          f"{'%d MiB' % HEAP_TOP_PAD_MIB if heap_pad else 'not set (no glibc mallopt)'}]")
    if sys.argv[1:] == ["full-scope"]:          # this part alone (no ROS): python bench/run.py full-scope
        _print_full_scope(bench_full_scope())
        return 0
    if sys.argv[1:] == ["solver"]:              # the solver parts alone (no ROS): python bench/run.py solver
        cell = load_cell()
        s, scaling = bench_solver(cell), bench_scaling(cell)
        _print_solver(s)
        _print_solver_summary(s, scaling)
        _print_full_scope(bench_full_scope())
        return 0
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import graph_bench
    if sys.argv[1:] == ["campaign"]:            # this part alone (a ROS graph, minutes): python bench/run.py campaign
        campaign = _campaign_runs(graph_bench)
        path = Path(__file__).resolve().parent / "results_campaign.json"
        path.write_text(json.dumps({"campaign": campaign}, indent=2))
        _print_campaign(campaign)
        print(f"written {path}")
        return 0
    cell = load_cell()
    solver = bench_solver(cell)
    scaling = bench_scaling(cell)
    full_scope = bench_full_scope()
    aim_core = graph_bench.aim_offline()
    aim_ros = graph_bench.aim_over_ros()
    campaign = _campaign_runs(graph_bench)
    acquire = {"offline": graph_bench.acquire_offline(), "ros": graph_bench.acquire_over_ros(0.1)}
    psd = [graph_bench.psd_rate_and_latency(r) for r in (500.0, 1000.0)]
    import bag_bench
    bag_core = bag_bench.write_core()
    recording = [bag_bench.record_over_ros(r, storage=st) for r, st in (
        (10_000.0, "sqlite3"), (20_000.0, "sqlite3"), (20_000.0, "sqlite3"), (20_000.0, "sqlite3"),
        (20_000.0, "mcap"), (20_000.0, "mcap"), (30_000.0, "sqlite3"))]
    replay = bag_bench.replay_speed()
    import serial_bench
    serial_parser = serial_bench.parser()
    serial_driver = [serial_bench.driver_rate(r) for r in (2000.0, 5000.0, 10000.0)]
    demo = graph_bench.demo_wall()
    out = {"machine": {"python": sys.version.split()[0], "numpy": np.__version__, "scipy": scipy.__version__,
                       "platform": platform.platform(), "openblas_threads": os.environ["OPENBLAS_NUM_THREADS"],
                       "heap_top_pad_mib": HEAP_TOP_PAD_MIB if heap_pad else 0},
           "solver": solver, "scaling": scaling, "full_scope": full_scope, "aim_offline": aim_core, "aim_ros": aim_ros,
           "campaign": campaign, "acquire": acquire,
           "psd_driver": psd, "bag_write": bag_core, "recording": recording, "replay": replay,
           "serial_parser": serial_parser, "serial_driver": serial_driver, "demo": demo}
    path = Path(__file__).resolve().parent / "results.json"
    path.write_text(json.dumps(out, indent=2))
    s = solver
    _print_solver(s)
    _print_solver_summary(s, scaling)
    _print_full_scope(full_scope)
    print("servo (aim from the operator's start pose, ~0.3-1.3 mm off)")
    print(f"  core, instant robot: median {aim_core['iterations_median']:.0f} iterations (max "
          f"{aim_core['iterations_max']}), {aim_core['ms_median']:.1f} ms of computation per aim")
    print(f"  over ROS (sim_robot + psd_driver + aimer): median {aim_ros['seconds_median']:.2f} s per aim, "
          f"max {aim_ros['iterations_max']} servo iterations after the 12 probing moves")
    _print_campaign(campaign)
    a, r = acquire["offline"], acquire["ros"]
    print(f"acquire from rough poses (beam <= 29 mm from PSD1, <= 2.9 deg off the line): offline {a['found']} of "
          f"{a['n']} found, moves median {a['moves_median']:.0f}, worst {a['moves_max']}")
    print(f"  over ROS at velocity_scale {r['velocity_scale']:g}: wall median {r['wall_s_median']:.1f} s, worst "
          f"{r['wall_s_max']:.1f} s; moves (search + probe + servo) median {r['moves_median']:.0f}, worst "
          f"{r['moves_max']}")
    print("psd_driver (mode sim) -> subscriber in another process")
    for p in psd:
        print(f"  {p['requested_hz']:6.0f} Hz requested: {p['achieved_hz']:7.1f} Hz received (ratio {p['ratio']:.3f}), "
              f"latency median {p['latency_ms_median']:.2f} ms, p99 {p['latency_ms_p99']:.2f} ms")
    print("bag writing in the core, 200 000 PointStamped (LiveBag commits every 10 000)")
    for storage, r in bag_core.items():
        print(f"  {storage:<8} LiveBag {r['live_msg_s']:9.0f} msg/s, "
              f"rosbags Writer alone {r['plain_rosbags_msg_s']:9.0f} msg/s (ratio {r['ratio']:.2f})")
    print("recording over ROS: a publisher process -> recorder process (spots on /psd1/spot + /psd2/spot, 5 s)")
    for r in recording:
        print(f"  {r['requested_msg_s']:7.0f} msg/s requested, {r['published_msg_s']:7.0f} published ({r['storage']}): "
              f"{r['recorded']} of {r['published']} recorded, {r['dropped']} dropped")
    print("bag_replay (5 s bag, 1 kHz x 3 topics = 15 000 messages)")
    for r in replay:
        print(f"  rate {r['rate']:6g}: {r['wall_s']:.3f} s wall, {r['speed']:6.1f}x real time "
              f"({r['speed_over_rate']:.3f} of the rate), {r['msg_s']:8.0f} msg/s, max lag {r['max_lag_ms']:.1f} ms")
    print("serial protocol parser, one core (straightforward parser without the checks, same run)")
    for name, r in serial_parser.items():
        extra = f", straightforward {r['naive_lines_s']:8.0f} lines/s (ratio {r['ratio']:.2f})" if "ratio" in r else ""
        print(f"  {name:<20} {r['lines_s']:8.0f} lines/s{extra}")
    print("psd_driver mode serial reading a pty, 5 s per rate")
    for r in serial_driver:
        print(f"  {r['rate_hz']:6.0f} Hz: {r['published']} of {r['written']} frames published ({r['lost']} lost), "
              f"driver CPU {r['driver_cpu_us_per_frame']:.0f} us per frame")
    print(f"demo (3 placements x 9 poses, 5 processes): wall {demo['wall_s']:.1f} s, max |error| "
          f"{demo['max_abs_error_deg']:.5f} deg, reported std / CRLB "
          f"{min(demo['std_over_crlb'].values()):.2f}..{max(demo['std_over_crlb'].values()):.2f}")
    print(f"written {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
