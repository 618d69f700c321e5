"""``dual-psd-calib``: offline identification, the paper reproduced, a simulated cell.

Errors of our own (``CalibError``) are caught here, once, and become one
line on stderr and an exit code (2 bad input, 3 not converged/identifiable).
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from .. import __version__
from ..errors import CalibError, InputError
from ..process import keep_heap_top
from .graph import take_ctrl_c_too, termination_received, termination_taken


def _config(args, model):
    from ..core.identification import IdentificationConfig
    for name in ("sigma_q_deg", "sigma_psd_um", "psd1_clearance_m", "separation_m"):
        v = getattr(args, name)
        if v is not None and not (np.isfinite(v) and v > 0):
            raise InputError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
    # Only what was given: the defaults are from_options' (the service's parameters share them).
    given = {"sigma_q_rad": None if args.sigma_q_deg is None else float(np.radians(args.sigma_q_deg)),
             "sigma_psd_m": None if args.sigma_psd_um is None else args.sigma_psd_um * 1e-6,
             "psd1_clearance_m": args.psd1_clearance_m, "separation_m": args.separation_m}
    args.noise_measured = None
    if getattr(args, "noise_from_bag", False):
        if args.sigma_q_deg is not None or args.sigma_psd_um is not None:
            raise InputError("--noise-from-bag measures sigma_q and sigma_psd: give it or --sigma-q-deg / "
                             "--sigma-psd-um, not both")
        measured = _noise_parameters(args.bag)
        given.update(sigma_q_rad=measured.estimate.sigma_q_rad, sigma_psd_m=measured.estimate.sigma_psd_m)
        args.noise_measured = measured
    return IdentificationConfig.from_options(
        estimate_mount=args.estimate_mount, method=args.method, loss=args.loss,
        **{k: v for k, v in {**given, "loss_scale": args.loss_scale}.items() if v is not None})


def _noise_parameters(bag):
    """The bag's measured noise, for --noise-from-bag: both parameters, or a DataError saying why not."""
    from ..core.noise import FLOOR_NOTE
    from ..errors import DataError
    from ..io.streams import measure_noise
    measured = measure_noise(bag)
    est = measured.estimate
    missing = est.missing
    if missing:
        why = "; ".join(n for n in est.notes if n != FLOOR_NOTE) or "too few samples"
        raise DataError(f"--noise-from-bag: the still windows of {bag} do not give {' and '.join(missing)} ({why})")
    return measured


def _noise_used(measured) -> dict:
    """What --noise-from-bag put into the fit, for the JSON."""
    est = measured.estimate
    return {"sigma_psd_m": est.sigma_psd_m, "sigma_q_rad": est.sigma_q_rad, "settle_windows": est.windows,
            "settle_window_s": measured.settle_window_s}


def _noise_line(measured) -> str:
    est = measured.estimate
    return (f"noise from the bag ({est.windows} settle windows of {measured.settle_window_s:.2f} s): "
            f"sigma_psd_m = {est.sigma_psd_m:.3g} m ({est.sigma_psd_m * 1e6:.3f} um), sigma_q_rad = "
            f"{est.sigma_q_rad:.3g} rad ({np.degrees(est.sigma_q_rad):.3g} deg)")


def _with_reference_length(model, args):
    """The model with a_2 (the length gauge of the full scope) set from a measurement, if given."""
    ref = getattr(args, "reference_length_m", None)
    if ref is None:
        return model
    if not (np.isfinite(ref) and 0.5 * abs(model.a_m[1]) < ref < 1.5 * abs(model.a_m[1])):
        raise InputError(f"--reference-length-m must be a measured a_2 near the model's {model.a_m[1]:.4f} m, "
                         f"got {ref}")
    import dataclasses
    a = model.a_m.copy()
    a[1] = ref
    return dataclasses.replace(model, a_m=a)


def _print_result_table(res, truth_rad=None, predicted=None, out=None) -> None:
    out = out or sys.stdout
    names = res.joint_names
    head = f"{'joint':<9}{'offset [deg]':>14}{'1-sigma [deg]':>15}"
    if truth_rad is not None:
        head += f"{'true [deg]':>12}{'error [deg]':>13}"
    if predicted is not None:
        head += f"{'CRLB [deg]':>12}"
    print(head, file=out)
    for i in range(6):
        p = f"delta_{i + 1}"
        val = np.degrees(res.offsets_rad[i])
        sd = f"{np.degrees(res.std_of(p)):.5f}" if p in res.parameters else "fixed"
        line = f"{names[i]:<9}{val:>14.5f}{sd:>15}"
        if truth_rad is not None:
            err = val - np.degrees(truth_rad[i])
            line += f"{np.degrees(truth_rad[i]):>12.5f}" + (f"{err:>+13.5f}" if i else f"{'':>13}")
        if predicted is not None:
            line += f"{np.degrees(predicted[p]):>12.5f}" if p in predicted else f"{'':>12}"
        print(line, file=out)
    print(f"converged: {res.converged} in {res.iterations} iterations; condition number {res.condition_number:.1f}; "
          f"residual rms {res.residual_rms_m * 1e6:.2f} um; {res.n_joint_sets} joint sets, "
          f"{res.n_placements} placement(s)", file=out)
    if res.mount_estimated:
        mp = res.mount.params
        print(f"laser mount: b2 = {mp['b2']:+.6f}, origin oy = {mp['oy'] * 1e3:+.4f} mm, oz = {mp['oz'] * 1e3:+.4f} mm "
              "(b1 is absorbed by joint_6)", file=out)
    if res.adequacy is not None:
        a = res.adequacy
        print(f"adequacy (chi-square, 99.9 %): {'passed' if a['passed'] else 'FAILED'}, {a['statistic']:.1f} for "
              f"{a['dof']} degrees of freedom (threshold {a['threshold']:.1f}); variance factor "
              f"{res.variance_factor:.2f}", file=out)
    if res.model_scope == "full":
        def shown(p, v, sd):
            if p.startswith(("a_", "d_", "oy", "oz")):
                return f"{p} {v * 1e3:+.4f}+-{sd * 1e3:.4f} mm"
            if p.startswith(("alpha_", "beta_")):
                return f"{p} {np.degrees(v):+.5f}+-{np.degrees(sd):.5f} deg"
            return f"{p} {v:+.6f}+-{sd:.6f}"
        print(f"model scope full: {len(res.parameters)} base parameters; corrections: " + ", ".join(
            shown(p, v, sd) for p, v, sd in zip(res.parameters, res.values, res.std) if not p.startswith("delta_")),
            file=out)
        print("fixed: " + "; ".join(f"{f['name']} ({f['reason'].split(':')[0]})" for f in res.fixed_parameters),
              file=out)
    for w in res.warnings:
        print(f"warning: {w}", file=out)


