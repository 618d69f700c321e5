"""Robot and laser-mount models, loaded from YAML (SI units)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from ..errors import ModelError

N_JOINTS = 6
# Joint acceleration limit [rad/s^2] of a model that gives none (sim_robot's default, too).
DEFAULT_ACCELERATION_RAD_S2 = 30.0


MAX_LENGTH_M = 100.0            # no robot arm has a link (or a laser offset) longer than this


def read_vector(raw, key: str, n: int, where: str) -> np.ndarray:
    """raw[key] as n finite floats, or a ModelError naming the file and the key."""
    try:
        v = np.asarray(raw[key], dtype=float).reshape(-1)
    except KeyError:
        raise ModelError(f"{where}: missing key '{key}'") from None
    except (TypeError, ValueError):
        raise ModelError(f"{where}: '{key}' must be a list of numbers") from None
    if v.shape != (n,):
        raise ModelError(f"{where}: '{key}' must have {n} values, has {v.size}")
    if not np.isfinite(v).all():
        raise ModelError(f"{where}: '{key}' has a non-finite value")
    return v


def _positive(v: np.ndarray, key: str, where: str) -> np.ndarray:
    if not (v > 0).all():
        raise ModelError(f"{where}: every value of '{key}' must be > 0")
    return v


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class LaserMount:
    """Beam origin and unit direction in the flange frame {E}.

    The identifiable parametrisation is direction ∝ (1, b1, b2) and origin
    (0, oy, oz): the offset along the beam changes nothing we can observe.
    """

    origin_m: np.ndarray = field(default_factory=lambda: np.zeros(3))
    direction: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0]))

    def __post_init__(self) -> None:
        o = np.asarray(self.origin_m, dtype=float).reshape(3)
        d = np.asarray(self.direction, dtype=float).reshape(3)
        n = np.linalg.norm(d)
        if not (np.isfinite(o).all() and np.isfinite(d).all()) or n < 1e-12:
            raise ModelError("laser mount: origin and direction must be finite, direction non-zero")
        object.__setattr__(self, "origin_m", _frozen(o))
        object.__setattr__(self, "direction", _frozen(d / n))
        object.__setattr__(self, "_vectors", _frozen(np.stack((self.origin_m, self.direction))))

    @classmethod
    def from_params(cls, b1: float = 0.0, b2: float = 0.0, oy_m: float = 0.0, oz_m: float = 0.0) -> "LaserMount":
        return cls(origin_m=np.array([0.0, oy_m, oz_m]), direction=np.array([1.0, b1, b2]))

    @staticmethod
    def vectors_of_params(b1: float, b2: float, oy_m: float, oz_m: float) -> np.ndarray:
        """The origin and unit direction (2, 3) of ``from_params(b1, b2, oy_m, oz_m)``, in floats and
        unchecked: a fit that estimates the mount needs them at every point it evaluates, where building
        (and checking) a LaserMount cost 30 us of a 0.3 ms residual."""
        n = math.sqrt(1.0 + b1 * b1 + b2 * b2)
        return np.array(((0.0, oy_m, oz_m), (1.0 / n, b1 / n, b2 / n)))

    @property
    def params(self) -> dict[str, float]:
        """(b1, b2, oy, oz) of this mount; the origin is moved along the beam to x = 0."""
        d = self.direction
        if abs(d[0]) < 1e-9:
            raise ModelError("laser mount: beam direction must have a +X component")
        o = self.origin_m - self.origin_m[0] / d[0] * d
        return {"b1": d[1] / d[0], "b2": d[2] / d[0], "oy": float(o[1]), "oz": float(o[2])}


def _dh_basis(model: "RobotModel") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The link transforms' constant parts. Rows x and y of the top 3 x 4 of Rz(theta) Tz(d) Tx(a)
    Rx(alpha) Ry(beta) are cos(theta) Kc + sin(theta) Ks, row z does not depend on theta: Kc and Ks
    (6, 2, 4, 1) (rows x, y by columns; the last axis broadcasts over configurations), row z (6, 4, 1)."""
    # Rz Tz Tx Rx has rows x, y of Kc = [1 0 0 a; 0 ca -sa 0], Ks = [0 -ca sa 0; 1 0 0 a] and row z
    # [0 sa ca d]; Ry(beta) on the right turns columns x and z: x' = x cb - z sb, z' = x sb + z cb.
    # Written out per entry (20 rows of 6 joints in one array): a fit builds a corrected model at every
    # point it evaluates, and this was most of the 0.1 ms that cost.
    ca, sa, a, d = np.cos(model.alpha_rad), np.sin(model.alpha_rad), model.a_m, model.d_m
    cb, sb = np.cos(model.beta_rad), np.sin(model.beta_rad)
    B = np.zeros((5, 4, N_JOINTS))            # rows: Kc x, Kc y, Ks x, Ks y, row z; columns x, y, z, o
    B[0, 0], B[0, 2], B[0, 3] = cb, sb, a
    B[1, 0], B[1, 1], B[1, 2] = sa * sb, ca, -sa * cb
    B[2, 0], B[2, 1], B[2, 2] = -B[1, 0], -ca, -B[1, 2]
    B[3] = B[0]
    B[4, 0], B[4, 1], B[4, 2], B[4, 3] = -ca * sb, sa, ca * cb, d
    B = _frozen(B.transpose(2, 0, 1)[..., None])                       # (6, 5, 4, 1)
    return B[:, :2], B[:, 2:4], B[:, 4]


