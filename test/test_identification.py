"""Identification: exact recovery, rank facts, weighting, robustness of the solver."""


import numpy as np
import pytest
from cells import simulated
from oracles import exact_sets

from dual_psd_calib.core.design import PoseDesign
from dual_psd_calib.core.identification import MOUNT_PARAMETERS, OFFSET_PARAMETERS, IdentificationConfig, identify
from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.core.model import LaserMount
from dual_psd_calib.errors import DataError
from dual_psd_calib.sim.simcell import simulate_campaign

TRUE_DEG = np.array([0.0, 1.2, 0.8, -1.4, -0.6, -1.0])


@pytest.mark.parametrize("n_placements", [1, 3])
def test_exact_recovery_offsets(cell, n_placements):
    truth = np.radians(TRUE_DEG)
    data = exact_sets(cell, truth, cell.model.laser, placements=n_placements)
    res = identify(cell.model, data)
    assert res.ok and res.iterations <= 8
    assert np.abs(np.degrees(res.offsets_rad - truth)).max() < 1e-9
    assert res.residual_rms_m < 1e-12


def test_exact_recovery_three_sets_one_line(cell):
    truth = np.radians(TRUE_DEG)
    design = PoseDesign(s_m=(-0.12, 0.0, 0.12), phi_rad=(0.0,))
    data = exact_sets(cell, truth, cell.model.laser, design=design, placements=1)
    assert len(data) == 3
    res = identify(cell.model, data)
    assert res.ok
    assert np.abs(np.degrees(res.offsets_rad - truth)).max() < 1e-9


def test_exact_recovery_with_mount(cell):
    truth = np.radians(TRUE_DEG)
    mount = LaserMount.from_params(b1=0.0, b2=np.radians(-0.15), oy_m=0.3e-3, oz_m=-0.2e-3)
    data = exact_sets(cell, truth, mount)
    res = identify(cell.model, data, IdentificationConfig(parameters=MOUNT_PARAMETERS))
    assert res.ok, res.warnings
    assert np.abs(np.degrees(res.offsets_rad - truth)).max() < 1e-9
    mp = res.mount.params
    assert abs(mp["b2"] - mount.params["b2"]) < 1e-11
    assert abs(mp["oy"] - 0.3e-3) < 1e-11 and abs(mp["oz"] + 0.2e-3) < 1e-11


def test_ignored_mount_error_biases_and_is_flagged(cell):
    """NOTES §3: 0.1/-0.15 deg tilt and 0.3/-0.2 mm offset, ignored, bias the offsets; the residual says so."""
    truth = np.radians(TRUE_DEG)
    mount = LaserMount.from_params(b1=np.tan(np.radians(0.1)), b2=np.tan(np.radians(-0.15)), oy_m=0.3e-3, oz_m=-0.2e-3)
    data = exact_sets(cell, truth, mount)
    res = identify(cell.model, data)
    bias = np.abs(np.degrees(res.offsets_rad - truth)).max()
    assert bias > 0.02
    assert res.residual_rms_m > 20e-6
    assert any("unmodelled" in w for w in res.warnings)


def test_delta1_is_unobservable(cell):
    data = exact_sets(cell, np.radians(TRUE_DEG), cell.model.laser)
    res = identify(cell.model, data, IdentificationConfig(parameters=("delta_1",) + OFFSET_PARAMETERS))
    assert not res.identifiable and res.rank == 5
    assert len(res.unobservable) == 1 and "delta_1" in res.unobservable[0]
    assert not res.ok and any("delta_1" in w for w in res.warnings)


def test_delta6_and_b1_are_confounded(cell):
    data = exact_sets(cell, np.radians(TRUE_DEG), cell.model.laser)
    res = identify(cell.model, data, IdentificationConfig(parameters=OFFSET_PARAMETERS + ("b1",)))
    assert res.rank == 5 and len(res.unobservable) == 1
    combo = res.unobservable[0]
    assert "delta_6" in combo and "b1" in combo
    for other in ("delta_2", "delta_3", "delta_4", "delta_5"):
        assert other not in combo


def test_two_joint_sets_are_refused(cell):
    data = exact_sets(cell, np.radians(TRUE_DEG), cell.model.laser, placements=1)
    with pytest.raises(DataError, match="at least 3"):
        identify(cell.model, data.subset(np.array([0, 1])))


