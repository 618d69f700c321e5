"""A simulated calibration cell: the hidden truth and an offline campaign.

The same kinematics and optics as the estimator are used to make the data;
only the parameters differ (true offsets and mount, where the estimator
starts from the nominal model).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..core.design import PoseDesign, _align, aim_pose, trace_design
from ..core.geometry import perpendicular_basis, rotation
from ..core.jointsets import JointSets
from ..core.kinematics import beam_jacobians, fk, ik, nearest_equivalent
from ..core.model import LaserMount, RobotModel, load_model, load_yaml, read_vector
from ..core.optics import DualPSD, image_jacobian, pose_from_incident_line, spots
from ..errors import InputError, ModelError


@dataclass(frozen=True)
class Placement:
    """Where the device stands, and the pose an operator jogs the robot to first."""

    label: str
    psd1_position_m: np.ndarray
    incident_direction: np.ndarray
    roll_rad: float = 0.0
    standoff_m: float = 0.35          # laser origin to PSD1 at the first aimed pose
    start_roll_rad: float = 0.0       # flange roll about the beam at the first pose
    # Where the operator leaves the robot before aiming: the first aimed pose
    # plus this error (readings, rad): a few millimetres off both PSDs.
    start_error_rad: tuple[float, ...] = (0.0015, -0.001, 0.001, 0.002, -0.002, 0.0)
    # Roughly where the operator wants the arm (readings, rad; None: the aimed pose with the smallest
    # joint values). The first aimed pose is the one nearest to it, joint 6 unwrapped past +-180 deg if so.
    near_rad: tuple[float, ...] | None = None


@dataclass(frozen=True)
class SimCell:
    model: RobotModel
    device: DualPSD
    offsets_rad: np.ndarray
    mount: LaserMount
    placements: tuple[Placement, ...]
    design: PoseDesign
    encoder_noise_rad: float
    encoder_resolution_rad: float
    psd_noise_m: float
    seed: int = 1
    # The true robot when its geometry is not the nominal model's (truth.dh_errors): the arm and the
    # virtual device use it, the estimator only ever sees ``model``.
    true_model: RobotModel | None = None
    path: Path | None = field(default=None, compare=False)
    model_path: Path | None = field(default=None, compare=False)
    _designs: dict = field(default_factory=dict, compare=False, repr=False, init=False)

    @property
    def truth_model(self) -> RobotModel:
        return self.model if self.true_model is None else self.true_model

    def placed_device(self, placement: Placement) -> DualPSD:
        R, t = pose_from_incident_line(self.device, placement.psd1_position_m, placement.incident_direction,
                                       placement.roll_rad)
        return self.device.placed(R, t)

    def first_aimed_pose(self, placement: Placement) -> np.ndarray:
        """True-robot readings with the beam on the placement's line, standoff_m before PSD1."""
        dev = self.placed_device(placement)
        c1, d = dev.incident_line()
        E = perpendicular_basis(d)
        # Roll reference: flange Z as close to "up" in the plane normal to the beam as possible.
        z = E[:, 1] if abs(E[:, 1][2]) > abs(E[:, 0][2]) else E[:, 0]
        z = z * np.sign(z[2] or 1.0)
        R = np.column_stack([d, np.cross(z, d), z])
        R_ref = _align(R, self.mount, d)
        best = None
        for phi in np.radians(np.arange(0, 360, 15)) + placement.start_roll_rad:
            T = aim_pose(c1, d, -placement.standoff_m, phi, R_ref, self.mount)
            near = None if placement.near_rad is None else np.asarray(placement.near_rad)
            sols = ik(self.truth_model, T, self.offsets_rad, within_limits=True, near=near)
            if len(sols):
                theta5 = sols[:, 4] + self.model.theta_home_rad[4] + self.offsets_rad[4]
                sols = sols[np.abs(np.sin(theta5)) > 0.2]
            for s in sols:
                score = np.abs(s if near is None else s - near).max()
                if best is None or score < best[0]:
                    best = (score, s)
        if best is None:
            raise InputError(f"placement '{placement.label}': no reachable aimed pose {placement.standoff_m} m "
                             "before PSD1; move the device closer to the robot")
        return best[1]

    def designed_poses(self, placement: Placement):
        """The exact aimed poses of the design at this placement, walked as the aimer walks it (cached)."""
        if placement.label not in self._designs:
            c1, d = self.placed_device(placement).incident_line()
            self._designs[placement.label] = trace_design(self.truth_model, c1, d, self.first_aimed_pose(placement),
                                                          self.design, delta=self.offsets_rad, mount=self.mount)
        return self._designs[placement.label]

    def start_pose(self, placement: Placement, near: np.ndarray | None = None) -> np.ndarray:
        """The pose an operator jogs to for this placement: near, not on, the line.

        ``near``: the arm's readings now; multi-turn joints then take the equivalent nearest to them.
        """
        q = self.first_aimed_pose(placement) + np.asarray(placement.start_error_rad)
        return q if near is None else nearest_equivalent(self.model, q, near)

    def rough_pose(self, placement: Placement, offset_m: float, tilt_rad: float, azimuth_rad: float = 0.0,
                   near: np.ndarray | None = None) -> np.ndarray:
        """Where an operator might leave the arm: the beam ``offset_m`` from PSD1's centre, ``tilt_rad`` off the line.

        The first aimed pose turned by ``tilt_rad`` about PSD1's centre (about an axis across the beam set by
        ``azimuth_rad``) and then shifted sideways by ``offset_m``; true kinematics (the sim knows the device).
        """
        c1, d = self.placed_device(placement).incident_line()
        q_aim = self.first_aimed_pose(placement)
        E = perpendicular_basis(d)
        u = E @ np.array([np.cos(azimuth_rad), np.sin(azimuth_rad)])
        v = E @ np.array([-np.sin(azimuth_rad + 1.0), np.cos(azimuth_rad + 1.0)])
        R = rotation(v, tilt_rad)
        M = np.eye(4)
        M[:3, :3] = R
        M[:3, 3] = c1 - R @ c1 + offset_m * u
        ref = q_aim if near is None else nearest_equivalent(self.model, q_aim, near)
        sols = ik(self.truth_model, M @ fk(self.truth_model, q_aim, self.offsets_rad), self.offsets_rad,
                  within_limits=True, near=ref)
        if not len(sols):
            raise InputError(f"placement '{placement.label}': no rough pose {offset_m * 1e3:.0f} mm / "
                             f"{np.degrees(tilt_rad):.1f} deg off the line within the joint limits")
        return sols[np.argmin(np.abs(sols - ref).max(axis=1))]

    def placement(self, label: str) -> Placement:
        for p in self.placements:
            if p.label == label:
                return p
        raise InputError(f"sim cell: no placement '{label}' (have: {', '.join(p.label for p in self.placements)})")


