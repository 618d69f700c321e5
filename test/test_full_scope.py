"""Issue 11: the adequacy test, the model YAML extensions (zero offsets, Hayati beta), the full model
scope, and a sim cell whose robot is not its nominal DH table.

Data of non-nominal robots are checked against an independent forward model (roboticstoolbox's
DHRobot with the perturbed DH table): the beams of each placement's joint sets lie on one line there.
"""

import dataclasses
import json

import numpy as np
import pytest
from cells import simulated
from scipy.stats import chi2

from dual_psd_calib.cli.main import main
from dual_psd_calib.core.design import PoseDesign, aimed_configurations, predicted_std
from dual_psd_calib.core.identification import (
    ADEQUACY_LEVEL,
    IdentificationConfig,
    identify,
    identify_scope,
    select_base_parameters,
)
from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.core.kinematics import beam, fk, ik, refine_ik
from dual_psd_calib.core.model import RobotModel, load_model
from dual_psd_calib.errors import DataError
from dual_psd_calib.io.bag import write_joint_sets
from dual_psd_calib.resources import config_path
from dual_psd_calib.sim.simcell import load_cell

MODEL = load_model()
DEG = np.pi / 180
TRUE_OFFSETS = np.radians([0.0, 1.2, 0.8, -1.4, -0.6, -1.0])


def _rot_y(b):
    c, s = np.cos(b), np.sin(b)
    return np.array([[c, 0, s, 0], [0, 1, 0, 0], [-s, 0, c, 0], [0, 0, 0, 1.0]])


def _dh(theta, d, a, alpha):
    """One standard-DH link written out: Rz(theta) Tz(d) Tx(a) Rx(alpha)."""
    ct, st, ca, sa = np.cos(theta), np.sin(theta), np.cos(alpha), np.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1.0]])


def perturbed(rng, length_m=1e-4, twist_rad=0.01 * DEG, beta2_rad=0.0):
    """A robot off its nominal DH table by random errors of these 1-sigma sizes."""
    return dataclasses.replace(
        MODEL, a_m=MODEL.a_m + rng.normal(0, length_m, 6), d_m=MODEL.d_m + rng.normal(0, length_m, 6),
        alpha_rad=MODEL.alpha_rad + rng.normal(0, twist_rad, 6),
        beta_rad=np.array([0.0, beta2_rad, 0.0, 0.0, 0.0, 0.0]))


def rtb_beam(model, q, delta):
    """Beam origin/direction of the independent oracle (roboticstoolbox, standard DH; beta must be 0)."""
    rtb = pytest.importorskip("roboticstoolbox")
    assert not model.has_beta
    off = model.theta_home_rad + model.zero_offsets_rad + delta
    robot = rtb.DHRobot([rtb.RevoluteDH(a=float(model.a_m[i]), alpha=float(model.alpha_rad[i]),
                                        d=float(model.d_m[i]), offset=float(off[i])) for i in range(6)])
    T = np.array([robot.fkine(row).A for row in np.atleast_2d(q)])
    return T[:, :3, 3], T[:, :3, 0]


def _line_distance(o, d):
    """Largest distance of the beams (o, d) from their common line at two stations (SVD fit), metres."""
    u = d.mean(axis=0) / np.linalg.norm(d.mean(axis=0))
    c = o.mean(axis=0)
    pts = [o + ((c + t * u - o) @ u)[:, None] * d for t in (0.0, 0.4)]
    return max(np.linalg.norm((p - p.mean(0)) - np.outer((p - p.mean(0)) @ u, u), axis=1).max() for p in pts)


FIRST_POSES = (np.array([0.2, 0.3, 0.1, 0.4, 0.9, 0.3]), np.array([-0.4, 0.1, 0.3, -0.6, -1.1, 0.2]),
               np.array([0.5, -0.1, 0.2, 0.8, 0.7, -0.4]))


def exact_data(truth, delta, design=PoseDesign(s_m=(-0.1, 0.0, 0.1), phi_rad=(-np.pi / 2, 0.0, np.pi / 2)),
               placements=3):
    """Exact aimed readings of the true robot: each placement a line through the beam of a first pose."""
    qs, labels = [], []
    for k, q0 in enumerate(FIRST_POSES[:placements]):
        o, d = beam(truth, q0, delta)
        poses = aimed_configurations(truth, o + 0.35 * d, d, q0, design, delta=delta)
        assert not poses.skipped
        qs.append(poses.q_rad)
        labels += [f"p{k}"] * len(poses.q_rad)
    return JointSets(np.vstack(qs), tuple(labels), truth.joint_names)