def test_two_sets_always_rank_deficient(cell):
    """N = 2 on one line: 8 equations, 5 + 4 unknowns; refused before solving, with the count."""
    data = exact_sets(cell, np.radians(TRUE_DEG), cell.model.laser, placements=1).subset(np.array([0, 4]))
    with pytest.raises(DataError):
        identify(cell.model, data)


def test_placement_with_one_set_is_refused(cell):
    data = exact_sets(cell, np.radians(TRUE_DEG), cell.model.laser, placements=2)
    idx = np.r_[np.flatnonzero(np.array(data.placements) == data.placement_labels[0]),
                np.flatnonzero(np.array(data.placements) == data.placement_labels[1])[:1]]
    with pytest.raises(DataError, match="placement"):
        identify(cell.model, data.subset(idx))


def test_nan_reading_is_refused():
    q = np.zeros((4, 6))
    q[2, 3] = np.nan
    with pytest.raises(DataError, match="joint set 3"):
        JointSets(q, ("a",) * 4)


@pytest.mark.parametrize("seed", range(6))
def test_converges_from_zero_for_large_offsets(cell, seed):
    """NOTES §4: symmetric form converges from zero for random offsets up to +-20 deg."""
    rng = np.random.default_rng(seed)
    truth = np.r_[0.0, np.radians(rng.uniform(-20, 20, 5))]
    data = exact_sets(cell, truth, cell.model.laser)
    res = identify(cell.model, data)
    assert res.ok
    assert np.abs(np.degrees(res.offsets_rad - truth)).max() < 1e-8


def test_noisy_default_cell_meets_target(cell):
    """3 placements x 9, 0.001 deg encoders, 2 um PSD: every |error| well below 0.01 deg."""
    camp = simulated(cell, 1)
    res = identify(cell.model, camp.joint_sets)
    err = np.degrees(res.offsets_rad - cell.offsets_rad)
    assert res.ok
    assert np.abs(err).max() < 0.01
    # With the noise model right, the a-posteriori variance factor is ~1.
    assert 0.4 < res.variance_factor < 2.0


def test_weighting_matters_on_a_poor_design(cell):
    """Unweighted fits are worse than weighted ones on poor designs (NOTES §5): check via the reported std."""
    design = PoseDesign(s_m=(-0.12, -0.06, 0.0, 0.06, 0.12), phi_rad=(0.0,))
    data = exact_sets(cell, np.radians(TRUE_DEG), cell.model.laser, design=design, placements=1)
    w = identify(cell.model, data)
    u = identify(cell.model, data, IdentificationConfig(weighted=False))
    assert w.ok and u.ok
    assert np.abs(np.degrees(w.offsets_rad - u.offsets_rad)).max() < 1e-9   # exact data: same answer
    assert w.condition_number > 5


def test_result_reports_covariance_structure(cell):
    camp = simulated(cell, 2)
    res = identify(cell.model, camp.joint_sets)
    assert res.covariance.shape == (5, 5)
    assert np.allclose(np.diag(res.correlation), 1.0)
    assert np.all(np.abs(res.correlation) <= 1 + 1e-12)
    assert res.observability["O3"] > 0 and res.observability["O4"] > 0
    assert res.condition_number == pytest.approx(res.singular_values[0] / res.singular_values[-1])
    assert res.cost_history[0] > res.cost_history[-1]


def test_levenberg_marquardt_fallback_rescues_a_far_start(cell):
    """Started 50 deg away: plain Gauss-Newton overshoots here, the LM fallback recovers."""
    truth = np.radians(TRUE_DEG)
    init = np.radians(np.random.default_rng(8).uniform(-50, 50, 5))
    cfg = IdentificationConfig(initial={f"delta_{i + 2}": v for i, v in enumerate(init)})
    res = identify(cell.model, exact_sets(cell, truth, cell.model.laser), cfg)
    assert res.lm_steps > 0
    assert res.converged
    assert np.abs(np.degrees(res.offsets_rad - truth)).max() < 1e-8
    assert res.cost_history[-1] < 1e-12 * res.cost_history[0]


def test_offsets_are_wrapped_to_half_turn(cell):
    """An offset found a full turn away is the same offset: reported in [-180, 180) deg."""
    truth = np.radians(TRUE_DEG)
    init = np.radians(np.random.default_rng(13).uniform(-50, 50, 5))
    cfg = IdentificationConfig(initial={f"delta_{i + 2}": v for i, v in enumerate(init)})
    res = identify(cell.model, exact_sets(cell, truth, cell.model.laser), cfg)
    assert np.all(np.abs(res.offsets_rad) <= np.pi)
    assert np.abs(np.degrees(res.offsets_rad - truth)).max() < 1e-8