def cmd_identify(args) -> int:
    from ..io.results import dumps, result_dict, result_yaml, write_new

    for opt in ("output", "urdf", "corrections", "output_model", "kinematics_yaml", "robot_urdf"):   # refuse first
        path = getattr(args, opt)
        if path and Path(path).exists():
            raise InputError(f"{path} exists already; not overwriting (choose another --{opt.replace('_', '-')})")
    model, config, data, res = _identify_bag(args)
    if args.output:
        from ..io.bag import read_custom_data
        write_new(args.output, result_yaml(res, model_name=model.name, source=str(Path(args.bag).resolve()),
                                           model=model, data=data, custom_data=read_custom_data(args.bag)))
    if args.json:
        doc = result_dict(res, data)
        if args.noise_measured is not None:
            doc["noise_from_bag"] = _noise_used(args.noise_measured)
        print(dumps(doc))
    else:
        if args.noise_measured is not None:
            print(_noise_line(args.noise_measured))
        _print_result_table(res)
    if args.urdf or args.corrections or args.output_model or args.kinematics_yaml or args.robot_urdf:
        from ..core.scene import calibrated_geometry
        from ..io.outputs import correction_table, urdf_fragment
        from ..io.results import model_yaml
        from ..io.urdf import kinematics_yaml, robot_urdf
        # A result that is not usable is not written where a controller would take it; --force
        # overrides the adequacy test only (never a fit that did not converge or is not identifiable).
        usable = res.ok or (args.force and res.solved)
        if not usable:
            why = "the result is not usable" if not res.solved else \
                "the model does not explain the data (adequacy test failed; --force writes anyway)"
            print("dual-psd-calib identify: not writing --urdf / --corrections / --output-model / --kinematics-yaml / "
                  f"--robot-urdf: {why}", file=sys.stderr)
        else:
            if not res.ok:
                print("dual-psd-calib identify: --force: writing although the adequacy test failed", file=sys.stderr)
            if args.urdf:
                write_new(args.urdf, urdf_fragment(model, res))
            if args.corrections:
                write_new(args.corrections, correction_table(res))
            if args.output_model:
                write_new(args.output_model, model_yaml(res.calibrated_model()))
            note = f"identified from {Path(args.bag).name}"
            if args.kinematics_yaml:
                write_new(args.kinematics_yaml, kinematics_yaml(model, *calibrated_geometry(model, res), note=note))
            if args.robot_urdf:
                write_new(args.robot_urdf, robot_urdf(model, *calibrated_geometry(model, res), note=note))
    return 0 if res.ok else 3


def _identify_bag(args):
    """The model, config, joint sets of ``args.bag`` and their identification (identify, validate).

    A bag whose recording was interrupted gives a result from what was committed: that is said in
    the result's warnings and on stderr.
    """
    from ..core.model import load_model
    from ..io.bag import identify_bag
    model = _with_reference_length(load_model(args.model), args)
    config = _config(args, model)
    screened, res = identify_bag(args.bag, model, config, args.model_scope)
    for why in screened.skipped:
        print(f"dual-psd-calib: warning: bag {args.bag}: {why}", file=sys.stderr)
    for note in screened.recovered:
        print(f"dual-psd-calib: note: bag {args.bag}: {note}", file=sys.stderr)
    return model, config, screened.data, res