def _derived(model: "RobotModel") -> dict:
    """What a model keeps beside its fields, for the kinematics: asked at every FK call."""
    # The Hayati rotation is skipped (the fast path) when all are 0.
    return {"_has_beta": bool(model.beta_rad.any()), "_dh_basis": _dh_basis(model),
            "_theta_zero_rad": _frozen(model.theta_home_rad + model.zero_offsets_rad)}


@dataclass(frozen=True)
class RobotModel:
    """Standard-DH serial arm: theta_i = q_i + theta_home_i + delta_i."""

    name: str
    joint_names: tuple[str, ...]
    a_m: np.ndarray
    alpha_rad: np.ndarray
    d_m: np.ndarray
    theta_home_rad: np.ndarray
    lower_rad: np.ndarray
    upper_rad: np.ndarray
    max_velocity_rad_s: np.ndarray
    encoder_noise_rad: float = 1.7453292519943295e-05
    laser: LaserMount = field(default_factory=LaserMount)
    # The drive's acceleration limits; what the aimer's acceleration_scale scales.
    max_acceleration_rad_s2: np.ndarray = field(default_factory=lambda: np.full(N_JOINTS, DEFAULT_ACCELERATION_RAD_S2))
    # A calibrated model's identified joint zeros: theta_i = q_i + theta_home_i + zero_offsets_i (+ delta_i).
    zero_offsets_rad: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    # Hayati angle of each link: a rotation about its y axis after its DH transform (for near-parallel
    # axes, where a change of d is ill-defined); 0 where unused.
    beta_rad: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))

    def __post_init__(self) -> None:
        for k in ("a_m", "alpha_rad", "d_m", "theta_home_rad", "lower_rad", "upper_rad", "max_velocity_rad_s",
                  "max_acceleration_rad_s2", "zero_offsets_rad", "beta_rad"):
            object.__setattr__(self, k, _frozen(getattr(self, k)))
        for k in ("a_m", "alpha_rad", "d_m", "theta_home_rad", "zero_offsets_rad", "beta_rad"):
            if getattr(self, k).shape != (N_JOINTS,):
                raise ModelError(f"model {self.name}: '{k}' must have {N_JOINTS} values")
        if len(self.joint_names) != N_JOINTS or len(set(self.joint_names)) != N_JOINTS:
            raise ModelError(f"model {self.name}: needs {N_JOINTS} distinct joint names")
        if not (self.lower_rad < self.upper_rad).all():
            raise ModelError(f"model {self.name}: every lower joint limit must be below its upper limit")
        for k, v in _derived(self).items():
            object.__setattr__(self, k, v)

    def within_limits(self, q: np.ndarray, margin_rad: float = 0.0) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        return ((q >= self.lower_rad + margin_rad) & (q <= self.upper_rad - margin_rad)).all(axis=-1)

    @classmethod
    def from_dict(cls, raw: dict, where: str = "model") -> "RobotModel":
        if not isinstance(raw, dict):
            raise ModelError(f"{where}: expected a mapping at the top level")
        dh = raw.get("dh")
        if not isinstance(dh, dict):
            raise ModelError(f"{where}: missing 'dh' section")
        names = raw.get("joint_names", [f"joint_{i + 1}" for i in range(N_JOINTS)])
        if not isinstance(names, list) or not all(isinstance(n, str) and n for n in names):
            raise ModelError(f"{where}: 'joint_names' must be a list of non-empty strings")
        laser_raw = raw.get("laser") or {}
        try:
            laser = LaserMount(origin_m=laser_raw.get("origin_m", [0, 0, 0]),
                               direction=laser_raw.get("direction", [1, 0, 0]))
        except (TypeError, ValueError, AttributeError):
            raise ModelError(f"{where}: 'laser' needs origin_m and direction as 3-vectors") from None
        noise = raw.get("encoder_noise_rad", 1.7453292519943295e-05)
        if not isinstance(noise, (int, float)) or not np.isfinite(noise) or noise < 0:
            raise ModelError(f"{where}: 'encoder_noise_rad' must be a non-negative number")
        lengths = {k: read_vector(dh, k, N_JOINTS, where) for k in ("a_m", "d_m")}
        lengths["laser origin_m"] = np.asarray(laser.origin_m, dtype=float)
        for key, v in lengths.items():
            # Finite is not enough: 1e300 m overflows every product downstream (a singular fit, not an answer).
            if np.abs(v).max() > MAX_LENGTH_M:
                raise ModelError(f"{where}: '{key}' has a length of {np.abs(v).max():.3g} m; a robot's are "
                                 f"within {MAX_LENGTH_M:g} m")
        return cls(
            name=str(raw.get("name", "robot")),
            joint_names=tuple(names),
            a_m=lengths["a_m"],
            alpha_rad=read_vector(dh, "alpha_rad", N_JOINTS, where),
            d_m=lengths["d_m"],
            theta_home_rad=read_vector(dh, "theta_home_rad", N_JOINTS, where),
            lower_rad=read_vector(raw, "lower_rad", N_JOINTS, where),
            upper_rad=read_vector(raw, "upper_rad", N_JOINTS, where),
            max_velocity_rad_s=_positive(read_vector(raw, "max_velocity_rad_s", N_JOINTS, where),
                                         "max_velocity_rad_s", where)
            if "max_velocity_rad_s" in raw else np.full(N_JOINTS, np.pi),
            encoder_noise_rad=float(noise),
            laser=laser,
            max_acceleration_rad_s2=_positive(read_vector(raw, "max_acceleration_rad_s2", N_JOINTS, where),
                                              "max_acceleration_rad_s2", where)
            if "max_acceleration_rad_s2" in raw else np.full(N_JOINTS, DEFAULT_ACCELERATION_RAD_S2),
            # Absent means zeros: every nominal model file stays valid.
            zero_offsets_rad=read_vector(raw, "zero_offsets_rad", N_JOINTS, where)
            if raw.get("zero_offsets_rad") is not None else np.zeros(N_JOINTS),
            beta_rad=read_vector(dh, "beta_rad", N_JOINTS, where)
            if dh.get("beta_rad") is not None else np.zeros(N_JOINTS),
        )

    @property
    def has_beta(self) -> bool:
        return self._has_beta

    def _with_geometry(self, zero_offsets_rad, a_m, alpha_rad, d_m, beta_rad) -> "RobotModel":
        """This model with other zero offsets and DH geometry (6 values each): ``dataclasses.replace``
        without ``__post_init__``'s checks, which only look at what this keeps (the shapes of six values,
        the names, the limits). A fit builds one at every point it evaluates; the checks cost more than
        the rest."""
        new = object.__new__(RobotModel)
        new.__dict__.update(self.__dict__)
        for k, v in (("zero_offsets_rad", zero_offsets_rad), ("a_m", a_m), ("alpha_rad", alpha_rad),
                     ("d_m", d_m), ("beta_rad", beta_rad)):
            v = _frozen(v)
            if v.shape != (N_JOINTS,):
                raise ModelError(f"model {self.name}: '{k}' must have {N_JOINTS} values")
            new.__dict__[k] = v
        new.__dict__.update(_derived(new))
        return new

    def to_dict(self) -> dict:
        """This model in the schema of ``config/irb120.yaml`` (what ``from_dict`` reads)."""
        return {
            "name": self.name, "joint_names": list(self.joint_names),
            "dh": {"a_m": self.a_m.tolist(), "alpha_rad": self.alpha_rad.tolist(), "d_m": self.d_m.tolist(),
                   "theta_home_rad": self.theta_home_rad.tolist(), "beta_rad": self.beta_rad.tolist()},
            "zero_offsets_rad": self.zero_offsets_rad.tolist(),
            "lower_rad": self.lower_rad.tolist(), "upper_rad": self.upper_rad.tolist(),
            "max_velocity_rad_s": self.max_velocity_rad_s.tolist(),
            "max_acceleration_rad_s2": self.max_acceleration_rad_s2.tolist(),
            "encoder_noise_rad": float(self.encoder_noise_rad),
            "laser": {"origin_m": self.laser.origin_m.tolist(), "direction": self.laser.direction.tolist()},
        }


def load_yaml(path: str | Path, what: str = "file") -> dict:
    p = Path(path)
    try:
        text = p.read_text()
    except FileNotFoundError:
        raise ModelError(f"{what} {p}: no such file") from None
    except (IsADirectoryError, PermissionError, UnicodeDecodeError) as exc:
        raise ModelError(f"{what} {p}: cannot read ({exc.__class__.__name__})") from None
    try:
        raw = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        line = getattr(getattr(exc, "problem_mark", None), "line", None)
        at = f" at line {line + 1}" if line is not None else ""
        raise ModelError(f"{what} {p}: not valid YAML{at}") from None
    if not isinstance(raw, dict):
        raise ModelError(f"{what} {p}: expected a mapping at the top level")
    return raw


def load_model(path: str | Path | None = None) -> RobotModel:
    """Load a robot model YAML; default: the packaged IRB120."""
    if path is None:
        from ..resources import config_path
        path = config_path("irb120.yaml")
    return RobotModel.from_dict(load_yaml(path, "robot model"), where=f"robot model {path}")