def _num(raw: dict, key: str, default: float, where: str, minimum: float = 0.0) -> float:
    v = raw.get(key, default)
    if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v < minimum:
        raise ModelError(f"{where}: '{key}' must be a number >= {minimum}")
    return float(v)


def _section(raw: dict, key: str, where: str) -> dict:
    """raw[key] as a mapping ({} if absent), or a ModelError."""
    v = raw.get(key)
    if v is None:
        return {}
    if not isinstance(v, dict):
        raise ModelError(f"{where}: '{key}' must be a mapping, got {type(v).__name__}")
    return v


def _numbers(raw: dict, key: str, default, where: str) -> tuple[float, ...]:
    """raw[key] as a non-empty list of finite numbers (not strings), or a ModelError."""
    v = raw.get(key, default)
    if not isinstance(v, (list, tuple)) or not v or \
            not all(isinstance(x, (int, float)) and not isinstance(x, bool) and np.isfinite(x) for x in v):
        raise ModelError(f"{where}: '{key}' must be a non-empty list of finite numbers")
    return tuple(float(x) for x in v)


def _direction(raw: dict, key: str, where: str) -> np.ndarray:
    """raw[key] as a 3-vector that has a direction (not zero), or a ModelError."""
    v = read_vector(raw, key, 3, where)
    if not np.linalg.norm(v) > 1e-12:
        raise ModelError(f"{where}: '{key}' must be a non-zero 3-vector (a direction), got {v.tolist()}")
    return v


def _seed(raw: dict, where: str) -> int:
    v = raw.get("seed", 1)
    if not isinstance(v, int) or isinstance(v, bool) or not 0 <= v < 2**63:
        raise ModelError(f"{where}: 'seed' must be a whole number >= 0, got {v!r}")
    return v