def cmd_validate(args) -> int:
    from ..core.validation import cross_validate, per_configuration, validate
    from ..io.results import dumps, result_dict
    from .progress import Progress

    model, config, data, res = _identify_bag(args)
    if res.model_scope == "full":       # the folds fit the base parameters this data chose
        import dataclasses
        config = dataclasses.replace(config, parameters=res.parameters)
    rep = validate(model, data, res)
    with Progress("cross-validation", args.folds) as bar:
        cv = cross_validate(model, data, config, args.folds, rng=np.random.default_rng(args.seed),
                            progress=lambda done, _k: bar.update(done))
    names = [model.joint_names[int(p.split("_")[1]) - 1] if p.startswith("delta_") else p for p in cv.parameters]
    deg = [p.startswith("delta_") for p in cv.parameters]

    def per_param(v):
        return {n: float(np.degrees(x) if d else x) for n, x, d in zip(names, v, deg)}
    doc = {
        "result": result_dict(res, data),
        **({"noise_from_bag": _noise_used(args.noise_measured)} if args.noise_measured is not None else {}),
        "spread_um": {label: {"before": rep.before[label].std_radius_m * 1e6,
                              "after": rep.after[label].std_radius_m * 1e6,
                              "max_after": rep.after[label].max_radius_m * 1e6} for label in rep.after},
        "per_configuration": per_configuration(res, data),
        "cross_validation": {
            "folds": cv.k,
            "held_out_spread_um": {"before": (cv.held_out_before_m * 1e6).tolist(),
                                   "after": (cv.held_out_after_m * 1e6).tolist()},
            "values": [per_param(v) for v in cv.fold_values],
            "spread_across_folds": per_param(cv.spread_of_values),
            "reported_std": per_param(cv.fold_std.mean(axis=0)),
            "units": "deg for joint offsets, SI for the mount",
        },
    }
    if res.model_scope == "offsets" and res.method == "symmetric":
        from ..core.identification import bias_budget
        budget = bias_budget(model, data, res, config)
        est = [model.joint_names[int(p.split("_")[1]) - 1] for p in res.parameters if p.startswith("delta_")]
        doc["bias_budget"] = {
            "per": "0.1 mm of a length (a_i, d_i, oy, oz), 0.01 deg of an angle (alpha_i, beta_2, mount tilts b1, b2, "
                   "delta_1)",
            "bias_deg": {u: {j: float(np.degrees(v[k])) for k, j in enumerate(est)} for u, v in budget.items()}}
    if args.json:
        print(dumps(doc))
        return 0 if res.ok else 3
    if args.noise_measured is not None:
        print(_noise_line(args.noise_measured))
    _print_result_table(res)
    print("\nprojected beam spread (std of the radius around each placement's line) [um]")
    print(f"{'placement':<16}{'before':>12}{'after':>10}{'max after':>11}")
    for label, s in doc["spread_um"].items():
        print(f"{label:<16}{s['before']:>12.1f}{s['after']:>10.2f}{s['max_after']:>11.2f}")
    print(f"\n{cv.k}-fold cross-validation (held-out joint sets, mean over placements) [um]")
    for i in range(cv.k):
        print(f"  fold {i + 1}: {len(cv.folds[i])} held out, spread {cv.held_out_before_m[i] * 1e6:.1f} before, "
              f"{cv.held_out_after_m[i] * 1e6:.2f} after")
    print(f"{'':<9}{'spread of the folds':>22}{'reported 1-sigma':>18}")
    for n in names:
        print(f"{n:<9}{doc['cross_validation']['spread_across_folds'][n]:>22.5f}"
              f"{doc['cross_validation']['reported_std'][n]:>18.5f}")
    if "bias_budget" in doc:
        rows = sorted(doc["bias_budget"]["bias_deg"].items(), key=lambda kv: -max(abs(v) for v in kv[1].values()))
        print(f"\nbias budget of the offsets [deg] per {doc['bias_budget']['per']} the fit does not estimate "
              "(largest 8):")
        joints = list(rows[0][1]) if rows else []
        print(f"{'':<9}" + "".join(f"{j:>10}" for j in joints))
        for u, v in rows[:8]:
            print(f"{u:<9}" + "".join(f"{v[j]:>+10.4f}" for j in joints))
    worst = sorted(doc["per_configuration"], key=lambda r: -(r["whitened_residual"] or 0))[:3]
    print("largest residuals: " + ", ".join(f"joint set {r['joint_set']} ({r['placement']}) "
                                            f"{r['residual_m'] * 1e6:.1f} um" for r in worst))
    return 0 if res.ok else 3


def cmd_report(args) -> int:
    from ..core.model import load_model
    from ..report.html import STEPS, write_report
    from .progress import Progress
    # The page shows an offsets fit; an option it would not use is refused, not silently dropped.
    if args.model_scope != "offsets" or args.reference_length_m is not None:
        raise InputError("report fits the joint offsets only: --model-scope full and --reference-length-m are for "
                         "identify and validate")
    model = load_model(args.model)
    config = _config(args, model)
    with Progress("report", STEPS) as bar:
        index, res = write_report(args.bag, args.output, model, config, folds=args.folds,
                                  progress=lambda done, _n: bar.update(done), noise=args.noise_measured)
    print(f"report written: {index}")
    if not res.ok:                # as identify: the report says why the result is not usable
        print(f"dual-psd-calib report: the result is not usable: {'; '.join(res.warnings)}", file=sys.stderr)
    return 0 if res.ok else 3


def cmd_design(args) -> int:
    from ..core.design import AIMER_DESIGN, optimise_design, predicted_std, trace_design
    from ..core.jointsets import JointSets
    from ..core.kinematics import beam
    from ..core.model import load_model
    from ..io.results import dumps
    from .progress import Progress
    if args.cell:
        from ..sim.simcell import load_cell
        cell = load_cell(args.cell)
        model = cell.model
        labels = [p.label for p in cell.placements]
        if args.placement and args.placement not in labels:
            raise InputError(f"--placement {args.placement}: not in the cell (has {', '.join(labels)})")
        pl = cell.placement(args.placement) if args.placement else cell.placements[0]
        q_first = cell.first_aimed_pose(pl)
        default = cell.design
    else:
        if args.first_pose is None:
            raise InputError("give --first-pose Q1 .. Q6 [rad] (the readings at the placement's first aimed pose) "
                             "or --cell")
        model = load_model(args.model)
        q_first = np.asarray(args.first_pose, dtype=float)
        if not np.isfinite(q_first).all():
            raise InputError("--first-pose: the six readings must be finite numbers [rad]")
        default = AIMER_DESIGN
    if not model.within_limits(q_first, 0.0):
        raise InputError("--first-pose is outside the model's joint limits")
    if args.check:
        return _check_design(args, model, q_first, default)
    from ..core.identification import IdentificationConfig, structural_base_parameters
    config = IdentificationConfig()
    if args.model_scope == "full":
        # The Cramer-Rao bound of the base parameters a rich design identifies on this model.
        ref = structural_base_parameters(model)
        if ref is None:
            raise InputError("--model-scope full: no reference design to choose the base parameters on this model")
        config = IdentificationConfig(parameters=ref.names)
    with Progress("designs", 30) as bar:
        choice = optimise_design(model, q_first, levels=(args.levels[0], args.levels[1]), criterion=args.criterion,
                                 config=config, progress=lambda done, _n: bar.update(done))
    o, d = beam(model, q_first)
    base = trace_design(model, o, d, q_first, default)
    base_std = predicted_std(model, JointSets(base.q_rad, ("p",) * len(base.q_rad)), np.zeros(6), model.laser,
                             config) if not base.skipped and len(base.q_rad) >= 3 else None
    # The offsets in degrees; the full scope's geometry is in the base parameters' own SI units.
    choice.predicted_std = {k: v for k, v in choice.predicted_std.items() if k.startswith("delta_")}
    if base_std is not None:
        base_std = {k: v for k, v in base_std.items() if k.startswith("delta_")}
    s_list = [round(float(v), 6) for v in choice.design.s_m]
    phi_list = [round(float(v), 6) for v in choice.design.phi_rad]
    doc = {"criterion": choice.criterion, "model_scope": args.model_scope, "design_s_m": s_list,
           "design_phi_rad": phi_list,
           "predicted_std_deg": {k: float(np.degrees(v)) for k, v in choice.predicted_std.items()},
           "default_design_predicted_std_deg": None if base_std is None else
           {k: float(np.degrees(v)) for k, v in base_std.items()},
           "reachable_candidates": sum(1 for c in choice.candidates if c[2] is not None),
           "candidates": len(choice.candidates),
           "aimer_parameters": f"-p design_s_m:=[{','.join(map(str, s_list))}] "
                               f"-p design_phi_rad:=[{','.join(map(str, phi_list))}]"}
    if args.json:
        print(dumps(doc))
        return 0
    print(f"best {choice.criterion}-optimal grid of {len(choice.candidates)} candidates "
          f"({doc['reachable_candidates']} reachable within the joint limits):")
    print(f"  s   = {', '.join(f'{v * 1e3:+.0f}' for v in s_list)} mm")
    print(f"  phi = {', '.join(f'{np.degrees(v):+.0f}' for v in phi_list)} deg")
    print(f"{'':<9}{'predicted 1-sigma [deg]':>25}{'default design':>16}")
    for k, v in doc["predicted_std_deg"].items():
        other = "unreachable" if base_std is None else f"{np.degrees(base_std[k]):.5f}"
        print(f"{k:<9}{v:>25.5f}{other:>16}")
    print(f"for the aimer: ros2 run dual_psd_calib aimer --ros-args {doc['aimer_parameters']}")
    return 0


