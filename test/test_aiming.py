"""The visual servo and the campaign, against the simulated cell (no ROS)."""

import dataclasses

import numpy as np
import pytest

from dual_psd_calib.core.aiming import AimConfig, Aimer, CampaignCancelled, broyden_update, cap, dls_step
from dual_psd_calib.core.design import PoseDesign
from dual_psd_calib.core.identification import identify
from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.core.optics import spots
from dual_psd_calib.errors import AimingError


class FakeCell:
    """An instantly moving robot with the cell's true kinematics, and its true spots plus noise."""

    def __init__(self, cell, placement, noise_m=0.6e-6, seed=0, q0=None):
        self.cell, self.dev = cell, cell.placed_device(placement)
        self.q = np.array(cell.start_pose(placement) if q0 is None else q0, dtype=float)
        self.rng = np.random.default_rng(seed)
        self.noise = noise_m
        self.moves = 0

    def move(self, q):
        self.q = np.array(q, dtype=float)
        self.moves += 1

    def true_spots(self):
        o, d = beam(self.cell.model, self.q, self.cell.offsets_rad, self.cell.mount)
        return spots(self.dev, o[None], d[None]).vector[0]

    def measure(self):
        return self.true_spots() + self.rng.normal(0, self.noise, 4)


def make(cell, placement=None, **kw):
    fake = FakeCell(cell, placement or cell.placements[0],
                    **{k: v for k, v in kw.items() if k in ("noise_m", "seed", "q0")})
    cfg = AimConfig(**{k: v for k, v in kw.items() if k in AimConfig.__dataclass_fields__})
    return fake, Aimer(cell.model, cfg, fake.move, fake.measure, fake.q)


def test_dls_step_solves_a_linear_sensor():
    rng = np.random.default_rng(1)
    J = rng.normal(size=(4, 6))
    e = rng.normal(size=4) * 1e-3
    dq = dls_step(J, e, 1.0, 0.0)
    assert np.allclose(J @ dq, -e, atol=1e-12)
    z = rng.normal(size=6)
    dq_z = dls_step(J, e, 1.0, 0.0, z)
    assert np.allclose(J @ dq_z, -e, atol=1e-10)      # null-space motion leaves the spots alone
    assert not np.allclose(dq_z, dq)


def test_cap_and_broyden():
    assert np.max(np.abs(cap(np.array([1.0, -3.0, 0.5]), 0.3))) == pytest.approx(0.3)
    J = np.zeros((4, 6))
    dq = np.array([1e-3, 0, 0, 0, 0, 0])
    de = np.array([1e-4, 2e-4, 0, 0])
    assert np.allclose(broyden_update(J, dq, de) @ dq, de)


@pytest.mark.parametrize("k", [0, 1, 2])
def test_aims_from_millimetres_to_2um_in_few_iterations(cell, k):
    pl = cell.placements[k]
    fake, aimer = make(cell, pl)
    before = np.max(np.abs(fake.true_spots()))
    assert before > 300e-6                                  # the operator's start: ~0.3-1.3 mm off
    rep = aimer.aim()
    assert rep.iterations <= 10
    assert np.max(np.abs(fake.true_spots())) < 2e-6 + 3 * 0.6e-6
    assert np.max(np.abs(rep.spots_m)) <= 2e-6


def test_aim_refuses_when_spots_are_lost(cell):
    pl = cell.placements[0]
    fake, aimer = make(cell, pl, q0=cell.start_pose(pl) + np.radians([0, 0, 0, 0, 5, 0]))
    assert not np.isfinite(fake.true_spots()).all()
    with pytest.raises(AimingError, match="spots lost"):
        aimer.aim()
    assert fake.moves == 0 or np.max(np.abs(fake.q - cell.start_pose(pl))) < np.radians(5.1)


class EdgeCell(FakeCell):
    """FakeCell with small square sensors: a spot beyond +-half_width_m on either axis is lost (NaN)."""

    def __init__(self, cell, placement, half_width_m, **kw):
        super().__init__(cell, placement, **kw)
        self.half_width_m = half_width_m
        self.lost = 0

    def measure(self):
        e = super().measure()
        for k in (slice(0, 2), slice(2, 4)):
            if np.max(np.abs(e[k])) > self.half_width_m:
                e[k] = np.nan
        self.lost += not np.isfinite(e).all()
        return e