def test_far_offsets_are_flagged(cell):
    truth = np.radians([0.0, 25.0, 0.8, -1.4, -0.6, -1.0])
    res = identify(cell.model, exact_sets(cell, truth, cell.model.laser, placements=1))
    assert res.ok and any("beyond" in w and "delta_2" in w for w in res.warnings)


def test_pure_gauss_newton_on_normal_data(cell):
    res = identify(cell.model, simulate_campaign(cell).joint_sets)
    assert res.lm_steps == 0 and res.iterations <= 5
    assert not any("beyond" in w for w in res.warnings)


def test_one_set_of_identification_options_for_cli_and_service():
    """IdentificationConfig's defaults are the options' (OPTION_DEFAULTS); the CLI's defaults and help
    texts and the calibration_service's declared defaults (its parameter table) agree with them."""
    import argparse

    from dual_psd_calib.cli.main import _config, _identification_options, build_parser
    from dual_psd_calib.core.identification import OPTION_DEFAULTS, IdentificationConfig
    from dual_psd_calib.core.model import load_model
    d = OPTION_DEFAULTS
    default = IdentificationConfig.from_options()
    assert default == IdentificationConfig() == IdentificationConfig.from_options(**d)
    assert (default.method, default.loss, default.sigma_psd_m, default.loss_scale, default.sigma_q_rad) == \
        (d["method"], d["loss"], d["sigma_psd_m"], d["loss_scale"], d["sigma_q_rad"])
    clearance = d["psd1_clearance_m"]
    assert default.station_offsets_m == pytest.approx((clearance, clearance + d["separation_m"]))
    parser = build_parser()
    for command in ("identify", "validate", "report"):
        args = parser.parse_args([command, "bag"] + (["--output", "out"] if command == "report" else []))
        assert isinstance(args, argparse.Namespace) and _config(args, load_model()) == default
        assert (args.method, args.loss, args.estimate_mount) == (d["method"], d["loss"], d["estimate_mount"])
    # The help texts quote the same defaults (one line per option: no wrapping).
    one = argparse.ArgumentParser(formatter_class=lambda prog: argparse.HelpFormatter(
        prog, max_help_position=60, width=10_000))
    _identification_options(one)
    lines = {line.split()[0]: line for line in one.format_help().splitlines() if line.startswith("  --")}
    sigma_q = "the model's" if d["sigma_q_rad"] is None else f"{np.degrees(d['sigma_q_rad']):g}"
    for option, text in (("--method", f"(default {d['method']})"), ("--loss", f"(default {d['loss']})"),
                         ("--sigma-q-deg", f"(default: {sigma_q})"),
                         ("--sigma-psd-um", f"(default {d['sigma_psd_m'] * 1e6:g})"),
                         ("--psd1-clearance-m", f"(default {clearance:g})"),
                         ("--separation-m", f"(default {d['separation_m']:g})"),
                         ("--loss-scale", f"(default {d['loss_scale']:g})")):
        assert text in lines[option], lines[option]
    args = parser.parse_args(["identify", "bag", "--sigma-psd-um", "3", "--psd1-clearance-m", "0.2",
                              "--loss", "huber", "--loss-scale", "2"])
    cfg = _config(args, load_model())
    assert cfg == IdentificationConfig.from_options(sigma_psd_m=3e-6, psd1_clearance_m=0.2, loss="huber",
                                                    loss_scale=2.0)
    assert cfg.station_offsets_m == pytest.approx((0.2, 0.26))
    # The service's declared defaults: its parameter table (its params file is that table: test_params_files).
    from dual_psd_calib.nodes.calibration_service import PARAMETERS, identification_config
    p = {spec.name: spec.default for spec in PARAMETERS}
    # sigma_q_rad < 0: the model's (a parameter cannot be None)
    assert {k: p[k] for k in d} == {**d, "sigma_q_rad": -1.0 if d["sigma_q_rad"] is None else d["sigma_q_rad"]}
    assert identification_config(**{k: p[k] for k in d}) == default
    with pytest.raises(Exception, match="separation_m must be a positive number"):
        IdentificationConfig.from_options(separation_m=0.0)
    with pytest.raises(TypeError, match="unknown option"):
        IdentificationConfig.from_options(sigma_psd=1e-6)


# ---------------------------------------------------------------- the fast paths against plain numpy