# ------------------------------------------------------------------ model YAML, FK


def test_model_yaml_extensions_and_fk_with_beta(tmp_path):
    raw = MODEL.to_dict()
    beta = np.array([0.0, 2e-4, 0.0, -1e-4, 0.0, 0.0])
    zero = np.radians([0.0, 0.3, -0.2, 0.1, 0.05, -0.4])
    raw["dh"]["beta_rad"] = beta.tolist()
    raw["zero_offsets_rad"] = zero.tolist()
    m = RobotModel.from_dict(raw)
    np.testing.assert_array_equal(m.beta_rad, beta)
    np.testing.assert_array_equal(m.zero_offsets_rad, zero)
    assert not MODEL.has_beta and not MODEL.zero_offsets_rad.any()        # absent: zeros
    rng = np.random.default_rng(5)
    for q in rng.uniform(-1.5, 1.5, (20, 6)):
        T = np.eye(4)
        for i in range(6):       # the explicit product: DH link, then Ry(beta) about its y axis
            T = T @ _dh(q[i] + m.theta_home_rad[i] + zero[i], m.d_m[i], m.a_m[i], m.alpha_rad[i]) @ _rot_y(beta[i])
        np.testing.assert_allclose(fk(m, q), T, atol=1e-14)
    # beta = 0: the fast path against the independent toolbox, with zero offsets.
    m0 = dataclasses.replace(m, beta_rad=np.zeros(6))
    q = rng.uniform(-1.5, 1.5, (20, 6))
    o, d = rtb_beam(m0, q, np.zeros(6))
    o2, d2 = beam(m0, q)
    np.testing.assert_allclose(o2, o, atol=1e-12)
    np.testing.assert_allclose(d2, d, atol=1e-12)


@pytest.mark.parametrize("errors", [dict(length_m=3e-4, twist_rad=0.05 * DEG, beta2_rad=0.02 * DEG),
                                    dict(length_m=0.0, twist_rad=0.01 * DEG)])      # twists alone too
def test_ik_of_a_non_nominal_robot_by_newton_refinement(errors):
    truth = perturbed(np.random.default_rng(2), **errors)
    rng = np.random.default_rng(3)
    for q in rng.uniform(-1.2, 1.2, (10, 6)):
        T = fk(truth, q, TRUE_OFFSETS)
        sols = ik(truth, T, TRUE_OFFSETS)
        assert len(sols) >= 1
        assert np.abs((sols - q + np.pi) % (2 * np.pi) - np.pi).max(axis=1).min() < 1e-9
        for s in sols:
            np.testing.assert_allclose(fk(truth, s, TRUE_OFFSETS), T, atol=1e-9)
    # The helper alone: from the nominal solution to the true robot's.
    q = np.array([0.3, 0.2, -0.1, 0.5, 0.8, -0.3])
    q0 = q + 1e-3
    np.testing.assert_allclose(refine_ik(truth, fk(truth, q), q0), q, atol=1e-10)


# ------------------------------------------------------------------ adequacy


def test_adequacy_false_alarm_rate_on_nominal_data_and_dof(cell):
    """Nominal geometry: the test fails about 1 in 1000 runs; the statistic's mean is its dof."""
    stats, fails = [], 0
    runs = 200
    for seed in range(runs):
        res = identify(cell.model, simulated(cell, 1000 + seed).joint_sets)
        stats.append(res.adequacy["statistic"])
        fails += not res.adequacy["passed"]
    dof = res.adequacy["dof"]
    assert dof == 4 * 27 - 5 - 4 * 3
    assert res.adequacy["threshold"] == pytest.approx(chi2.ppf(ADEQUACY_LEVEL, dof))
    # chi-square(dof): mean dof, std sqrt(2 dof); over 200 runs the mean is within 3 of its standard errors.
    assert abs(np.mean(stats) - dof) < 3 * np.sqrt(2 * dof / runs)
    assert fails <= 2               # expected 0.2 of 200; P(> 2) < 0.1 %