def test_aim_from_near_a_sensor_edge_shortens_the_steps_that_lose_a_spot(cell):
    """Spots 0.1 mm inside a sensor's edge: some probes (~0.3 mm of spot motion) cross it, and are tried
    again shorter (or the other way); the aim ends as from anywhere else. Spots lost on every try stay
    an error."""
    pl = cell.placements[0]
    edge = EdgeCell(cell, pl, 1.0, noise_m=0.6e-6)
    edge.half_width_m = float(np.max(np.abs(edge.true_spots()))) + 1e-4
    aimer = Aimer(cell.model, AimConfig(), edge.move, edge.measure, edge.q)
    rep = aimer.aim()
    assert edge.lost >= 1                                   # a probe did cross the edge
    assert np.max(np.abs(rep.spots_m)) <= 2e-6 and np.max(np.abs(edge.true_spots())) < 2e-6 + 3 * 0.6e-6
    # The 4-move deviation probe (the aimer node's, with predict_moves) the same way: a move that crosses
    # the edge is tried the other way, then at half.
    edge = EdgeCell(cell, pl, 1.0, noise_m=0.6e-6)
    edge.half_width_m = float(np.max(np.abs(edge.true_spots()))) + 1e-4
    aimer = Aimer(cell.model, AimConfig(), edge.move, edge.measure, edge.q, probe_mode="deviations")
    rep = aimer.aim()
    assert edge.lost >= 1 and aimer.probes == 1
    assert np.max(np.abs(rep.spots_m)) <= 2e-6 and np.max(np.abs(edge.true_spots())) < 2e-6 + 3 * 0.6e-6
    tight = EdgeCell(cell, pl, 1.0, noise_m=0.6e-6)
    tight.half_width_m = float(np.max(np.abs(tight.true_spots()))) + 1e-7
    with pytest.raises(AimingError, match="spots lost"):
        Aimer(cell.model, AimConfig(), tight.move, tight.measure, tight.q).aim()


def test_a_measurement_that_fails_is_not_retried_as_a_lost_spot(cell):
    """Only a NaN spot is tried again shorter: the measurement's own error (the driver's timeout) ends the
    aim at once, from the first probe move."""
    fake, aimer = make(cell, cell.placements[0])

    def silent():
        raise AimingError("no settled spots from the PSD driver within 2.0 s")
    aimer._measure = silent
    with pytest.raises(AimingError, match="no settled spots"):
        aimer.aim()
    assert fake.moves == 1


def test_aim_refuses_to_cross_a_joint_limit(cell):
    """A margin that the very first probing move would violate: refused, the robot not moved."""
    pl = cell.placements[0]
    q = cell.start_pose(pl)
    room = np.minimum(q - cell.model.lower_rad, cell.model.upper_rad - q)
    fake, aimer = make(cell, pl, limit_margin_rad=float(room.min()) + np.radians(0.005))
    with pytest.raises(AimingError, match="limit"):
        aimer.aim()
    assert fake.moves == 0 and np.array_equal(fake.q, q)


def test_aim_reports_non_convergence(cell):
    fake, aimer = make(cell, max_iterations=1, tolerance_m=1e-9)
    with pytest.raises(AimingError, match="did not converge in 1"):
        aimer.aim()


def test_campaign_records_the_design_and_calibrates(cell):
    qs, labels, iterations = [], [], []
    rng = np.random.default_rng(5)
    for k, pl in enumerate(cell.placements):
        fake, aimer = make(cell, pl, seed=k)
        original = aimer.aim

        def aim(*a, _orig=original, **kw):
            rep = _orig(*a, **kw)
            iterations.append(rep.iterations)
            return rep

        aimer.aim = aim

        def record(_sp, fake=fake, label=pl.label):
            assert np.max(np.abs(fake.true_spots())) < 4e-6
            qs.append(fake.q + rng.normal(0, cell.encoder_noise_rad, 6))
            labels.append(label)

        assert aimer.run_campaign(cell.design, record).n_recorded == 9
        assert aimer.probes == 1                   # one probe per placement; the rest is the model
    assert max(iterations) <= 10
    res = identify(cell.model, JointSets(np.array(qs), tuple(labels)))
    assert res.ok
    assert np.abs(np.degrees(res.offsets_rad - cell.offsets_rad)).max() < 0.01