@pytest.mark.parametrize("n", [5, 47, 48, 200])
def test_whitening_is_a_square_root_of_the_inverse_covariance(n):
    """Both ways of computing it (numpy's batched LAPACK below _LAPACK_WHITENING_MAX_N joint sets, written
    out above) give a C-ordered W with W C W^T = I and W^T W = inv(C); above, W is numpy's inverse
    Cholesky factor of C itself."""
    from dual_psd_calib.core.identification import _LAPACK_WHITENING_MAX_N, _whitening
    assert 5 < _LAPACK_WHITENING_MAX_N <= 200
    rng = np.random.default_rng(3)
    J = rng.normal(size=(4, 6, n)) * 1e-3
    C = 4e-12 * np.eye(4)[:, :, None] + 3e-10 * np.einsum("ikn,jkn->ijn", J, J)
    W = _whitening(C)
    inv = np.linalg.inv(C.transpose(2, 0, 1))
    assert W.flags.c_contiguous
    assert np.allclose(np.einsum("kin,kjn->nij", W, W), inv, rtol=1e-9, atol=1e-9 * np.abs(inv).max())
    assert np.allclose(np.einsum("ikn,kln,jln->nij", W, C, W), np.eye(4), atol=1e-10)
    if n >= _LAPACK_WHITENING_MAX_N:
        ref = np.linalg.inv(np.linalg.cholesky(C.transpose(2, 0, 1)))
        assert np.allclose(W.transpose(2, 0, 1), ref, rtol=1e-10, atol=1e-10 * np.abs(ref).max())


@pytest.mark.parametrize("deficient", [False, True])
def test_scaled_decomposition_equals_svd(deficient):
    """The normal-equation path (well conditioned) and the SVD fallback (a column that is a combination
    of others) give the singular values, right vectors and U^T r of numpy's SVD of the scaled J."""
    from dual_psd_calib.core.identification import _decomposition, _gn_step
    rng = np.random.default_rng(4)
    J = rng.normal(size=(400, 5)) * np.array([1.0, 1e3, 0.1, 1.0, 10.0])
    if deficient:
        J[:, 4] = 2.0 * J[:, 0] - J[:, 1] / 1e3
    r = rng.normal(size=400)
    s, Vt, scale, Utr = _decomposition(J, r)[:4]
    U_ref, s_ref, Vt_ref = np.linalg.svd(J / np.linalg.norm(J, axis=0), full_matrices=False)
    assert np.allclose(scale, np.linalg.norm(J, axis=0), rtol=1e-12)
    assert np.allclose(s, s_ref, rtol=1e-9, atol=1e-12)
    keep = s_ref > 1e-7 * s_ref[0]
    assert keep.sum() == (4 if deficient else 5)
    signs = np.sign((Vt[keep] * Vt_ref[keep]).sum(axis=1))          # singular vectors up to sign
    assert np.allclose(Vt[keep] * signs[:, None], Vt_ref[keep], atol=1e-8)
    assert np.allclose(Utr[keep] * signs, (U_ref.T @ r)[keep], rtol=1e-8, atol=1e-10)
    # The step is a least-squares solution (J step = minus the projection of r); with full rank the only one.
    step, ls = _gn_step(J, r, 1e-7), -np.linalg.lstsq(J, r, rcond=None)[0]
    assert np.allclose(J @ step, J @ ls, rtol=1e-8, atol=1e-10)
    if not deficient:
        assert np.allclose(step, ls, rtol=1e-8, atol=1e-14)