def _check_design(args, model, q_first, default) -> int:
    """design --check: the aimer's /aimer/check_campaign, offline."""
    from ..core.design import PoseDesign, check_design
    from ..io.results import dumps
    design = PoseDesign(s_m=tuple(args.s_m) if args.s_m else default.s_m,
                        phi_rad=tuple(args.phi_rad) if args.phi_rad else default.phi_rad)
    check = check_design(model, q_first, design)
    if args.json:
        print(dumps({"design_s_m": list(design.s_m), "design_phi_rad": list(design.phi_rad), **check.to_dict()}))
    else:
        print(check.summary())
    return 0 if check.predicted_std is not None else 3


def cmd_bag_info(args) -> int:
    from ..core.model import load_model
    from ..errors import printable
    from ..io.bag import summarize
    from ..io.results import dumps
    model = load_model(args.model)
    info = summarize(args.bag, limits=(model.lower_rad, model.upper_rad))
    if args.json:
        print(dumps(info.to_dict()))
        return 0
    # Everything a bag says is shown escaped: a label or a topic must not drive the terminal.
    print(f"bag {printable(info.path)} ({info.storage}): {info.duration_s:.3f} s")
    for t in info.topics:
        print(f"  {printable(t.topic):<40} {printable(t.msgtype):<36} {t.count:>8} messages")
    n = sum(info.joint_sets_per_placement.values())
    print(f"joint sets: {n} in {len(info.joint_sets_per_placement)} placement(s)" +
          "".join(f"\n  {printable(label)}: {k}" for label, k in info.joint_sets_per_placement.items()))
    for why in info.skipped:
        print(f"warning: {why}")
    for sp in info.spots:
        radius = "no valid spot" if sp.mean_radius_m is None else \
            f"|spot| mean {sp.mean_radius_m * 1e6:.1f} um, max {sp.max_radius_m * 1e6:.1f} um"
        print(f"spots {printable(sp.topic)}: {sp.count} samples, {100 * sp.valid_fraction:.1f} % valid, {radius}")
    for k, v in info.custom_data.items():
        lines = v.splitlines() or [""]
        shown = lines[0] if len(lines[0]) <= 100 else lines[0][:97] + "..."
        more = f" ... ({len(lines)} lines)" if len(lines) > 1 else ""
        print(f"custom data {printable(k)}: {printable(shown)}{more}")
    if info.recovered:
        print(f"note: {info.recovered} (the recorder was not shut down cleanly)")
    return 0


def cmd_noise(args) -> int:
    from ..io.results import dumps
    from ..io.streams import measure_noise
    measured = measure_noise(args.bag, args.window_s)
    est = measured.estimate
    missing = est.missing
    if args.json:
        print(dumps(measured.to_dict()))
    else:
        print(_noise_text(measured))
    if missing:
        print(f"dual-psd-calib noise: {' and '.join(missing)} not measurable from this bag (see the notes)",
              file=sys.stderr)
        return 3
    return 0


