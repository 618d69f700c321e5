"""Acquire: from rough poses (beam within 30 mm of PSD1, 3 deg of the line) to aimed, without the device pose."""

import numpy as np
import pytest

from dual_psd_calib.core.acquire import AcquireConfig, spiral
from dual_psd_calib.core.aiming import AimConfig, Aimer
from dual_psd_calib.core.kinematics import beam
from dual_psd_calib.core.optics import spots
from dual_psd_calib.errors import AimingError


def rough_pose(cell, placement, offset_m, tilt_rad, azimuth=0.3):
    """The sim cell's rough pose, checked here against the device's true line (which the aimer never sees)."""
    q = cell.rough_pose(placement, offset_m, tilt_rad, azimuth)
    c1, d = cell.placed_device(placement).incident_line()
    o, dd = beam(cell.model, q, cell.offsets_rad, cell.mount)
    assert np.linalg.norm(np.cross(c1 - o, dd)) == pytest.approx(offset_m, abs=1e-3)   # beam to PSD1's centre
    assert np.degrees(np.arccos(np.clip(dd @ d, -1, 1))) == pytest.approx(np.degrees(tilt_rad), abs=0.05)
    return q


class Fake:
    def __init__(self, cell, placement, q, noise=0.6e-6, seed=0):
        self.cell, self.dev, self.q = cell, cell.placed_device(placement), np.array(q, dtype=float)
        self.rng = np.random.default_rng(seed)
        self.noise = noise
        self.path = [self.q.copy()]

    def move(self, q):
        self.q = np.array(q, dtype=float)
        self.path.append(self.q.copy())

    def true_spots(self):
        o, d = beam(self.cell.model, self.q, self.cell.offsets_rad, self.cell.mount)
        return spots(self.dev, o[None], d[None]).vector[0]

    def measure(self):
        return self.true_spots() + self.rng.normal(0, self.noise, 4)


def test_spiral_is_nearest_first_and_bounded():
    pts = spiral(0.03, 0.006)
    r = np.hypot(pts[:, 0], pts[:, 1])
    assert np.all(pts[0] == 0) and np.all(np.diff(r) >= -1e-12) and r.max() <= 0.03 + 1e-12
    assert len(pts) == len({tuple(np.round(p, 9)) for p in pts})
    # The grid's holes are smaller than a 10 mm sensor: every point of the disc is within pitch/sqrt2 of one.
    g = np.random.default_rng(0).uniform(-0.03, 0.03, (2000, 2))
    g = g[np.hypot(g[:, 0], g[:, 1]) <= 0.03]
    dmin = np.min(np.linalg.norm(g[:, None, :] - pts[None], axis=-1), axis=1)
    assert dmin.max() <= 0.006 / np.sqrt(2) + 1e-9


@pytest.mark.parametrize("k, offset_mm, tilt_deg", [(0, 12.0, 1.0), (1, 20.0, 2.0), (2, 27.0, 2.8), (0, 29.0, 0.5),
                                                   (1, 5.0, 2.9)])
def test_acquires_from_rough_poses(cell, k, offset_mm, tilt_deg):
    pl = cell.placements[k]
    q0 = rough_pose(cell, pl, offset_mm * 1e-3, np.radians(tilt_deg), azimuth=0.7 * k + 0.2)
    fake = Fake(cell, pl, q0)
    assert not np.isfinite(fake.true_spots()).all()                # not aimed: at least one PSD sees nothing
    aimer = Aimer(cell.model, AimConfig(), fake.move, fake.measure, q0)
    rep = aimer.acquire()
    assert rep.found and rep.phase == "aimed"
    assert np.max(np.abs(fake.true_spots())) < 2e-6 + 3 * 0.6e-6     # aimed: both spots centred
    # Never beyond the radius: the beam's point at the standoff stays within 30 mm of where it started.
    o0, d0 = beam(cell.model, q0)
    for q in fake.path:
        o, d = beam(cell.model, q)
        if np.linalg.norm(o - o0) > 0.03 + 0.3 * np.radians(3.0) + 0.002:
            pytest.fail(f"moved the laser {np.linalg.norm(o - o0) * 1e3:.1f} mm from its start")
    assert np.all(cell.model.within_limits(np.array(fake.path)))


def test_a_search_that_finds_nothing_returns_to_its_start(cell):
    """The device moved away (60 mm): the search covers its radius, sees nothing, and goes back."""
    pl = cell.placements[0]
    q0 = rough_pose(cell, pl, 0.06, 0.0)
    fake = Fake(cell, pl, q0)
    assert not np.isfinite(fake.true_spots()[:2]).any()
    aimer = Aimer(cell.model, AimConfig(), fake.move, fake.measure, q0)
    with pytest.raises(AimingError, match="no spot on PSD1 within 30 mm.*back at the start pose"):
        aimer.acquire()
    assert np.allclose(fake.q, q0) and len(fake.path) > 50


def test_acquire_config_is_checked():
    with pytest.raises(AimingError):
        AcquireConfig(radius_m=0.0)