def test_adequacy_fires_on_dh_errors_not_on_nominal():
    fired = []
    for seed in range(6):
        rng = np.random.default_rng(seed)
        truth = perturbed(rng)
        data = exact_data(truth, TRUE_OFFSETS)
        noisy = JointSets(data.q_rad + rng.normal(0, MODEL.encoder_noise_rad, data.q_rad.shape), data.placements,
                          data.joint_names)
        res = identify(MODEL, noisy)
        fired.append(not res.adequacy["passed"])
        assert not res.ok or not fired[-1]
    assert sum(fired) >= 5        # 0.1 mm / 0.01 deg errors: the offsets-only model does not fit
    nominal = exact_data(MODEL, TRUE_OFFSETS)
    rng = np.random.default_rng(9)
    noisy = JointSets(nominal.q_rad + rng.normal(0, MODEL.encoder_noise_rad, nominal.q_rad.shape),
                      nominal.placements, nominal.joint_names)
    assert identify(MODEL, noisy).adequacy["passed"]


# ------------------------------------------------------------------ full scope


def test_full_scope_refuses_fixed_roll():
    data = exact_data(MODEL, TRUE_OFFSETS, design=PoseDesign(s_m=(-0.12, -0.06, 0.0, 0.06, 0.12), phi_rad=(0.0,)))
    with pytest.raises(DataError, match="base parameters"):
        identify_scope(MODEL, data, scope="full")


def test_full_scope_on_random_robots_against_the_oracle():
    """Exact data of perturbed robots: the full scope recovers the offsets (the offsets-only fit is biased
    and fails its adequacy test), and the calibrated model's beams match the truth at held-out poses."""
    for seed in range(3):
        rng = np.random.default_rng(100 + seed)
        truth = perturbed(rng)
        data = exact_data(truth, TRUE_OFFSETS)
        o, d = rtb_beam(truth, data.q_rad, TRUE_OFFSETS)          # independent forward model: on lines
        for lab in set(data.placements):
            idx = [i for i, p in enumerate(data.placements) if p == lab]
            assert _line_distance(o[idx], d[idx]) < 1e-9
        # Realistic noise on the readings, so the adequacy test has a scale.
        noisy = JointSets(data.q_rad + rng.normal(0, MODEL.encoder_noise_rad, data.q_rad.shape), data.placements,
                          data.joint_names)
        off = identify_scope(MODEL, noisy, scope="offsets")
        assert not off.ok and not off.adequacy["passed"]
        res = identify_scope(MODEL, data, scope="full")
        assert res.ok and res.model_scope == "full" and len(res.parameters) == 21
        assert np.degrees(np.abs(res.offsets_rad - TRUE_OFFSETS)[1:]).max() < 2e-4
        assert {f["name"] for f in res.fixed_parameters} >= {"a_2", "delta_1", "d_1", "a_6", "alpha_6"}
        # Held out: random poses, beams of the calibrated model against the true robot's (oracle).
        cal = res.calibrated_model()
        q = rng.uniform(-1.0, 1.0, (20, 6))
        o_t, d_t = rtb_beam(truth, q, TRUE_OFFSETS)
        o_c, d_c = beam(cal, q)
        # The beams' directions: no gauge of the full scope changes them (a_2 fixes the length scale,
        # d_1 the base height, both move origins only; the base yaw delta_1 is 0 in truth and model).
        ang = np.degrees(np.arccos(np.clip(np.einsum("ni,ni->n", d_t, d_c), -1, 1)))
        assert ang.max() < 5e-4


def test_base_parameters_do_not_depend_on_rounding():
    """d_6 and oz (and d_2, d_3 on the parallel axes 2-3) have the same effect on every beam: a tie. The first
    candidate is chosen, whatever rounding-level noise (1e-14 rad) the readings carry; pivoted QR alone
    broke the tie by rounding and named either."""
    rng = np.random.default_rng(31)
    truth = perturbed(rng)
    data = exact_data(truth, TRUE_OFFSETS)
    noisy = data.q_rad + rng.normal(0, MODEL.encoder_noise_rad, data.q_rad.shape)
    cfg = IdentificationConfig(initial={f"delta_{i + 1}": v for i, v in enumerate(TRUE_OFFSETS)})
    chosen = set()
    for seed in range(12):
        q = noisy + np.random.default_rng(seed).normal(0, 1e-14, noisy.shape)
        base = select_base_parameters(MODEL, JointSets(q, data.placements, data.joint_names), cfg)
        chosen.add(base.names)
    assert len(chosen) == 1
    names = chosen.pop()
    assert "d_6" in names and "oz" not in names and "d_2" in names and "d_3" not in names