def load_cell(path: str | Path | None = None) -> SimCell:
    """Load a sim cell YAML (default: the packaged ``config/sim_cell.yaml``)."""
    from ..resources import config_path
    path = Path(path) if path is not None else config_path("sim_cell.yaml")
    raw = load_yaml(path, "sim cell")
    where = f"sim cell {path}"
    model_ref = raw.get("robot_model", "irb120.yaml")
    if not isinstance(model_ref, str) or not model_ref:
        raise ModelError(f"{where}: 'robot_model' must be a file name")
    model_path = Path(model_ref)
    if not model_path.is_absolute():
        local = path.parent / model_path
        model_path = local if local.is_file() else config_path(str(model_ref))
    model = load_model(model_path)
    truth = _section(raw, "truth", where)
    offsets = read_vector(truth, "offsets_rad", 6, where + " truth")
    laser = _section(truth, "laser", where + " truth")
    try:
        mount = LaserMount(origin_m=laser.get("origin_m", [0, 0, 0]), direction=laser.get("direction", [1, 0, 0]))
    except (TypeError, ValueError, AttributeError):
        raise ModelError(f"{where}: truth.laser needs origin_m and direction 3-vectors") from None
    dev = _section(raw, "device", where)
    device = DualPSD.standard(separation_m=_num(dev, "separation_m", 0.06, where),
                              incidence_rad=_num(dev, "incidence_rad", np.radians(30), where),
                              half_width_m=_num(dev, "half_width_m", 5e-3, where))
    placements = []
    if not isinstance(raw.get("placements") or [], list):
        raise ModelError(f"{where}: 'placements' must be a list")
    for i, p in enumerate(raw.get("placements") or []):
        w = f"{where} placement {i + 1}"
        if not isinstance(p, dict):
            raise ModelError(f"{w}: must be a mapping")
        placements.append(Placement(
            label=str(p.get("label", f"placement_{i + 1}")),
            psd1_position_m=read_vector(p, "psd1_position_m", 3, w),
            incident_direction=_direction(p, "incident_direction", w),
            roll_rad=_num(p, "roll_rad", 0.0, w, minimum=-np.inf),
            standoff_m=_num(p, "standoff_m", 0.35, w),
            start_roll_rad=_num(p, "start_roll_rad", 0.0, w, minimum=-np.inf),
            **({"start_error_rad": tuple(read_vector(p, "start_error_rad", 6, w))} if "start_error_rad" in p else {}),
            **({"near_rad": tuple(read_vector(p, "near_rad", 6, w))} if "near_rad" in p else {}),
        ))
    if not placements:
        raise ModelError(f"{where}: needs at least one entry under 'placements'")
    if len({p.label for p in placements}) != len(placements):
        raise ModelError(f"{where}: placement labels must be distinct")
    des = _section(raw, "design", where)
    design = PoseDesign(s_m=_numbers(des, "s_m", [-0.1, 0.0, 0.1], where + " design"),
                        phi_rad=_numbers(des, "phi_rad", [-np.pi / 2, 0.0, np.pi / 2], where + " design"))
    noise = _section(raw, "noise", where)
    return SimCell(
        true_model=_true_model(model, truth, where),
        model=model, device=device, offsets_rad=offsets, mount=mount, placements=tuple(placements),
        design=design,
        encoder_noise_rad=_num(noise, "encoder_noise_rad", model.encoder_noise_rad, where),
        encoder_resolution_rad=_num(noise, "encoder_resolution_rad", 0.0, where),
        psd_noise_m=_num(noise, "psd_noise_m", 2e-6, where),
        seed=_seed(raw, where),
        path=path,
        model_path=Path(model_path),
    )


def _true_model(model: RobotModel, truth: dict, where: str) -> RobotModel | None:
    """The nominal model plus ``truth.dh_errors`` (a_m, alpha_rad, d_m, beta_rad: 6 values each, each
    optional), or None when there are none."""
    import dataclasses
    errors = truth.get("dh_errors")
    if not errors:
        return None
    if not isinstance(errors, dict):
        raise ModelError(f"{where}: truth.dh_errors must be a mapping of a_m, alpha_rad, d_m, beta_rad")
    unknown = set(errors) - {"a_m", "alpha_rad", "d_m", "beta_rad"}
    if unknown:
        raise ModelError(f"{where}: truth.dh_errors: unknown key(s) {', '.join(sorted(unknown))}")
    e = {k: read_vector(errors, k, 6, where + " truth.dh_errors") if k in errors else np.zeros(6)
         for k in ("a_m", "alpha_rad", "d_m", "beta_rad")}
    return dataclasses.replace(model, a_m=model.a_m + e["a_m"], alpha_rad=model.alpha_rad + e["alpha_rad"],
                               d_m=model.d_m + e["d_m"], beta_rad=model.beta_rad + e["beta_rad"],
                               name=f"{model.name} (true geometry)")


def aim_with_error(cell: SimCell, device: DualPSD, q: np.ndarray, target: np.ndarray,
                   iterations: int = 3) -> np.ndarray:
    """True-robot readings whose spots sit at ``target`` (N, 4) [m]: Newton on the true image Jacobian."""
    q = np.array(q, dtype=float)
    for _ in range(iterations):
        o, d, J_o, J_d, _ = beam_jacobians(cell.truth_model, q, cell.offsets_rad, cell.mount)
        e = spots(device, o, d).vector - target
        Ji = image_jacobian(device, o, d, J_o, J_d)
        q = q - np.einsum("nij,nj->ni", np.linalg.pinv(Ji), e)
    return q