@pytest.mark.parametrize("seed", [1, 11])
def test_acquires_from_sixty_random_rough_poses(cell, seed):
    """Across the three placements, offsets up to 29 mm and tilts up to 2.9 deg in every direction: all acquired."""
    rng = np.random.default_rng(seed)
    moves = []
    for i in range(60):
        pl = cell.placements[i % 3]
        off, tilt = np.sqrt(rng.uniform()) * 0.029, rng.uniform(0, np.radians(2.9))
        q0 = cell.rough_pose(pl, off, tilt, rng.uniform(0, 2 * np.pi))
        fake = Fake(cell, pl, q0, seed=i)
        rep = Aimer(cell.model, AimConfig(), fake.move, fake.measure, q0).acquire()
        assert rep.found and np.max(np.abs(fake.true_spots())) < 2e-6 + 3 * 0.6e-6, (i, off, tilt)
        moves.append(rep.moves)
    assert np.median(moves) < 60


def _started_late(cell, pl, q_now, q_before):
    """A fake device at q_now whose first two samples are of the arm at q_before (none if q_before is None),
    and the measure() that gives them."""
    fake = Fake(cell, pl, q_now)
    stale = [Fake(cell, pl, q_before).measure() for _ in range(2)] if q_before is not None else []
    return fake, (lambda: stale.pop(0) if stale else fake.measure())


def test_a_campaign_start_whose_spots_were_of_a_moment_ago_acquires(cell):
    """The first samples the aimer gets show the arm where it was (aimed), but it was jogged to a rough pose
    (a serial device's samples are stamped at reception; a simulated one can see the arm late): aim()
    loses the spots, aim_or_acquire() acquires from there and ends aimed; from an aimed pose it only aims."""
    from dual_psd_calib.core.aiming import SpotsLost
    pl = cell.placements[0]
    q_aimed = cell.start_pose(pl)
    q0 = rough_pose(cell, pl, 0.015, np.radians(1.5), azimuth=0.4)

    assert np.isfinite(Fake(cell, pl, q_aimed).true_spots()).all()
    assert not np.isfinite(Fake(cell, pl, q0).true_spots()).all()
    fake, measure = _started_late(cell, pl, q0, q_aimed)       # two samples of the arm before the jog
    with pytest.raises(SpotsLost):
        Aimer(cell.model, AimConfig(), fake.move, measure, q0).aim()
    fake, measure = _started_late(cell, pl, q0, q_aimed)
    aimer = Aimer(cell.model, AimConfig(), fake.move, measure, q0)
    rep = aimer.aim_or_acquire()
    assert rep is not None and rep.found and rep.phase == "aimed"
    assert np.max(np.abs(fake.true_spots())) < 2e-6 + 3 * 0.6e-6
    # An aimed start: aiming is all it takes, no search.
    fake = Fake(cell, pl, q_aimed)
    aimer = Aimer(cell.model, AimConfig(), fake.move, fake.measure, q_aimed)
    assert aimer.aim_or_acquire() is None
    assert np.max(np.abs(fake.true_spots())) < 2e-6 + 3 * 0.6e-6


def test_a_campaign_without_design_optimisation_acquires_at_a_stale_start(cell):
    """The same stale start through run_campaign (its first pose is where the arm is): without auto_acquire
    the campaign fails at its first pose, spots lost; with it, the first aim acquires (reported once) and
    the campaign records every pose, each aimed. From an aimed start auto_acquire changes nothing: the
    same moves and servo iterations as without it, and no acquire."""
    from dual_psd_calib.core.design import PoseDesign
    pl = cell.placements[0]
    q_aimed = cell.start_pose(pl)
    q0 = rough_pose(cell, pl, 0.015, np.radians(1.5), azimuth=0.4)
    design = PoseDesign(s_m=(-0.06, 0.0, 0.06), phi_rad=(-np.pi / 4, 0.0, np.pi / 4))

    def campaign(q_start, stale_of, **kw):
        fake, measure = _started_late(cell, pl, q_start, stale_of)
        aimer = Aimer(cell.model, AimConfig(), fake.move, measure, q_start)
        recorded = []

        def record(_sp):
            assert np.max(np.abs(fake.true_spots())) < 4e-6          # only ever an aimed pose
            recorded.append(fake.q.copy())

        acquired = []
        rep = aimer.run_campaign(design, record, on_acquired=acquired.append, **kw)
        return rep, recorded, acquired

    with pytest.raises(AimingError, match="the first of the campaign: spots lost"):
        campaign(q0, q_aimed)
    rep, recorded, acquired = campaign(q0, q_aimed, auto_acquire=True)
    assert rep.n_recorded == 9 and not rep.skipped and len(recorded) == 9
    assert len(acquired) == 1 and acquired[0].found and acquired[0].moves > 0
    plain, _, none = campaign(q_aimed, None)
    auto, _, none_either = campaign(q_aimed, None, auto_acquire=True)
    assert plain.n_recorded == auto.n_recorded == 9 and none == none_either == []
    assert (plain.moves, plain.iterations, plain.probes) == (auto.moves, auto.iterations, auto.probes)