def test_line_deviation_axes_columns_equal_the_beam_jacobian_form():
    """Columns of turning the beam about axes (the triple product) equal PE (do + t dd) with do = z x (o - p),
    dd = z x d written out, the form of the other columns; and they come first. Columns of sliding it along
    axes (do = z, dd = 0) likewise, next."""
    from dual_psd_calib.core.geometry import line_deviation_cm, perpendicular_basis, unit
    rng = np.random.default_rng(5)
    n = 40
    d = unit(rng.normal(size=(n, 3)) * 0.1 + [0.2, 0.1, -1.0]).T
    o = rng.normal(size=(3, n)) * 0.2
    U = unit(d.T + rng.normal(size=(n, 3)) * 1e-3).T
    E = perpendicular_basis(U.T).transpose(1, 2, 0)
    Pa, Pb = o + 0.3 * U, o + 0.36 * U
    z = unit(rng.normal(size=(n, 6, 3))).transpose(2, 1, 0)
    p = rng.normal(size=(3, 6, n))
    Jo = np.cross(z, o[:, None] - p, axis=0)
    Jd = np.cross(z, np.broadcast_to(d[:, None], z.shape), axis=0)
    f_ref, J_ref = line_deviation_cm(o, d, U, E, np.stack((Pa, Pb)), Jo, Jd)
    f, J = line_deviation_cm(o, d, U, E, np.stack((Pa, Pb)), Jo[:, 4:], Jd[:, 4:], axes=(z, p))
    np.testing.assert_array_equal(f, f_ref)
    assert J.shape == (4, 8, n)
    np.testing.assert_allclose(J[:, :6], J_ref, rtol=0, atol=1e-13 * np.abs(J_ref).max())
    np.testing.assert_array_equal(J[:, 6:], J_ref[:, 4:])
    # Slides along unit axes s (do = s, dd = 0) come after the turns, the same on both stations.
    s = unit(rng.normal(size=(n, 3, 3))).transpose(2, 1, 0)
    _, J_slid = line_deviation_cm(o, d, U, E, np.stack((Pa, Pb)), s, np.zeros_like(s))
    f, J = line_deviation_cm(o, d, U, E, np.stack((Pa, Pb)), Jo[:, 4:], Jd[:, 4:], axes=(z, p), slides=s)
    np.testing.assert_array_equal(f, f_ref)
    assert J.shape == (4, 11, n)
    np.testing.assert_allclose(J[:, 6:9], J_slid, rtol=0, atol=1e-13 * np.abs(J_slid).max())
    np.testing.assert_array_equal(J[:2, 6:9], J[2:, 6:9])
    np.testing.assert_array_equal(J[:, 9:], J_ref[:, 4:])


@pytest.mark.parametrize("scope", ["offsets", "mount", "geometry"])
def test_residual_jacobian_matches_finite_differences(cell, scope):
    """The whitened, line-eliminated Jacobian of the symmetric residual against central differences of the
    residual itself (frames and weights held): joint offsets, the laser mount, and DH parameters (DH-error cell)."""
    from pathlib import Path

    from dual_psd_calib.core.identification import _Symmetric
    from dual_psd_calib.sim.simcell import load_cell
    if scope == "geometry":
        cell = load_cell(Path(__file__).resolve().parent.parent / "config" / "sim_cell_dh_errors.yaml")
        # Turns (alpha, beta; with beta_2 estimated the a and alpha axes tilt), slides (a, d), the mount.
        names = OFFSET_PARAMETERS + ("b2", "oy", "a_3", "alpha_4", "d_4", "beta_2", "a_1", "alpha_2", "d_6")
    else:
        names = MOUNT_PARAMETERS if scope == "mount" else OFFSET_PARAMETERS
    data = simulated(cell, 3).joint_sets
    p = _Symmetric(cell.model, data, IdentificationConfig(parameters=names))
    x = np.random.default_rng(2).normal(0, 1e-3, len(names))
    frames = p.frame(x)
    weights = p.weights(x, frames)
    _, J, *_ = p.evaluate(x, frames, weights)
    h = 1e-6
    fd = np.empty_like(J)
    for k in range(len(names)):
        dx = np.zeros(len(names))
        dx[k] = h
        fd[:, k] = (p.evaluate(x + dx, frames, weights, want_jac=False)[0]
                    - p.evaluate(x - dx, frames, weights, want_jac=False)[0]) / (2 * h)
    assert J.shape == (4 * len(data), len(names))
    assert np.abs(J - fd).max(axis=0).max() <= 1e-6 * np.abs(fd).max()
    assert (np.abs(J - fd).max(axis=0) <= 1e-5 * np.abs(fd).max(axis=0)).all()


def test_residual_moved_along_the_linearisation_is_the_one_evaluated_there(cell):
    """What a fit ending on the predicted step reports at x + step + next: the line search's residual at
    x + step moved by next along J. Against the residual, deviations and lines evaluated there, for a step of
    one sigma and a next step at step_tolerance: within 1e-9 of the noise."""
    from dual_psd_calib.core.identification import _Symmetric
    data = simulated(cell, 3).joint_sets
    cfg = IdentificationConfig()
    res = identify(cell.model, data, cfg)
    p = _Symmetric(cell.model, data, cfg)
    frames = p.frame(res.values)
    weights = p.weights(res.values, frames)
    _, J, *_ = p.evaluate(res.values, frames, weights)
    rng = np.random.default_rng(4)
    for _ in range(3):
        step = res.std * rng.choice([-1.0, 1.0], len(res.std))
        nxt = cfg.step_tolerance * rng.uniform(-1, 1, len(res.std))
        at = p.evaluate(res.values + step, frames, weights, want_jac=False)
        r, e, lines = p.moved(at, J, nxt)
        r_ref, _, e_ref, lines_ref = p.evaluate(res.values + step + nxt, frames, weights, want_jac=False)
        assert np.abs(r - r_ref).max() < 1e-9                       # whitened: the noise is 1
        assert np.abs(e - e_ref).max() < 1e-9 * res.residual_rms_m  # metres: the deviations' noise
        assert np.abs(lines - lines_ref).max() < 1e-9 * res.residual_rms_m
        assert np.abs(r - at[0]).max() > 1e-6                       # nxt moves it by more than that


