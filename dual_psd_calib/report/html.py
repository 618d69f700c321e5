"""``dual-psd-calib report BAG --output DIR``: a self-contained HTML report with PNG figures.

:func:`build_report` identifies, validates and cross-validates the bag's
joint sets, draws the figures and writes ``DIR/index.html`` and
``DIR/figures/*.png``. ``DIR`` must not exist: a report is never written
over another one. The page checks on load that every figure decoded and
says so in ``<body data-figures="loaded/total">`` (a browser test reads it).
"""

from __future__ import annotations

import html
import math
import os
import shutil
import tempfile
from collections.abc import Callable
from datetime import datetime, timezone
from pathlib import Path

import numpy as np

from .. import __version__
from ..core.identification import IdentificationConfig, bias_budget
from ..core.model import RobotModel
from ..core.validation import (
    cross_validate,
    cross_validation_problem,
    cross_validation_problem_of_k,
    design_coverage,
    per_configuration,
    validate,
)
from ..errors import CalibError, InputError, one_line
from ..io.bag import identify_bag, read_custom_data
from ..io.outputs import Z95
from ..io.streams import measure_noise
from . import figures

__all__ = ["build_report", "write_report"]

STEPS = 8


def _table(head: list[str], rows: list[list[str]]) -> str:
    h = "".join(f"<th>{html.escape(c)}</th>" for c in head)
    body = "".join("<tr>" + "".join(f"<td>{c}</td>" for c in r) + "</tr>" for r in rows)
    return f"<table><thead><tr>{h}</tr></thead><tbody>{body}</tbody></table>"


def build_report(bag: str | Path, output: str | Path, model: RobotModel, config: IdentificationConfig | None = None,
                 *, folds: int = 3, progress: Callable[[int, int], None] | None = None) -> Path:
    """Write the report of ``bag`` into the new directory ``output``; returns index.html's path."""
    return write_report(bag, output, model, config, folds=folds, progress=progress)[0]


def write_report(bag: str | Path, output: str | Path, model: RobotModel, config: IdentificationConfig | None = None,
                 *, folds: int = 3, progress: Callable[[int, int], None] | None = None, noise=None):
    """:func:`build_report`, returning (index.html's path, the identification result) for the exit code.

    ``noise``: the bag's measured noise (io.streams.BagNoise) if the caller has it; else it is measured
    here, and the report says why when the bag does not allow it.
    """
    out = Path(output)
    if folds < 2:                         # the user's argument, refused as validate refuses it
        raise InputError(cross_validation_problem_of_k(folds))
    if out.exists() or out.is_symlink():
        raise InputError(f"{out} exists already; not overwriting (choose another --output)")
    if not out.parent.is_dir():
        raise InputError(f"{out.parent}: no such directory for the report")
    config = config or IdentificationConfig.from_options()
    step = [0]

    def tick():
        step[0] += 1
        if progress is not None:
            progress(step[0], STEPS)

    screened, res = identify_bag(bag, model, config)       # as identify and validate: the same warnings
    data = screened.data
    custom = read_custom_data(bag)
    if noise is None:
        try:
            noise = measure_noise(bag)
        except CalibError as exc:             # a bag without raw streams is still a bag to report on
            noise = str(exc)
    tick()
    rep = validate(model, data, res)
    rows = per_configuration(res, data)
    budget = bias_budget(model, data, res, config) if res.method == "symmetric" else None
    tick()
    cv_problem = cross_validation_problem(data, folds)
    cv = None if cv_problem else cross_validate(model, data, config, folds, rng=np.random.default_rng(0))
    tick()
    cov = design_coverage(model, data, res)
    span = model.upper_rad - model.lower_rad
    q_norm = (data.q_rad - model.lower_rad) / np.where(span > 0, span, 1.0)
    tick()

    try:
        # A fresh directory beside DIR, created here: nothing of anyone else's is deleted on failure.
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".partial", dir=out.parent))
    except OSError as exc:
        raise InputError(f"cannot write the report beside {out}: {exc.strerror}") from None
    try:
        os.chmod(tmp, 0o755)
        (tmp / "figures").mkdir()
        figs = []
        figures.spread(rep.before, rep.after, tmp / "figures" / "spread.png")
        figs.append(("spread.png", "Projected beam origins per placement, before and after calibration "
                                   "(the paper's Figure 4)"))
        figures.residuals(rows, data.placement_labels, config.outlier_threshold, tmp / "figures" / "residuals.png")
        figs.append(("residuals.png", "Residual of each joint set, by placement"))
        tick()
        names = list(res.parameters)
        is_delta = [p.startswith("delta_") for p in names]
        std = np.array([math.degrees(s) if d else s for s, d in zip(res.std, is_delta)])
        units = ["deg" if d else ("m" if p in ("oy", "oz") else "1") for p, d in zip(names, is_delta)]
        figures.parameters(names, std, units, res.correlation, tmp / "figures" / "parameters.png")
        figs.append(("parameters.png", "Parameter 1-sigma and correlation matrix"))
        figures.coverage(cov["s_m"], cov["phi_rad"], cov["placement_index"], data.placement_labels, q_norm,
                         model.joint_names, tmp / "figures" / "coverage.png")
        figs.append(("coverage.png", "The design's coverage of (s, phi) and of joint space"))
        tick()
        if cv is not None:
            figures.cross_validation(cv.held_out_before_m, cv.held_out_after_m, tmp / "figures" / "cv.png")
            figs.append(("cv.png", f"{cv.k}-fold cross-validation: spread of the held-out joint sets"))
        tick()
        page = _page(bag, model, data, res, rep, rows, cv, cv_problem, figs, custom, budget,
                     _noise_html(noise, config, model))
        (tmp / "index.html").write_text(page, encoding="utf-8")
        if out.exists() or out.is_symlink():  # rename would replace an empty directory made meanwhile
            raise InputError(f"{out} exists already; not overwriting (choose another --output)")
        tmp.rename(out)                       # the report appears whole, or not at all
    except OSError as exc:                    # a full disk, a directory gone: nothing half-written is left
        shutil.rmtree(tmp, ignore_errors=True)
        raise InputError(f"cannot write the report {out}: {exc.strerror or one_line(exc)}") from None
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    tick()
    return out / "index.html", res