def test_full_scope_monte_carlo_within_crlb():
    """Noisy readings of one perturbed robot: the spread of every base parameter (the offsets and the
    geometry) is within 20 % of its CRLB, over 200 runs (the spread's own standard error: 5 %).

    The beams are exactly on their lines (no PSD noise), so the noise model says so (a PSD noise of 1 nm)."""
    rng = np.random.default_rng(77)
    truth = perturbed(rng)
    exact = exact_data(truth, TRUE_OFFSETS)
    base = select_base_parameters(MODEL, exact, IdentificationConfig(initial={f"delta_{i + 1}": v for i, v in
                                                                              enumerate(TRUE_OFFSETS)}))
    cfg = IdentificationConfig(parameters=base.names, sigma_psd_m=1e-9)
    pred = predicted_std(truth, exact, TRUE_OFFSETS, truth.laser, cfg)
    values = []
    for _ in range(200):
        q = exact.q_rad + rng.normal(0, MODEL.encoder_noise_rad, exact.q_rad.shape)
        res = identify(MODEL, JointSets(q, exact.placements, exact.joint_names), cfg)
        assert res.converged
        values.append(res.values)
    ratio = np.std(values, axis=0) / np.array([pred[n] for n in base.names])
    assert np.all(np.abs(ratio - 1) < 0.2), dict(zip(base.names, ratio.round(3)))
    # Unbiased: the mean error of the offsets is within 3 standard errors.
    err = np.array(values)[:, :5] - TRUE_OFFSETS[1:]
    assert np.all(np.abs(err.mean(axis=0)) < 3 * err.std(axis=0) / np.sqrt(len(err)))


# ------------------------------------------------------------------ the CLI and the second cell


def test_cli_dh_error_cell_offsets_exit_3_full_scope_and_output_model(tmp_path, capsys):
    cell_file = config_path("sim_cell_dh_errors.yaml")
    cell = load_cell(cell_file)
    assert cell.true_model is not None and cell.true_model.has_beta
    bag = tmp_path / "bag"
    assert main(["simulate", "--cell", str(cell_file), "--bag", str(bag), "--json"]) == 3     # offsets only
    doc = json.loads(capsys.readouterr().out)
    assert doc["result"]["adequacy"]["passed"] is False
    assert doc["result"]["model_scope"] == "offsets"
    urdf, corr, out_model = tmp_path / "x.urdf", tmp_path / "c.csv", tmp_path / "m.yaml"
    assert main(["identify", str(bag), "--json", "--urdf", str(urdf), "--corrections", str(corr),
                 "--output-model", str(out_model)]) == 3
    captured = capsys.readouterr()
    assert "adequacy" in captured.err
    assert not urdf.exists() and not corr.exists() and not out_model.exists()
    # The full scope: passes, within the predicted bound, and writes the calibrated model.
    assert main(["identify", str(bag), "--json", "--model-scope", "full", "--output-model", str(out_model)]) == 0
    full = json.loads(capsys.readouterr().out)
    assert full["model_scope"] == "full" and full["adequacy"]["passed"]
    assert {b["name"] for b in full["base_parameters"]} >= {"delta_2", "beta_2", "alpha_2"}
    for j in range(2, 7):
        err = full["offsets_deg"][f"joint_{j}"] - np.degrees(cell.offsets_rad[j - 1])
        assert abs(err) < 3.5 * full["std_deg"][f"joint_{j}"]
    assert full["std_deg"]["joint_2"] <= 0.005                  # the cell's full-scope design
    # Not over an existing file.
    assert main(["identify", str(bag), "--model-scope", "full", "--output-model", str(out_model)]) == 2
    capsys.readouterr()
    # Identifying again with the calibrated model: corrections ~ 0, in either scope.
    again = load_model(out_model)
    assert again.has_beta and again.zero_offsets_rad[1] != 0
    for scope in ("full", "offsets"):
        assert main(["identify", str(bag), "--json", "--model", str(out_model), "--model-scope", scope]) == 0
        doc2 = json.loads(capsys.readouterr().out)
        assert doc2["adequacy"]["passed"]
        assert max(abs(v) for v in doc2["offsets_deg"].values()) < 1e-5
        for b in doc2["base_parameters"]:
            # The mount's parameters are its own values (the calibrated model's), the rest corrections.
            expected = again.laser.params[b["name"]] if b["name"] in ("b1", "b2", "oy", "oz") else 0.0
            assert abs(b["value"] - expected) < 1e-9, b
    # --force writes what the adequacy test refused, and still exits 3.
    assert main(["identify", str(bag), "--corrections", str(corr), "--force"]) == 3
    assert corr.exists()