def _noise_text(measured) -> str:
    """The noise command's tables."""
    from ..errors import printable
    est = measured.estimate
    src = "the recorder's settle_window_s" if measured.window_source == "bag" else "--window-s"
    out = [f"noise of {printable(measured.bag)}: {est.windows} of {measured.joint_sets} joint sets' settle windows "
           f"({measured.settle_window_s:.3g} s, {src}); per sample, 1-sigma"]

    def um(v):
        return "-" if v is None else f"{v * 1e6:.3f}"
    if est.spots:
        out.append(f"{'spots':<8}{'rate [Hz]':>10}{'samples':>9}{'x [um]':>9}{'x flat':>9}{'y [um]':>9}"
                   f"{'y flat':>9}{'density [um/rtHz]':>19}{'aim offset rms [um]':>21}")
        for sp in est.spots:
            rate = "-" if sp.rate_hz is None else f"{sp.rate_hz:.1f}"
            out.append(f"{sp.name:<8}{rate:>10}{sp.samples:>9}{um(sp.x.sigma):>9}{um(sp.x.flat_sigma):>9}"
                       f"{um(sp.y.sigma):>9}{um(sp.y.flat_sigma):>9}{um(sp.density_m_per_rt_hz):>19}"
                       f"{um(sp.aim_offset_rms_m):>21}")
    if est.joints:
        out.append(f"{'joint':<10}{'rate [Hz]':>10}{'samples':>9}{'sigma [urad]':>14}{'[deg]':>11}"
                   f"{'per set [urad]':>16}  resolution")
        for j in est.joints:
            rate = "-" if j.rate_hz is None else f"{j.rate_hz:.1f}"
            sig = "-" if j.sigma_rad is None else f"{j.sigma_rad * 1e6:.3f}"
            deg = "-" if j.sigma_rad is None else f"{np.degrees(j.sigma_rad):.3g}"
            per_set = "-" if j.sigma_set_rad is None else f"{j.sigma_set_rad * 1e6:.3f}"
            res = (f"{j.resolution_rad:.4g} rad ({np.degrees(j.resolution_rad):.3g} deg), {j.resolution_note}"
                   if j.resolution_rad is not None else j.resolution_note)
            out.append(f"{printable(j.name):<10}{rate:>10}{j.samples:>9}{sig:>14}{deg:>11}{per_set:>16}  {res}")
    if est.sigma_psd_sample_m is not None and est.sigma_q_sample_rad is not None:
        out.append(f"per sample: {est.sigma_psd_sample_m:.3g} m (spots), {est.sigma_q_sample_rad:.3g} rad (joints)")
    if est.sigma_psd_m is not None and est.sigma_q_rad is not None:
        out.append("parameters to use, per joint set (the spots' aim offsets; the window mean's reading noise): "
                   f"sigma_psd_m = {est.sigma_psd_m:.3g} m, sigma_q_rad = {est.sigma_q_rad:.3g} rad "
                   f"(identify --noise-from-bag, or --sigma-psd-um {est.sigma_psd_m * 1e6:.3g} --sigma-q-deg "
                   f"{np.degrees(est.sigma_q_rad):.3g}; calibration_service -p sigma_psd_m:={est.sigma_psd_m:.3g} "
                   f"-p sigma_q_rad:={est.sigma_q_rad:.3g})")
    out += [f"note: {n}" for n in est.notes]
    if measured.skipped_joint_states:
        out.append(f"note: {measured.skipped_joint_states} joint_states messages in the windows without the six "
                   "joints (another publisher's?) left out")
    if measured.recovered:
        out.append(f"note: {measured.recovered} (the recorder was not shut down cleanly)")
    return "\n".join(out)


def cmd_fake_device(args) -> int:
    from ..nodes.fake_psd_device import main as node_main
    ros = ["--ros-args", "-p", f"frame_format:={args.format}", "-p", f"rate_hz:={float(args.rate)!r}",
           "-p", f"corrupt_fraction:={float(args.corrupt_fraction)!r}"]
    for name in ("cell", "placement", "link"):
        value = getattr(args, name)
        if value:
            ros += ["-p", f"{'cell_file' if name == 'cell' else name}:={value}"]
    return node_main(["fake_psd_device", *ros, *args.ros_args[1:]])


def cmd_replay(args) -> int:
    from .replay import cmd_replay as run
    if not (np.isfinite(args.rate) and args.rate > 0):
        raise InputError(f"--rate must be a positive number, got {args.rate}")
    return run(args)


def _take_ctrl_c() -> None:
    """Ctrl-C is how one leaves the live view: make sure it arrives, whatever the parent process left us
    (signal masks and ignored signals are inherited across exec; Python keeps an inherited SIG_IGN)."""
    import signal
    import threading
    if threading.current_thread() is threading.main_thread():
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT, signal.SIGTERM, signal.SIGHUP, signal.SIGTSTP,
                                                    signal.SIGCONT})
        signal.signal(signal.SIGINT, signal.default_int_handler)


def cmd_watch(args) -> int:
    from .watch import Loop, Screen, Watcher, glyphs_for, live, once
    for name in ("rate", "stale_s", "timeout_s"):
        v = getattr(args, name)
        if not (np.isfinite(v) and v > 0):
            raise InputError(f"--{name.replace('_', '-')} must be a positive number, got {v}")
    if args.rate > 50:
        raise InputError(f"--rate {args.rate:g}: at most 50 frames per second")
    if args.cell and args.half_width_m:
        raise InputError("--half-width-m or --cell, not both")
    if args.cell:
        from ..sim.simcell import load_cell
        device = load_cell(args.cell).device
        half_widths = (device.psd1.half_width_m, device.psd2.half_width_m)
    else:
        given = args.half_width_m or [5e-3]             # psd_driver's default active area
        if len(given) > 2 or not all(np.isfinite(v) and 0 < v < 1 for v in given):
            raise InputError("--half-width-m: one or two half sides (PSD1, PSD2) in metres, each in (0, 1)")
        half_widths = (given[0], given[-1])
    from ..core.model import load_model
    model = load_model(args.model)
    try:
        from ..nodes.watch_feed import WatchFeed
    except ImportError as exc:
        raise InputError(f"watch needs ROS 2 (rclpy and the common interfaces): {exc}") from None
    from .graph import stop_on_termination
    topics = {"joint_states": args.joint_states, "psd1": args.psd1_spot, "psd2": args.psd2_spot,
              "progress": f"{args.aimer}/progress", "diagnostics": args.diagnostics}
    _take_ctrl_c()
    stop_on_termination()                          # SIGTERM / SIGHUP unwind as Ctrl-C: the terminal is restored
    feed = WatchFeed(args.namespace, topics, args.ros_args[1:])
    try:
        watcher = Watcher(model.joint_names, half_widths, topics=feed.topic_names(), aimer_node=args.aimer,
                          namespace=feed.node.get_namespace(), period_s=1.0 / args.rate, stale_s=args.stale_s)
        loop = Loop(watcher, lambda: feed.poll(watcher), glyphs_for(sys.stdout, args.ascii))
        if args.once:
            return once(loop, args.timeout_s)
        try:
            return live(loop, Screen())
        except KeyboardInterrupt as exc:       # Ctrl-C is how one leaves a live view; a signal is not
            termination_taken()
            signum = getattr(exc, "signum", 2)
            return 0 if signum == 2 else 128 + signum
    finally:
        feed.close()


