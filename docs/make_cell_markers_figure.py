"""Makes docs/cell_markers.png: the simulated cell's markers after identification, rendered with matplotlib.

    PYTHONPATH=. python docs/make_cell_markers_figure.py
"""

from pathlib import Path

import numpy as np

from dual_psd_calib.core.identification import identify
from dual_psd_calib.core.scene import build_scene
from dual_psd_calib.report.scene_figure import scene_figure
from dual_psd_calib.sim.simcell import load_cell, simulate_campaign

cell = load_cell()
data = simulate_campaign(cell, np.random.default_rng(5)).joint_sets
res = identify(cell.model, data)
q = data.q_rad[-1]
scene = build_scene(cell.model, q_now=q, data=data, result=res, result_data=data,
                    spots_m=np.array([[1e-3, -2e-3], [np.nan, np.nan]]), current_placement=data.placements[-1])
out = scene_figure(scene, cell.model, q, res.offsets_rad, Path(__file__).with_name("cell_markers.png"),
                   title="matplotlib 3-D rendering of the /calibration/markers geometry (not RViz): "
                         f"simulated cell, {len(data)} joint sets, {res.n_placements} placements")
print(out)