def test_a_move_keeps_the_spots_on_the_sensors(cell):
    fake, aimer = make(cell)
    aimer.aim()
    worst = []
    original = aimer._spots

    def spy():
        e = original()
        worst.append(np.max(np.abs(e)))
        return e

    aimer._spots = spy
    aimer.move_along_beam(-0.12, -np.pi / 2)
    assert max(worst) < 4e-3                       # the sensors are +-5 mm
    assert np.max(np.abs(fake.true_spots())) < 4e-3


def test_design_grid_order_starts_at_first_pose():
    g = PoseDesign().grid()
    assert g[0] == (0.0, 0.0) and len(g) == 9 and len(set(g)) == 9


def test_invalid_config():
    with pytest.raises(AimingError):
        AimConfig(gain=0.0)
    with pytest.raises(AimingError):
        dataclasses.replace(AimConfig(), max_iterations=0)


def test_null_space_motion_backs_off_a_joint_limit_without_moving_the_spots(cell):
    """While coarse, the servo uses the null space to move joints away from their limits."""
    pl = cell.placements[0]
    plain_fake, plain = make(cell, pl, limit_zone_rad=np.radians(1e-3))
    plain.aim()
    fake, aimer = make(cell, pl, limit_zone_rad=np.radians(179.0), null_space_gain=1.0)
    assert np.any(aimer.limit_avoidance())
    rep = aimer.aim()
    assert rep.iterations <= 10 and np.max(np.abs(fake.true_spots())) < 4e-6     # still aimed
    mid = (cell.model.lower_rad + cell.model.upper_rad) / 2
    half = (cell.model.upper_rad - cell.model.lower_rad) / 2
    # Closer to the middle of the ranges than the aim without null-space motion.
    assert np.max(np.abs(aimer.q - mid) / half) < np.max(np.abs(plain.q - mid) / half)


def test_no_null_space_motion_far_from_limits(cell):
    fake, aimer = make(cell, limit_zone_rad=np.radians(1e-3))
    aimer.aim()
    assert not np.any(aimer.limit_avoidance())


@pytest.mark.parametrize("k", [0, 1, 2])
def test_aims_from_a_few_millimetres(cell, k):
    """From 2-4 mm off (well inside the +-5 mm sensors) to 2 um within the 10-iteration budget."""
    pl = cell.placements[k]
    q0 = cell.start_pose(pl)
    fake, _ = make(cell, pl, q0=q0)
    # Scale the operator's error up until the spots are 2-4 mm off.
    err = cell.start_pose(pl) - cell.first_aimed_pose(pl)
    for scale in np.linspace(1.0, 8.0, 57):
        fake.q = cell.first_aimed_pose(pl) + scale * err
        off = np.max(np.abs(fake.true_spots()))
        if 2e-3 <= off <= 4e-3:
            break
    assert 2e-3 <= off <= 4e-3
    fake, aimer = make(cell, pl, q0=fake.q.copy())
    rep = aimer.aim()
    assert rep.iterations <= 10
    assert np.max(np.abs(fake.true_spots())) < 2e-6 + 3 * 0.6e-6


def test_campaign_skips_unreachable_points_and_carries_on(cell):
    """s = -0.4 m runs into a joint limit: those three points are skipped, the nine others recorded."""
    pl = cell.placements[1]
    fake, aimer = make(cell, pl)
    recorded, skips = [], []

    def record(sp):
        assert np.max(np.abs(fake.true_spots())) < 4e-6       # only ever records an aimed pose
        recorded.append((sp, fake.q.copy()))

    design = PoseDesign(s_m=(-0.12, 0.0, 0.12, -0.4), phi_rad=(-np.pi / 2, 0.0, np.pi / 2))
    rep = aimer.run_campaign(design, record, on_skip=skips.append)
    assert rep.n_recorded == 9 and len(rep.skipped) == 3 and rep.total == 12 and not rep.cancelled
    assert sorted(p.s_m for p in rep.skipped) == [-0.4] * 3 and skips == rep.skipped
    assert all("limit" in p.reason or "workspace" in p.reason or "spots lost" in p.reason for p in rep.skipped)
    assert [sp for sp, _ in recorded] == rep.recorded
    assert "9 of 12 poses recorded, 3 skipped" in rep.summary()
    # The recorded poses are the design's: the beam on one line for all of them.
    o, d = beam(cell.model, np.array([q for _, q in recorded]), cell.offsets_rad, cell.mount)
    assert np.abs(np.cross(o - o[0], d[0])).max() < 1e-4