def cmd_paper(args) -> int:
    from ..cli.paper_report import run
    return run(args)


def cmd_demo(args) -> int:
    from .demo import cmd_demo as run
    return run(args)


def cmd_simulate(args) -> int:
    from ..core.design import predicted_std
    from ..core.identification import IdentificationConfig, identify_scope
    from ..io.results import dumps, result_dict
    from ..sim.simcell import load_cell, simulate_campaign

    t0 = time.monotonic()
    if args.seed is not None and args.seed < 0:
        raise InputError(f"--seed must be a whole number >= 0, got {args.seed}")
    cell = load_cell(args.cell)
    if args.bag and Path(args.bag).exists():
        raise InputError(f"{args.bag} exists already; not overwriting")
    campaign = simulate_campaign(cell, np.random.default_rng(args.seed if args.seed is not None else cell.seed))
    res = identify_scope(cell.model, campaign.joint_sets, None, args.model_scope)
    pred = predicted_std(cell.model, campaign.exact_joint_sets, cell.offsets_rad, cell.mount,
                         IdentificationConfig(parameters=res.parameters))
    if args.bag:
        from ..io.bag import write_joint_sets
        write_joint_sets(args.bag, campaign.joint_sets, storage=args.storage,
                         custom_data={"source": "dual-psd-calib simulate", "software_version": __version__,
                                      "robot_model": cell.model.name})
    wall = time.monotonic() - t0
    names = cell.model.joint_names
    errors = {names[i]: float(np.degrees(res.offsets_rad[i] - cell.offsets_rad[i])) for i in range(1, 6)}
    if args.json:
        doc = {
            "truth_offsets_deg": {names[i]: float(np.degrees(cell.offsets_rad[i])) for i in range(1, 6)},
            "result": result_dict(res, campaign.joint_sets),
            "errors_deg": errors,
            "predicted_std_deg": {names[i]: float(np.degrees(pred[f"delta_{i + 1}"])) for i in range(1, 6)},
            "skipped_design_points": {k: len(v) for k, v in campaign.skipped.items()},
            "wall_s": wall,
        }
        print(dumps(doc))
    else:
        print(f"simulated cell {cell.path}: {len(cell.placements)} placements, {len(campaign.joint_sets)} aimed joint "
              f"sets, encoder noise {np.degrees(cell.encoder_noise_rad):.4f} deg, "
              f"PSD noise {cell.psd_noise_m * 1e6:.1f} um")
        _print_result_table(res, truth_rad=cell.offsets_rad, predicted=pred)
        print(f"max |error| {max(abs(v) for v in errors.values()):.5f} deg; wall {wall:.2f} s")
        if args.bag:
            print(f"joint sets written to {args.bag}")
    return 0 if res.ok else 3


def _identification_options(p: argparse.ArgumentParser) -> None:
    """The options of an identification, shared by identify, validate and report (defaults: core's)."""
    from ..core.identification import LOSSES, METHODS, OPTION_DEFAULTS
    d = OPTION_DEFAULTS
    sigma_q = "the model's" if d["sigma_q_rad"] is None else f"{np.degrees(d['sigma_q_rad']):g}"
    p.add_argument("--model", help="robot model YAML (default: the packaged IRB120)")
    p.add_argument("--estimate-mount", action="store_true", default=d["estimate_mount"],
                   help="also identify the laser mount (b2, oy, oz)")
    p.add_argument("--method", choices=METHODS, default=d["method"],
                   help=f"residual: symmetric line deviations or the paper's ratios (default {d['method']})")
    p.add_argument("--sigma-q-deg", type=float, help=f"encoder noise per joint [deg] (default: {sigma_q})")
    p.add_argument("--sigma-psd-um", type=float, help=f"PSD spot noise [um] (default {d['sigma_psd_m'] * 1e6:g})")
    p.add_argument("--noise-from-bag", action="store_true", dest="noise_from_bag",
                   help="sigma_q and sigma_psd as measured in the bag's still windows (see the noise command)")
    p.add_argument("--psd1-clearance-m", type=float,
                   help=f"PSD1 distance beyond the closest laser position [m] (default {d['psd1_clearance_m']:g})")
    p.add_argument("--separation-m", type=float,
                   help=f"PSD1 to PSD2 distance of the device [m] (default {d['separation_m']:g})")
    p.add_argument("--loss", choices=LOSSES, default=d["loss"],
                   help=f"robust loss of each joint set's whitened residual: linear (least squares), huber or "
                        f"cauchy (default {d['loss']})")
    p.add_argument("--loss-scale", type=float, default=None,
                   help=f"where the robust loss leaves the quadratic, in noise sigmas (default {d['loss_scale']:g})")
    p.add_argument("--model-scope", choices=("offsets", "full"), default="offsets", dest="model_scope",
                   help="offsets: the joint zero offsets (default); full: the identifiable base parameters of "
                        "the geometric model and the laser mount")
    p.add_argument("--reference-length-m", type=float, dest="reference_length_m",
                   help="full scope: the measured a_2 [m], the length gauge (default: the model's)")