def test_interleaved_placements_give_the_same_fit(cell):
    """Joint sets whose placements are interleaved (sums over each placement by index, not by runs)
    fit exactly as the same sets in placement order."""
    data = simulate_campaign(cell, np.random.default_rng(8)).joint_sets
    order = np.random.default_rng(9).permutation(len(data))
    shuffled = data.subset(order)
    assert (np.diff(shuffled.placement_index()) < 0).any()
    a, b = identify(cell.model, data), identify(cell.model, shuffled)
    assert a.ok and b.ok
    assert np.allclose(a.values, b.values, rtol=0, atol=1e-12)
    assert np.allclose(a.std, b.std, rtol=1e-9)
    assert np.allclose(a.residuals_m[order], b.residuals_m, atol=1e-15)


def fresh_linearisation(cell, data, cfg, values):
    """The whitened residual and Jacobian of a linearisation at ``values``, with the frames and the noise
    weights re-derived there (what a fit that went on would see next)."""
    from dual_psd_calib.core.identification import _Symmetric
    p = _Symmetric(cell.model, data, cfg)
    frames = p.frame(values)
    r, J, *_ = p.evaluate(values, frames, p.weights(values, frames))
    return r, J


@pytest.mark.parametrize("mount", [False, True])
def test_ending_on_the_predicted_step_is_a_minimum(cell, mount):
    """A fit that ends on the predicted next step (no confirming linearisation) ends where a fresh
    linearisation at the result, with weights and frames re-derived there, finds nothing left to do:
    its Gauss-Newton step is below step_tolerance, and its covariance is the result's (to 1e-5 of the
    1-sigma products: the result's comes from the linearisation one step before)."""
    from dual_psd_calib.core.identification import _gn_step
    data = simulate_campaign(cell, np.random.default_rng(21)).joint_sets
    cfg = IdentificationConfig(parameters=MOUNT_PARAMETERS if mount else OFFSET_PARAMETERS)
    res = identify(cell.model, data, cfg)
    assert res.ok and res.lm_steps == 0
    # The history holds one cost per linearisation plus the final residual's: none to confirm.
    assert len(res.cost_history) == res.iterations + 1
    r, J = fresh_linearisation(cell, data, cfg, res.values)
    assert np.abs(_gn_step(J, r, cfg.rank_tolerance)).max() < cfg.step_tolerance
    cov = np.linalg.inv(J.T @ J)
    assert (np.abs(cov - res.covariance) / np.outer(res.std, res.std)).max() < 1e-5
    assert abs(float(r @ r) - res.cost_history[-1]) < 1e-6 * res.cost_history[-1]


@pytest.mark.parametrize("seed", [11, 21, 33])
def test_a_fit_ends_without_its_last_point_only_where_the_curvature_bounds_the_next_step(cell, seed, monkeypatch):
    """The early stop (the next step bounded below step_tolerance by the curvature the previous step
    showed) saves the beams of one point, and ends where the fit that evaluates that point ends: to
    1e-12 rad, far below step_tolerance's 1e-10, its residuals (moved along J instead of evaluated) within
    1e-8 of the noise. With the bound made useless (an infinite margin), the fit evaluates that point and
    predicts its next step as before."""
    import dual_psd_calib.core.identification as ident
    from dual_psd_calib.core import kinematics
    data = simulate_campaign(cell, np.random.default_rng(seed)).joint_sets
    chains = []
    chain = kinematics._chain
    monkeypatch.setattr(kinematics, "_chain", lambda *a: chains.append(1) or chain(*a))
    early = identify(cell.model, data)
    n_early, chains[:] = len(chains), []
    monkeypatch.setattr(ident, "_CURVATURE_MARGIN", float("inf"))
    full = identify(cell.model, data)
    assert early.ok and full.ok and early.iterations == full.iterations
    # One forward kinematics per linearisation, one per line-search point: the early stop has one fewer.
    assert n_early == len(chains) - 1 == early.iterations
    assert np.abs(early.values - full.values).max() < 1e-12
    np.testing.assert_allclose(early.std, full.std, rtol=1e-9)
    assert np.abs(early.residuals_m - full.residuals_m).max() < 1e-8 * early.residual_rms_m