def test_campaign_fails_below_min_poses_and_when_the_first_pose_fails(cell):
    pl = cell.placements[1]
    fake, aimer = make(cell, pl)
    design = PoseDesign(s_m=(0.0, -0.4, -0.5), phi_rad=(0.0,))
    with pytest.raises(AimingError, match="1 of 3 poses recorded, 2 skipped.*at least 2"):
        aimer.run_campaign(design, lambda _sp: None, min_poses=2)

    def refuse(_sp):
        raise AimingError("the recorder refused")

    fake, aimer = make(cell, pl)
    with pytest.raises(AimingError, match="the first of the campaign: the recorder refused"):
        aimer.run_campaign(PoseDesign(), refuse)


def test_campaign_aims_again_once_when_the_recorder_finds_the_spots_off_centre(cell):
    """The arm creeps after the aim (or the recorder's window lags behind the aim's last correction): the
    recorder refuses off centre; the campaign aims again and asks once more. Other refusals, or a second
    one, skip the pose as before."""
    from dual_psd_calib.core.aiming import RecordRefused
    from dual_psd_calib.core.refusals import Refusal
    pl = cell.placements[0]
    fake, _ = make(cell, pl)
    said = []
    aimer = Aimer(cell.model, AimConfig(), fake.move, fake.measure, fake.q, log=said.append)
    asked, recorded = [], []
    points = cell.design.grid()

    def record(sp):
        asked.append(sp)
        k = points.index(sp)
        if k == 2 and asked.count(sp) == 1:       # the third pose, first ask: the arm crept by ~10 um
            fake.q = fake.q + np.array([0.0, 4e-5, -4e-5, 0.0, 0.0, 0.0])
            off = np.abs(fake.true_spots()).max()
            assert off > 5e-6, off
            raise RecordRefused(f"[off_centre] not recorded: {off * 1e6:.1f} um off", code=Refusal.OFF_CENTRE)
        if k == 4 and asked.count(sp) == 1:       # the fifth: the bag cannot be written, nothing to aim for
            raise RecordRefused("[bag] not recorded: disk full", code=Refusal.BAG)
        if k == 5:                                # the next one: off centre every time
            raise RecordRefused("[off_centre] not recorded", code=Refusal.OFF_CENTRE)
        assert np.max(np.abs(fake.true_spots())) < 4e-6       # only ever records an aimed pose
        recorded.append(sp)

    rep = aimer.run_campaign(cell.design, record, min_poses=3)
    assert asked.count(points[2]) == 2 and points[2] in rep.recorded          # aimed again, then recorded
    assert asked.count(points[4]) == 1 and asked.count(points[5]) == 2       # no second ask / only one more
    assert [p.s_m for p in rep.skipped] == [points[4][0], points[5][0]]
    assert "disk full" in rep.skipped[0].reason and "off_centre" in rep.skipped[1].reason
    assert rep.recorded == recorded and rep.n_recorded == len(points) - 2
    assert sum("aiming again" in m for m in said) == 2, said


def test_cancel_stops_between_moves_and_keeps_what_was_recorded(cell):
    fake, _ = make(cell)
    stop = {"now": False}
    aimer = Aimer(cell.model, AimConfig(), fake.move, fake.measure, fake.q, cancelled=lambda: stop["now"])
    recorded = []

    def record(sp):
        recorded.append(sp)
        if len(recorded) == 3:
            stop["now"] = True
            stop["moves"] = fake.moves

    rep = aimer.run_campaign(cell.design, record)
    assert rep.cancelled and rep.n_recorded == 3 and rep.recorded == recorded and not rep.skipped
    assert fake.moves == stop["moves"]                 # not one move after the cancel
    with pytest.raises(CampaignCancelled):
        aimer.aim()