def test_reference_length_recovers_the_geometry(tmp_path, capsys):
    """With a_2 set to the true robot's (--reference-length-m), the full scope recovers the DH errors of
    the parameters it identifies on their own (exact data of a perturbed robot, beta_2 included)."""
    rng = np.random.default_rng(11)
    truth = perturbed(rng, beta2_rad=0.01 * DEG)
    data = exact_data(truth, TRUE_OFFSETS)
    bag = tmp_path / "bag"
    write_joint_sets(bag, data)
    assert main(["identify", str(bag), "--json", "--model-scope", "full",
                 "--reference-length-m", repr(float(truth.a_m[1]))]) == 0
    doc = json.loads(capsys.readouterr().out)
    got = {b["name"]: b["value"] for b in doc["base_parameters"]}
    for k in ("a_3", "a_4", "a_5", "d_4", "d_5"):
        i = int(k[-1]) - 1
        true = (truth.a_m if k[0] == "a" else truth.d_m)[i] - (MODEL.a_m if k[0] == "a" else MODEL.d_m)[i]
        assert got[k] == pytest.approx(true, abs=2e-7), k
    for i in (2, 3, 4, 5):
        assert got[f"alpha_{i}"] == pytest.approx(truth.alpha_rad[i - 1] - MODEL.alpha_rad[i - 1], abs=1e-6)
    assert got["beta_2"] == pytest.approx(0.01 * DEG, abs=1e-6)
    # d_2 and d_3 only act through their sum: d_2 carries it.
    assert got["d_2"] == pytest.approx(truth.d_m[1] + truth.d_m[2], abs=2e-7)
    assert main(["identify", str(bag), "--model-scope", "full", "--reference-length-m", "2.0"]) == 2


@pytest.mark.parametrize("name, index, size", [("a_4", 3, 1e-4), ("d_6", 5, 1e-4), ("alpha_3", 2, 0.01 * DEG)])
def test_bias_budget_predicts_the_offsets_fit_bias(name, index, size):
    """The alias matrix against the real thing: a robot off by one tolerance in one DH parameter, fitted
    with the offsets only; the bias of delta_2..delta_6 is what the budget says (to first order)."""
    from dual_psd_calib.core.identification import bias_budget
    kind = name.split("_")[0]
    field = {"a": "a_m", "d": "d_m", "alpha": "alpha_rad"}[kind]
    values = getattr(MODEL, field).copy()
    values[index] += size
    truth = dataclasses.replace(MODEL, **{field: values})
    data = exact_data(truth, TRUE_OFFSETS)
    res = identify(MODEL, data)
    bias = res.offsets_rad[1:] - TRUE_OFFSETS[1:]
    predicted = bias_budget(MODEL, data, res)[name]
    assert np.abs(bias).max() > 1e-5                        # a real bias, the budget's size
    np.testing.assert_allclose(predicted, bias, atol=0.03 * np.abs(bias).max())


def test_design_for_the_full_scope_predicts_the_base_parameters_bound(capsys):
    """design --model-scope full: the optimised grid's CRLB of the offsets with the geometry estimated too,
    larger than the offsets-only bound of the same design (more parameters from the same poses)."""
    import json
    from pathlib import Path

    from dual_psd_calib.cli.main import main
    cell = str(Path(__file__).resolve().parent.parent / "config" / "sim_cell.yaml")
    assert main(["design", "--cell", cell, "--model-scope", "full", "--json"]) == 0
    full = json.loads(capsys.readouterr().out)
    assert full["model_scope"] == "full" and set(full["predicted_std_deg"]) == {f"delta_{i}" for i in range(2, 7)}
    assert main(["design", "--cell", cell, "--json"]) == 0
    offsets = json.loads(capsys.readouterr().out)
    assert all(0 < offsets["default_design_predicted_std_deg"][k] < full["default_design_predicted_std_deg"][k]
               for k in offsets["default_design_predicted_std_deg"])
