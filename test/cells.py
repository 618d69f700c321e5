"""Sim cells and campaigns for the tests: cells other than the packaged one (an operator's placements,
other designs), and simulated campaigns shared by the test files."""

from __future__ import annotations

import numpy as np
import yaml

from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.sim.simcell import OfflineCampaign, SimCell, load_cell, simulate_campaign

_CAMPAIGNS: dict[tuple[int, int], tuple[SimCell, OfflineCampaign]] = {}


def simulated(cell: SimCell, seed: int) -> OfflineCampaign:
    """``simulate_campaign(cell, default_rng(seed))``, simulated once per cell and seed for the whole run.

    Shared by every test that asks for it, so its readings are read-only: a test that wants other
    readings makes a copy.
    """
    key = (id(cell), int(seed))
    hit = _CAMPAIGNS.get(key)
    if hit is None or hit[0] is not cell:          # the cell is kept with it: its id is not reused
        camp = simulate_campaign(cell, np.random.default_rng(seed))
        for js in (camp.joint_sets, camp.exact_joint_sets):
            js.q_rad.setflags(write=False)
        hit = _CAMPAIGNS[key] = (cell, camp)
    return hit[1]


def cell_around_pose(tmp_path, base_cell, q_near_rad, *, design=None, standoff_m: float = 0.3,
                     name: str = "cell.yaml", roll_rad: float = 0.4):
    """A one-placement cell whose device sits on the true beam of ``q_near_rad``, the operator's pose there.

    The device is placed where the arm points at ``q_near_rad`` (true kinematics), so the first aimed pose
    is that pose: e.g. joint 6 near +-180 deg, which the packaged cell never asks for.
    """
    q = np.asarray(q_near_rad, dtype=float)
    o, d = beam(base_cell.model, q, base_cell.offsets_rad, base_cell.mount)
    raw = yaml.safe_load(base_cell.path.read_text())
    raw["robot_model"] = str(base_cell.model_path)
    raw["placements"] = [{"label": "operator", "psd1_position_m": [float(v) for v in o + standoff_m * d],
                          "incident_direction": [float(v) for v in d], "roll_rad": roll_rad,
                          "standoff_m": standoff_m, "near_rad": [float(v) for v in q]}]
    if design is not None:
        raw["design"] = {"s_m": [float(v) for v in design[0]], "phi_rad": [float(v) for v in design[1]]}
    path = tmp_path / name
    path.write_text(yaml.safe_dump(raw))
    return load_cell(path)
