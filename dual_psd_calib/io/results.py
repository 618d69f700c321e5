"""Result documents: the identify JSON of the contract and the result YAML."""

from __future__ import annotations

import json
import math
import os
import tempfile
from datetime import datetime, timezone
from pathlib import Path

import numpy as np
import yaml

from .. import __version__
from ..core.identification import IdentificationResult
from ..errors import InputError


def _num(v: float) -> float | None:
    v = float(v)
    return v if math.isfinite(v) else None      # JSON has no NaN/inf: null means "not determined"


def result_dict(res: IdentificationResult, data=None) -> dict:
    """The ``identify --json`` object of the contract (plus a few extra keys).

    With ``data`` (the joint sets identified from), the outliers are named by placement and stamp.
    """
    names = res.joint_names
    offsets = {names[i]: float(res.offsets_rad[i]) for i in range(1, 6)}
    std = {}
    for i in range(1, 6):
        p = f"delta_{i + 1}"
        std[names[i]] = _num(np.degrees(res.std_of(p))) if p in res.parameters else 0.0
    mount = None
    if res.mount_estimated:
        mount = {"direction": [float(v) for v in res.mount.direction],
                 "origin_m": [float(v) for v in res.mount.origin_m]}
    return {
        "converged": bool(res.converged),
        "iterations": int(res.iterations),
        "n_joint_sets": int(res.n_joint_sets),
        "n_placements": int(res.n_placements),
        "parameters": list(res.parameters),
        "offsets_rad": offsets,
        "offsets_deg": {k: float(np.degrees(v)) for k, v in offsets.items()},
        "std_deg": std,
        "condition_number": _num(res.condition_number),
        "residual_rms_m": _num(res.residual_rms_m),
        "mount": mount,
        "warnings": list(res.warnings),
        "method": res.method,
        "identifiable": bool(res.identifiable),
        "rank": int(res.rank),
        "unobservable": list(res.unobservable),
        "fixed": {names[0]: 0.0},
        "variance_factor": _num(res.variance_factor),
        "observability": {k: _num(v) for k, v in res.observability.items()},
        "values": {p: float(v) for p, v in zip(res.parameters, res.values)},
        "std": {p: _num(v) for p, v in zip(res.parameters, res.std)},
        "loss": res.loss,
        "outliers": res.outlier_report(data),
        "model_scope": res.model_scope,
        "base_parameters": [{"name": p, "value": float(v), "std": _num(sd)}
                            for p, v, sd in zip(res.parameters, res.values, res.std)],
        "fixed_parameters": [dict(f) for f in res.fixed_parameters],
        "std_scaled_deg": {names[i]: (_num(np.degrees(res.std_scaled[res.parameters.index(f"delta_{i + 1}")]))
                                      if f"delta_{i + 1}" in res.parameters else 0.0) for i in range(1, 6)},
        "adequacy": None if res.adequacy is None else {
            "passed": bool(res.adequacy["passed"]), "statistic": _num(res.adequacy["statistic"]),
            "dof": int(res.adequacy["dof"]), "threshold": _num(res.adequacy["threshold"])},
    }


def model_yaml(model) -> str:
    """A robot model file in the schema of ``config/irb120.yaml`` (what ``load_model`` reads)."""
    head = ("# Calibrated robot model written by dual-psd-calib (schema of config/irb120.yaml).\n"
            "# theta_i = q_i + theta_home_i + zero_offsets_i; dh.beta_rad: Hayati rotation about the link's y axis\n"
            "# after its DH transform.\n")
    return head + yaml.safe_dump(model.to_dict(), sort_keys=False)


def dumps(doc: dict) -> str:
    return json.dumps(doc, indent=2, allow_nan=False)


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


def write_new(path: str | Path, text: str) -> Path:
    """Write a new file; never overwrite (O_EXCL), never leave a partial one."""
    p = Path(path)
    if p.exists():
        raise InputError(f"{p} exists already; not overwriting (choose another --output)")
    if not p.parent.is_dir():
        raise InputError(f"{p.parent}: no such directory for the output file")
    try:
        # mkstemp creates the temporary exclusively under a fresh name: only what it made is unlinked.
        fd, tmp_name = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent)
    except OSError as exc:
        raise InputError(f"cannot write {p}: {exc.strerror}") from None
    tmp = Path(tmp_name)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.chmod(tmp, 0o666 & ~_umask())
        os.link(tmp, p)            # atomic, and fails if p appeared meanwhile
    except FileExistsError:
        raise InputError(f"{p} exists already; not overwriting (choose another --output)") from None
    except OSError as exc:
        raise InputError(f"cannot write {p}: {exc.strerror}") from None
    finally:
        tmp.unlink(missing_ok=True)
    return p


# What of a bag's custom data a result file copies: the recorder's entries are short; a bag's
# metadata is someone else's input, so a result never grows with it.
MAX_COPIED_ENTRIES = 100
MAX_COPIED_CHARS = 4096


def _bounded(text: str) -> str:
    text = str(text)
    if len(text) <= MAX_COPIED_CHARS:
        return text
    return text[:MAX_COPIED_CHARS] + f" ... ({len(text) - MAX_COPIED_CHARS} more characters, left out)"


def result_yaml(res: IdentificationResult, *, model_name: str, source: str, model=None, data=None,
                custom_data: dict | None = None) -> str:
    """The result file: the JSON's numbers (rad and deg, std, ...), the model, and where the data came from.

    ``model`` (RobotModel): its DH table and laser mount are included; ``data`` (JointSets): joint
    sets per placement and their time span; ``custom_data``: the bag's recorder metadata (the model
    and cell texts are left out, they are in the bag).
    """
    doc = result_dict(res, data)
    provenance: dict = {"source": source}
    if data is not None:
        per = {}
        for label in data.placements:
            per[label] = per.get(label, 0) + 1
        provenance["joint_sets_per_placement"] = per
        if data.stamps_ns:
            provenance["first_stamp_ns"] = int(min(data.stamps_ns))
            provenance["last_stamp_ns"] = int(max(data.stamps_ns))
    if custom_data:
        provenance["recording"] = {k: _bounded(v) for k, v in list(custom_data.items())[:MAX_COPIED_ENTRIES]
                                   if not k.endswith((".robot_model", ".cell", ".campaign", "parameters"))}
    head = {
        "dual_psd_calib_result": 1,
        "software_version": __version__,
        "created_utc": datetime.now(timezone.utc).isoformat(timespec="seconds"),
        "robot_model": model_name,
        "source": source,
        "sign_convention": "theta_i = q_i + theta_home_i + delta_i (q_i: controller reading); correction_i = "
                           "delta_i, a corrected reading is q_i + correction_i",
        "provenance": provenance,
    }
    if model is not None:
        head["model"] = {"name": model.name, "joint_names": list(model.joint_names),
                         "dh": {"a_m": model.a_m.tolist(), "alpha_rad": model.alpha_rad.tolist(),
                                "d_m": model.d_m.tolist(), "theta_home_rad": model.theta_home_rad.tolist(),
                                "beta_rad": model.beta_rad.tolist()},
                         "zero_offsets_rad": model.zero_offsets_rad.tolist(),
                         "laser_mount_nominal": {"direction": model.laser.direction.tolist(),
                                                 "origin_m": model.laser.origin_m.tolist()}}
    return yaml.safe_dump({**head, **doc}, sort_keys=False)