@dataclass
class OfflineCampaign:
    joint_sets: JointSets
    exact_joint_sets: JointSets          # the same poses, perfectly aimed and read
    skipped: dict[str, list[tuple[float, float]]]


def simulate_campaign(cell: SimCell, rng: np.random.Generator | None = None) -> OfflineCampaign:
    """Every placement's design, aimed with PSD noise and read with encoder noise."""
    rng = np.random.default_rng(cell.seed) if rng is None else rng
    qs, exact, labels, skipped = [], [], [], {}
    for pl in cell.placements:
        dev = cell.placed_device(pl)
        poses = cell.designed_poses(pl)
        skipped[pl.label] = poses.skipped
        # The aimer stops when the *measured* spots are centred: the true spots
        # are off by the measurement noise.
        target = rng.normal(0.0, cell.psd_noise_m, (len(poses.q_rad), 4))
        q_aimed = aim_with_error(cell, dev, poses.q_rad, target) if cell.psd_noise_m > 0 else poses.q_rad
        q_read = q_aimed + rng.normal(0.0, cell.encoder_noise_rad, q_aimed.shape)
        if cell.encoder_resolution_rad > 0:
            q_read = np.round(q_read / cell.encoder_resolution_rad) * cell.encoder_resolution_rad
        qs.append(q_read)
        exact.append(poses.q_rad)
        labels += [pl.label] * len(q_read)
    names = cell.model.joint_names
    return OfflineCampaign(JointSets(np.vstack(qs), tuple(labels), names),
                           JointSets(np.vstack(exact), tuple(labels), names), skipped)


@dataclass
class AimedCampaign:
    """The aimer's own campaign run on the sim cell with an instant arm: what it recorded and what it cost."""

    joint_sets: JointSets                # the recorded readings (encoder noise added)
    reports: list                        # one core.aiming.CampaignReport per placement
    probes: list[int]                    # probes per placement (0: the sensitivity was carried over)
    arm_moves: list[int]                 # moves the arm made per placement (counted by the arm, not the aimer)
    exact_q_rad: np.ndarray              # (N, 6) where the arm really was at each record (no encoder noise)


def aimed_campaign(cell: SimCell, *, predict: bool = True, psd_noise_m: float = 0.6e-6, seed: int = 0,
                   config=None, predictor=None, log=None) -> AimedCampaign:
    """Every placement's design walked by the aimer (core.aiming.Aimer, as the node runs it) on the true cell.

    The arm is instant and exact (the true kinematics at the commanded readings); the spots are the true
    optics plus white noise. ``predict``: one MovePredictor (or ``predictor``) across the placements and the device
    sensitivity carried from one to the next, or else probed by four moves (the node's ``predict_moves``);
    False walks every move and probes every joint (the former strategy).
    """
    from ..core.aiming import AimConfig, Aimer
    from ..core.kinematics import beam
    from ..core.optics import spots
    from ..core.predict import MovePredictor
    rng = np.random.default_rng(seed)
    predictor = (predictor or MovePredictor(cell.model)) if predict else None
    config = config or AimConfig()
    qs, exact, labels, reports, probes, arm_moves, prior = [], [], [], [], [], [], None
    q_now = None
    for pl in cell.placements:
        dev = cell.placed_device(pl)
        state = {"q": cell.start_pose(pl, near=q_now), "moves": 0}

        def move(q, state=state):
            state["q"] = np.array(q, dtype=float)
            state["moves"] += 1

        def measure(state=state, dev=dev):
            o, d = beam(cell.truth_model, state["q"], cell.offsets_rad, cell.mount)
            return spots(dev, o[None], d[None]).vector[0] + rng.normal(0.0, psd_noise_m, 4)

        def record(_sp, state=state, label=pl.label):
            exact.append(state["q"].copy())
            qs.append(state["q"] + rng.normal(0.0, cell.encoder_noise_rad, 6))
            labels.append(label)

        aimer = Aimer(cell.model, config, move, measure, state["q"], predictor=predictor, prior_sensitivity=prior,
                      probe_mode="deviations" if predict else "joints", log=log)
        reports.append(aimer.run_campaign(cell.design, record))
        probes.append(aimer.probes)
        arm_moves.append(state["moves"])
        prior = aimer.sensitivity if predict else None
        q_now = state["q"]
    return AimedCampaign(JointSets(np.array(qs), tuple(labels), cell.model.joint_names), reports, probes,
                         arm_moves, np.array(exact))