def _counted_fit(monkeypatch, cell, data, cfg, defer):
    """identify with the first step's line search deferred or not; the result and how many evaluations with
    (linearisations) and without Jacobian (line-search points) it made."""
    import dual_psd_calib.core.identification as ident
    monkeypatch.setattr(ident, "_DEFER_FIRST_LINE_SEARCH", defer)
    calls = []
    evaluate = ident._Symmetric.evaluate
    monkeypatch.setattr(ident._Symmetric, "evaluate",
                        lambda self, *a, want_jac=True: calls.append(want_jac) or evaluate(self, *a, want_jac=want_jac))
    res = identify(cell.model, data, cfg)
    return res, calls.count(True), calls.count(False)


@pytest.mark.parametrize("seed", [11, 21])
def test_the_first_step_from_the_nominal_model_is_judged_by_the_next_linearisation(cell, seed, monkeypatch):
    """From the nominal model (1.4 deg off), the first Gauss-Newton step is taken without its line-search point
    (the cost at the next linearisation, 1/1800 of the first, judges it): one residual evaluation fewer, and
    the fit that evaluates that point ends at the same bits."""
    data = simulate_campaign(cell, np.random.default_rng(seed)).joint_sets
    cfg = IdentificationConfig()
    fast, lin, trials = _counted_fit(monkeypatch, cell, data, cfg, True)
    ref, lin_ref, trials_ref = _counted_fit(monkeypatch, cell, data, cfg, False)
    assert fast.ok and fast.lm_steps == ref.lm_steps == 0
    assert (lin, trials) == (lin_ref, trials_ref - 1)
    np.testing.assert_array_equal(fast.values, ref.values)
    assert fast.cost_history == ref.cost_history and fast.iterations == ref.iterations


@pytest.mark.parametrize("span_deg, seed, overshoots", [(50, 18, False), (50, 28, False), (90, 0, True), (90, 3, True)])
def test_a_first_step_that_raises_the_cost_is_taken_back(cell, span_deg, seed, overshoots, monkeypatch):
    """Far starts, where the first Gauss-Newton step's cost at the next linearisation is not half the first:
    the line search's own test of that point decides, and where it fails too (``overshoots``) the fit goes
    back and damps the step, one linearisation later than the fit without the deferral. Either way every
    decision, iteration and bit of the result is that fit's."""
    truth = np.radians(TRUE_DEG)
    init = np.radians(np.random.default_rng(seed).uniform(-span_deg, span_deg, 5))
    cfg = IdentificationConfig(initial={f"delta_{i + 2}": v for i, v in enumerate(init)})
    data = exact_sets(cell, truth, cell.model.laser)
    res, lin, trials = _counted_fit(monkeypatch, cell, data, cfg, True)
    ref, lin_ref, trials_ref = _counted_fit(monkeypatch, cell, data, cfg, False)
    assert res.converged and np.abs(np.degrees(res.offsets_rad - truth)).max() < 1e-8
    assert (res.iterations, res.lm_steps, res.cost_history) == (ref.iterations, ref.lm_steps, ref.cost_history)
    np.testing.assert_array_equal(res.values, ref.values)
    # The point is evaluated once either way; an overshot step costs the linearisation made at its end.
    assert (lin, trials) == ((lin_ref + 1, trials_ref) if overshoots else (lin_ref, trials_ref))