def _um(v) -> str:
    return "—" if v is None else f"{v * 1e6:.3f}"


def _noise_html(noise, config: IdentificationConfig, model: RobotModel) -> str:
    """The measured noise of the bag's still windows, beside what the fit assumed."""
    sq = config.sigma_q_for(model)
    used = (f"<p>This fit assumed sigma_psd_m = {config.sigma_psd_m:.3g} m ({config.sigma_psd_m * 1e6:.3f} µm) and "
            f"sigma_q_rad = {sq:.3g} rad ({math.degrees(sq):.3g} deg).</p>")
    if isinstance(noise, str):
        return f"<h2>Measured noise</h2><p>not measurable from this bag: {html.escape(noise)}</p>{used}"
    est = noise.estimate
    spots = [[s.name, "—" if s.rate_hz is None else f"{s.rate_hz:.1f}", str(s.samples), _um(s.x.sigma),
              _um(s.x.flat_sigma), _um(s.y.sigma), _um(s.y.flat_sigma), _um(s.aim_offset_rms_m)] for s in est.spots]
    joints = [[html.escape(j.name), "—" if j.rate_hz is None else f"{j.rate_hz:.1f}", str(j.samples),
               "—" if j.sigma_rad is None else f"{j.sigma_rad * 1e6:.3f}",
               html.escape(f"{j.resolution_rad:.4g} rad" if j.resolution_rad is not None else j.resolution_note)]
              for j in est.joints]
    params = "" if est.sigma_psd_m is None or est.sigma_q_rad is None else (
        f"<p>Measured parameters, per joint set: sigma_psd_m = {est.sigma_psd_m:.3g} m (the spots' aim offsets), "
        f"sigma_q_rad = {est.sigma_q_rad:.3g} rad (a window mean's reading noise; a floor) "
        "(<code>identify --noise-from-bag</code> uses them).</p>")
    notes = "".join(f"<li>{html.escape(n)}</li>" for n in est.notes)
    return (f"<h2>Measured noise</h2><p>Per sample, 1-sigma, over {est.windows} settle windows of "
            f"{noise.settle_window_s:.3g} s (the arm still); 'flat': from the flat part of the spectrum.</p>"
            + (_table(["PSD", "rate [Hz]", "samples", "x [µm]", "x flat [µm]", "y [µm]", "y flat [µm]",
                       "aim offset rms [µm]"], spots) if spots else "")
            + (_table(["joint", "rate [Hz]", "samples", "sigma [µrad]", "resolution"], joints) if joints else "")
            + params + used + f"<ul>{notes}</ul>")