def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="dual-psd-calib", description=__doc__.splitlines()[0])
    ap.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    sub = ap.add_subparsers(dest="command", required=True)

    p = sub.add_parser("identify", help="identify joint offsets from a bag of aimed joint sets")
    p.add_argument("bag", help="rosbag2 directory (sqlite3 or mcap) or a single .mcap file")
    p.add_argument("--json", action="store_true", help="print the result as JSON (nothing else on stdout)")
    p.add_argument("--output", help="write the result YAML to this new file")
    p.add_argument("--urdf", help="write a URDF fragment with the calibrated joint origins to this new file")
    p.add_argument("--corrections", help="write the per-joint correction table (CSV) to this new file")
    p.add_argument("--output-model", dest="output_model",
                   help="write the calibrated robot model (schema of config/irb120.yaml) to this new file")
    p.add_argument("--force", action="store_true",
                   help="write --urdf / --corrections / --output-model even when the adequacy test fails")
    p.add_argument("--kinematics-yaml", dest="kinematics_yaml",
                   help="write the calibrated joint origins (x y z roll pitch yaw per joint, for a xacro) to this "
                        "new file")
    p.add_argument("--robot-urdf", dest="robot_urdf",
                   help="write the whole calibrated arm as a URDF (what /robot_description carries) to this new file")
    _identification_options(p)
    p.set_defaults(func=cmd_identify)

    p = sub.add_parser("validate", help="identify, then the projected beam spread before/after, per-configuration "
                                        "residuals and k-fold cross-validation")
    p.add_argument("bag", help="the bag (a rosbag2 directory or a .mcap / .db3 file)")
    p.add_argument("--folds", type=int, default=3, help="cross-validation folds (default 3)")
    p.add_argument("--seed", type=int, default=0, help="seed of the fold assignment (default 0)")
    p.add_argument("--json", action="store_true", help="print one JSON object (nothing else on stdout)")
    _identification_options(p)
    p.set_defaults(func=cmd_validate)

    p = sub.add_parser("report", help="a self-contained HTML report (PNG figures) of a bag's calibration")
    p.add_argument("bag", help="the bag (a rosbag2 directory or a .mcap / .db3 file)")
    p.add_argument("--output", required=True, help="the report directory (must not exist)")
    p.add_argument("--folds", type=int, default=3, help="cross-validation folds (default 3)")
    _identification_options(p)
    p.set_defaults(func=cmd_report)

    p = sub.add_parser("design", help="suggest the (s, phi) pose design with the smallest predicted std, from a "
                                      "placement's first aimed pose (for the aimer's design parameters)")
    p.add_argument("--first-pose", type=float, nargs=6, metavar="Q", help="readings at the first aimed pose [rad]")
    p.add_argument("--cell", help="or: a sim cell YAML, and its placement's first aimed pose")
    p.add_argument("--placement", help="with --cell: the placement label (default: the first)")
    p.add_argument("--model", help="robot model YAML (default: the packaged IRB120)")
    p.add_argument("--levels", type=int, nargs=2, default=(3, 3), metavar=("N_S", "N_PHI"),
                   help="grid points along s and phi (default 3 3)")
    p.add_argument("--criterion", choices=("A", "D"), default="A",
                   help="A: smallest sum of variances (default); D: smallest determinant")
    p.add_argument("--check", action="store_true",
                   help="walk a design (--s-m/--phi-rad, default the aimer's or the cell's) from the first pose on "
                        "the nominal model without optimising: reachable and unreachable points, predicted 1-sigma "
                        "(exit 3 when it cannot identify the offsets), as /aimer/check_campaign does")
    p.add_argument("--s-m", type=float, nargs="+", metavar="S", help="with --check: the design's slides [m]")
    p.add_argument("--phi-rad", type=float, nargs="+", metavar="PHI", help="with --check: the design's rolls [rad]")
    p.add_argument("--model-scope", choices=("offsets", "full"), default="offsets", dest="model_scope",
                   help="the parameters whose Cramer-Rao bound is minimised (default offsets)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.set_defaults(func=cmd_design)

    p = sub.add_parser("bag", help="look into a bag")
    bag_sub = p.add_subparsers(dest="bag_command", required=True)
    b = bag_sub.add_parser("info", help="topics, time span, joint sets per placement, spot statistics")
    b.add_argument("bag", help="rosbag2 directory (sqlite3 or mcap) or a single .mcap file")
    b.add_argument("--json", action="store_true", help="print the summary as JSON")
    b.add_argument("--model", help="robot model YAML whose joint limits screen the joint sets "
                                   "(default: the packaged IRB120)")
    b.set_defaults(func=cmd_bag_info)

    p = sub.add_parser("noise", help="measure the spot and joint reading noise (and the joints' resolution) in the "
                                     "raw streams of a recorder's bag, over the settle windows where the arm was still")
    p.add_argument("bag", help="the bag (a rosbag2 directory or a .mcap / .db3 file), recorded with record_streams")
    p.add_argument("--json", action="store_true", help="print one JSON object (nothing else on stdout)")
    p.add_argument("--window-s", type=float, dest="window_s",
                   help="settle window [s] before each joint set's stamp (default: the recorder's, from the bag)")
    p.set_defaults(func=cmd_noise)

    p = sub.add_parser("paper", help="reproduce the paper's simulation (Section III, Tables 2 and 3)")
    p.add_argument("--json", action="store_true", help="print the numbers as JSON")
    p.set_defaults(func=cmd_paper)

    p = sub.add_parser("demo",
                       help="the simulated cell end to end: every node its own process, on a private ROS domain")
    p.add_argument("--cell", help="sim cell YAML (default: the packaged config/sim_cell.yaml)")
    p.add_argument("--json", action="store_true", help="print one JSON object (nothing else on stdout)")
    p.add_argument("--psd", choices=("sim", "serial"), default="sim",
                   help="psd_driver's source: its virtual device (sim), or the fake device on a pty read "
                        "by the serial driver (serial)")
    p.add_argument("--model-scope", choices=("offsets", "full"), default="offsets", dest="model_scope",
                   help="calibration_service's model scope; with full, the offsets-only fit is shown beside")
    p.add_argument("--optimise-design", action="store_true", dest="optimise_design",
                   help="the aimer chooses each placement's (s, phi) extents from its first aimed pose")
    p.add_argument("--no-acquire", action="store_false", dest="rough_start",
                   help="start each placement near the line (the operator's start pose) instead of from a rough "
                        "pose the aimer acquires from")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("fake-device", help="the dual-PSD device simulated on a pseudo-terminal (prints its "
                                           "path), driven by the sim cell; for psd_driver mode serial")
    p.add_argument("--cell", help="sim cell YAML (default: the packaged config/sim_cell.yaml)")
    p.add_argument("--placement", help="device placement label (default: the cell's first)")
    p.add_argument("--rate", type=float, default=500.0, help="frames per second (default 500)")
    p.add_argument("--format", choices=("psd2", "quadrant"), default="psd2", help="frame format (default psd2)")
    p.add_argument("--corrupt-fraction", type=float, default=0.0, dest="corrupt_fraction",
                   help="fraction of lines damaged on purpose (default 0)")
    p.add_argument("--link", help="also make this symlink point at the pty")
    p.set_defaults(func=cmd_fake_device)

    p = sub.add_parser("replay", help="replay a bag into a fresh calibration_service (private ROS domain) and "
                                      "identify, as the live graph did")
    p.add_argument("bag", help="the bag (a rosbag2 directory or a .mcap / .db3 file)")
    p.add_argument("--rate", type=float, default=1.0, help="replay speed, x real time (default 1)")
    p.add_argument("--json", action="store_true", help="print one JSON object (nothing else on stdout)")
    p.set_defaults(func=cmd_replay)

    p = sub.add_parser("watch", help="the cell live in the terminal: both spots in their squares, the aimer's state "
                                     "and progress, the joint readings, /diagnostics (q or Ctrl-C quits)")
    p.add_argument("--namespace", default="/", help="namespace the graph runs in (default /); relative topic "
                                                     "names below resolve in it")
    p.add_argument("--joint-states", default="joint_states", dest="joint_states",
                   help="sensor_msgs/JointState topic (default joint_states)")
    p.add_argument("--psd1-spot", default="psd1/spot", dest="psd1_spot", help="PSD1 spot topic (default psd1/spot)")
    p.add_argument("--psd2-spot", default="psd2/spot", dest="psd2_spot", help="PSD2 spot topic (default psd2/spot)")
    p.add_argument("--aimer", default="aimer", help="the aimer's node name: its <name>/progress topic and its "
                                                     "'<name>: servo' diagnostics (default aimer)")
    p.add_argument("--diagnostics", default="/diagnostics", help="diagnostics topic (default /diagnostics)")
    p.add_argument("--model", help="robot model YAML, for the joint names (default: the packaged IRB120)")
    p.add_argument("--half-width-m", type=float, nargs="+", dest="half_width_m", metavar="M",
                   help="half side of the PSDs' square active areas [m], one for both or PSD1 PSD2 "
                        "(default 0.005, psd_driver's psd1/2_half_width_m)")
    p.add_argument("--cell", help="or: the sensor size of a sim cell YAML's device")
    p.add_argument("--rate", type=float, default=5.0, help="frames per second (default 5)")
    p.add_argument("--stale-s", type=float, default=1.0, dest="stale_s",
                   help="a stream whose newest message is older than this is flagged STALE [s] (default 1)")
    p.add_argument("--once", action="store_true",
                   help="print one frame (once every stream and the aimer were heard, or after --timeout-s) and "
                        "exit: 0 when joint states and both spots are fresh, 3 when not")
    p.add_argument("--timeout-s", type=float, default=5.0, dest="timeout_s",
                   help="with --once: the longest wait for data [s] (default 5)")
    p.add_argument("--ascii", action="store_true", help="plain ASCII instead of box-drawing characters")
    p.set_defaults(func=cmd_watch)

    p = sub.add_parser("simulate", help="offline simulation + identification of a sim cell")
    p.add_argument("--cell", help="sim cell YAML (default: the packaged config/sim_cell.yaml)")
    p.add_argument("--json", action="store_true", help="print one JSON object")
    p.add_argument("--seed", type=int, help="noise seed (default: the cell's)")
    p.add_argument("--bag", help="also write the simulated joint sets to this new bag")
    p.add_argument("--storage", choices=("sqlite3", "mcap"), default="sqlite3", help="bag storage (default sqlite3)")
    p.add_argument("--model-scope", choices=("offsets", "full"), default="offsets", dest="model_scope",
                   help="offsets (default) or full: identify the base parameters of the geometric model too")
    p.set_defaults(func=cmd_simulate)
    return ap


def main(argv: list[str] | None = None) -> int:
    argv_given = argv is not None
    argv = list(sys.argv[1:] if argv is None else argv)
    # fake-device and watch run a node: everything from --ros-args on is for rclpy (argparse would refuse it).
    ros_args = argv[argv.index("--ros-args"):] if "--ros-args" in argv else []
    parser = build_parser()
    args = parser.parse_args(argv[:len(argv) - len(ros_args)])
    if ros_args and args.command not in ("fake-device", "watch"):
        parser.error(f"--ros-args: only for fake-device and watch, not {args.command}")
    args.ros_args = ros_args
    keep_heap_top()
    if not argv_given:
        # A program, not a test calling main(): Ctrl-C is taken like SIGTERM, so that one which C code turns
        # into another error is still a Ctrl-C at the edge (graph.termination_received).
        take_ctrl_c_too()
    return run_command(args.command, lambda: args.func(args))


def run_command(command: str, run: Callable[[], int]) -> int:
    """Run one command: the one edge where what it raises becomes one line on stderr and an exit code."""
    try:
        return run()
    except CalibError as exc:
        print(f"dual-psd-calib {command}: error: {exc}", file=sys.stderr)
        return exc.exit_code
    except KeyboardInterrupt as exc:
        return _stopped(command, getattr(exc, "signum", 2))   # graph.Terminated: its signal
    except Exception as exc:  # the one edge where a bug must not become a traceback (BLE001: it re-raises)
        signum = termination_received()
        if signum is not None:          # the signal's Terminated, turned into another error by C code
            return _stopped(command, signum)
        if os.environ.get("DUAL_PSD_CALIB_DEBUG"):
            raise
        print(f"dual-psd-calib {command}: internal error ({type(exc).__name__}: {exc}); "
              "set DUAL_PSD_CALIB_DEBUG=1 for the traceback and please report it", file=sys.stderr)
        return 1


def _stopped(command: str, signum: int) -> int:
    termination_taken()
    print(f"dual-psd-calib {command}: {'interrupted' if signum == 2 else 'terminated'}", file=sys.stderr)
    return 128 + signum


if __name__ == "__main__":
    sys.exit(main())