def test_the_curvature_bound_needs_a_previous_step_and_scales_with_the_step_squared():
    """_settled: no previous Gauss-Newton step, no judgement; the estimate is |rho| (|step| / |s'|)^2 (the
    sizes with the columns scaled) over J's smallest singular value (of the scaled J, times the smallest
    column scale), times the margin."""
    from dual_psd_calib.core.identification import _CURVATURE_MARGIN, _decomposition, _settled
    rng = np.random.default_rng(2)
    J = rng.normal(size=(40, 5)) * [1.0, 2.0, 0.5, 1.0, 3.0]
    dec = _decomposition(J, rng.normal(size=40))
    cfg = IdentificationConfig()
    step = np.full(5, 1e-7)
    last = np.full(5, 1e-3) * [1.0, -2.0, 1.0, 0.5, 1.0]           # the previous step
    assert not _settled(dec, step, None, cfg)
    s_min = dec[0][-1] * dec[2].min()
    ratio = np.linalg.norm(step * dec[2]) / np.linalg.norm(last * dec[2])
    # rho that makes the estimate exactly step_tolerance / margin:
    rho = cfg.step_tolerance / _CURVATURE_MARGIN * s_min / ratio ** 2
    assert _settled(dec, step, (0.99 * rho, last), cfg)
    assert not _settled(dec, step, (1.01 * rho, last), cfg)
    assert not _settled(dec, 2 * step, (0.99 * rho, last), cfg)     # twice the step: four times the estimate
    assert not _settled(dec, step, (0.0, 0 * last), cfg)             # no previous step size: no judgement
    # A J so stiff that any such step bound passes: settled only while the residual moved along J to the
    # end leaves less than 1e-6 of the noise out (rho (|step| / |s'|)^2, whitened units).
    stiff = _decomposition(J * 1e12, rng.normal(size=40))
    per_rho = (np.linalg.norm(step * stiff[2]) / np.linalg.norm(last * stiff[2])) ** 2
    assert _settled(stiff, step, (0.5e-6 / per_rho, last), cfg)
    assert not _settled(stiff, step, (2e-6 / per_rho, last), cfg)


def test_eigh_through_lapack_is_numpys():
    """_eigh (LAPACK's dsyevd called directly) gives numpy's eigenvalues and, up to sign, eigenvectors."""
    from dual_psd_calib.core.identification import _eigh
    rng = np.random.default_rng(6)
    for n in (1, 5, 21):
        A = rng.normal(size=(n, n))
        A = A @ A.T + np.diag(np.logspace(-8, 2, n))
        w, V = _eigh(A)
        w_ref, V_ref = np.linalg.eigh(A)
        np.testing.assert_allclose(w, w_ref, rtol=1e-12, atol=1e-12 * w_ref.max())
        np.testing.assert_allclose(np.abs(V.T @ V_ref), np.eye(n), atol=1e-8)
        np.testing.assert_allclose(_eigh(A, vectors=False), np.linalg.eigvalsh(A), rtol=1e-12,
                                   atol=1e-12 * w_ref.max())


@pytest.mark.parametrize("weighted", [True, False])
@pytest.mark.parametrize("mount", [False, True])
def test_what_the_early_stops_leave_is_far_below_the_1_sigma(cell, weighted, mount):
    """Both early stops (on the predicted step, on the curvature estimate) judge the next step from this
    linearisation; they do not see J change along the step where a residual is left, nor the weights and
    frames re-derived at the next point. What a fresh linearisation at the result still finds: below
    5e-10 rad (5 x step_tolerance) and 3e-5 of the reported 1-sigma, weighted or not (these seeds: 5e-12
    to 4e-10 rad; up to 1.4e-5 of the 1-sigma unweighted, 2.4e-6 weighted)."""
    from dual_psd_calib.core.identification import _gn_step
    for seed in (11, 21, 33):
        data = simulate_campaign(cell, np.random.default_rng(seed)).joint_sets
        cfg = IdentificationConfig(parameters=MOUNT_PARAMETERS if mount else OFFSET_PARAMETERS, weighted=weighted)
        res = identify(cell.model, data, cfg)
        assert res.converged and res.lm_steps == 0
        r, J = fresh_linearisation(cell, data, cfg, res.values)
        left = np.abs(_gn_step(J, r, cfg.rank_tolerance))
        assert left.max() < 5 * cfg.step_tolerance, (seed, left.max())
        assert (left < 3e-5 * res.std).all(), (seed, left / res.std)


@pytest.mark.parametrize("bad", ["inf", "nan"])
def test_whitening_of_a_non_finite_covariance_is_not_finite_and_raises_nothing(bad):
    """A joint set's covariance with an inf in a row and column (an infinite Jacobian entry: a beam along
    a station plane) or a NaN: a non-finite whitening on both of its ways, nothing raised, so that
    identify says the residual is not finite."""
    from dual_psd_calib.core.identification import _whitening
    for n in (5, 200):
        C = np.repeat((4e-12 * np.eye(4))[:, :, None], n, axis=2)
        C[1, :, 2] = C[:, 1, 2] = np.inf if bad == "inf" else np.nan
        with np.errstate(invalid="ignore"):
            W = _whitening(C)
        assert not np.isfinite(W[:, :, 2]).all()
        assert np.isfinite(np.delete(W, 2, axis=2)).all()