def _page(bag, model, data, res, rep, rows, cv, cv_problem, figs, custom, budget=None, noise_html="") -> str:
    names = model.joint_names
    offsets = []
    for i in range(6):
        p = f"delta_{i + 1}"
        v = math.degrees(res.offsets_rad[i])
        if p in res.parameters:
            sd = math.degrees(res.std_of(p))
            offsets.append([names[i], f"{v:+.5f}", f"{sd:.5f}", f"[{v - Z95 * sd:+.5f}, {v + Z95 * sd:+.5f}]"])
        else:
            offsets.append([names[i], f"{v:+.5f}", "fixed", "—"])
    spread_rows = [[html.escape(lab), f"{rep.before[lab].std_radius_m * 1e6:.1f}",
                    f"{rep.after[lab].std_radius_m * 1e6:.2f}", f"{rep.after[lab].max_radius_m * 1e6:.2f}"]
                   for lab in rep.after]
    obs = [[k, f"{v:.4g}"] for k, v in res.observability.items()] + [["condition number",
                                                                      f"{res.condition_number:.1f}"]]
    outl = [[str(o["joint_set"]), html.escape(o["placement"]), f"{o['whitened_residual']:.1f}",
             f"{o['weight']:.3f}"] for o in res.outlier_report(data)]
    warn = "".join(f"<li>{html.escape(w)}</li>" for w in res.warnings) or "<li>none</li>"
    a = res.adequacy
    adequacy_html = "<p>not tested (no noise model for this method)</p>" if a is None else (
        f"<p>chi-square {a['statistic']:.1f} for {a['dof']} degrees of freedom, 99.9 % threshold "
        f"{a['threshold']:.1f}: <b>{'passed' if a['passed'] else 'FAILED'}</b> (variance factor "
        f"{res.variance_factor:.2f}; the 1-sigma scaled by its square root is what the residual says)</p>")
    budget_html = ""
    if budget:
        est = [i for i, p in enumerate(res.parameters) if p.startswith("delta_")]
        ranked = sorted(budget.items(), key=lambda kv: -float(np.abs(kv[1][est]).max()))[:10]
        budget_html = ("<h2>Bias budget</h2><p>The bias of each offset [deg] per 0.1 mm of a length or 0.01 deg of an "
                       "angle that this fit does not estimate (largest 10, linearised at the fit): what the robot's "
                       "tolerances cost with this model.</p>" + _table(
                           ["parameter"] + [names[int(res.parameters[i].split("_")[1]) - 1] for i in est],
                           [[html.escape(u)] + [f"{math.degrees(v[i]):+.4f}" for i in est] for u, v in ranked]))
    cv_html = f"<h2>Cross-validation</h2><p>left out: {html.escape(cv_problem)}</p>"
    if cv is not None:
        cv_rows = [[str(i + 1), str(len(cv.folds[i])), f"{cv.held_out_before_m[i] * 1e6:.1f}",
                    f"{cv.held_out_after_m[i] * 1e6:.2f}"] for i in range(cv.k)]
        cv_html = "<h2>Cross-validation</h2>" + _table(
            ["fold", "held out", "spread before [µm]", "spread after [µm]"], cv_rows)
    fig_html = "".join(f'<figure><img src="figures/{f}" alt="{html.escape(c)}"><figcaption>{html.escape(c)}'
                       f"</figcaption></figure>" for f, c in figs)
    prov = [["bag", html.escape(str(Path(bag).resolve()))], ["robot model", html.escape(model.name)],
            ["joint sets", f"{res.n_joint_sets} in {res.n_placements} placements"],
            ["method / loss", f"{res.method} / {res.loss}"], ["software", f"dual_psd_calib {__version__}"],
            ["created", datetime.now(timezone.utc).isoformat(timespec="seconds")]]
    prov += [[html.escape(k), html.escape(v.splitlines()[0][:120] if v else "")] for k, v in custom.items()
              if k in ("dual_psd_calib.version", "dual_psd_calib.started_utc", "dual_psd_calib.host")]
    return f"""<!DOCTYPE html>
<html lang="en"><head><meta charset="utf-8"><title>dual_psd_calib report: {html.escape(model.name)}</title>
<style>
body {{ font-family: sans-serif; max-width: 1100px; margin: 2em auto; color: #222; }}
table {{ border-collapse: collapse; margin: 0.5em 0 1.5em; }}
td, th {{ border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: right; }}
th {{ background: #f2f2f2; }} td:first-child {{ text-align: left; }}
figure {{ margin: 1em 0; }} img {{ max-width: 100%; border: 1px solid #eee; }}
.status {{ font-weight: bold; color: {"#1a7f37" if res.ok else "#b00020"}; }}
</style></head>
<body data-figures="0/{len(figs)}">
<h1>Joint zero-offset calibration: {html.escape(model.name)}</h1>
<p class="status">{"converged and identifiable" if res.ok else "NOT usable: see the warnings"}</p>
<h2>Offsets</h2>
{_table(["joint", "offset [deg]", "1-sigma [deg]", "95 % interval [deg]"], offsets)}
<p>Convention: theta_i = q_i + theta_home_i + delta_i, with q_i the controller's reading.</p>
<h2>Projected beam spread</h2>
{_table(["placement", "before: std radius [µm]", "after [µm]", "after, max [µm]"], spread_rows)}
<h2>Observability</h2>
{_table(["index", "value"], obs)}
<h2>Joint sets that do not fit</h2>
{_table(["joint set", "placement", "whitened residual", "weight"], outl) if outl else "<p>none</p>"}
<h2>Model adequacy</h2>
{adequacy_html}
{budget_html}
{noise_html}
<h2>Warnings</h2><ul>{warn}</ul>
{cv_html}
<h2>Figures</h2>
{fig_html}
<h2>Provenance</h2>
{_table(["", ""], prov)}
<script>
window.addEventListener("load", function () {{
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {{ if (imgs[i].complete && imgs[i].naturalWidth > 0) ok++; }}
  document.body.setAttribute("data-figures", ok + "/" + imgs.length);
}});
</script>
</body></html>
"""
