"""The simulated drive and encoders (core, no ROS)."""

import numpy as np
import pytest

from dual_psd_calib.errors import InputError
from dual_psd_calib.sim.robot_sim import EncoderModel, JointFollower, bang_bang_time

DT = 1.0 / 250.0


def run_until_still(f: JointFollower, dt: float = DT, max_s: float = 20.0, check=None) -> float:
    """Step until the follower stops; check(prev_q, prev_qd, f) after every step. Returns the time taken."""
    t = 0.0
    while f.moving:
        prev_q, prev_qd = f.q.copy(), f.qd.copy()
        f.step(dt)
        t += dt
        if check is not None:
            check(prev_q, prev_qd, f)
        assert t < max_s, "follower never came to rest"
    return t


@pytest.fixture
def follower(model):
    return JointFollower.from_model(model, q0=np.zeros(6), max_acceleration_rad_s2=30.0)


def test_reaches_target_exactly_within_limits(follower, model):
    target = np.array([1.0, -0.5, 0.3, 2.0, 0.01, -3.0])
    vmax, amax = model.max_velocity_rad_s, 30.0
    start = follower.q.copy()
    peak = {"v": 0.0}

    def check(prev_q, prev_qd, f):
        assert (np.abs(f.qd) <= vmax * (1 + 1e-12)).all()
        assert (np.abs(f.qd - prev_qd) <= amax * DT * (1 + 1e-9)).all()
        # never beyond the target (on the far side of it from the start)
        assert ((f.q - target) * np.sign(target - start) <= 1e-12).all()
        peak["v"] = max(peak["v"], float(np.abs(f.qd[5]) / vmax[5]))

    assert not follower.set_target(target)
    assert follower.moving
    run_until_still(follower, check=check)
    assert np.abs(follower.q - target).max() <= 1e-9
    assert (follower.qd == 0).all()
    assert not follower.moving
    assert peak["v"] == pytest.approx(1.0)         # joint 6 moves 3 rad: it cruises at vmax
    for _ in range(10):
        follower.step(DT)
    assert np.abs(follower.q - target).max() <= 1e-9
    assert follower.settled_for_s == pytest.approx(10 * DT)


@pytest.mark.parametrize("joint,distance", [(0, 0.05), (1, 0.4), (3, 1.5), (5, -4.0)])
def test_time_near_bang_bang(model, joint, distance):
    f = JointFollower.from_model(model, q0=np.zeros(6), max_acceleration_rad_s2=30.0)
    target = np.zeros(6)
    target[joint] = distance
    f.set_target(target)
    t = run_until_still(f)
    T = float(bang_bang_time(distance, model.max_velocity_rad_s[joint], 30.0))
    assert abs(t - T) <= 0.2 * T
    assert abs(f.q[joint] - distance) <= 1e-9


def test_bang_bang_time_formula():
    # triangle: 2 sqrt(D/a); trapezoid: D/v + v/a
    assert bang_bang_time(0.3, 10.0, 30.0) == pytest.approx(2 * np.sqrt(0.01))
    assert bang_bang_time(3.0, 1.0, 10.0) == pytest.approx(3.1)


def test_velocity_scale_limits_speed(model):
    f = JointFollower.from_model(model, q0=np.zeros(6), velocity_scale=0.1)
    f.set_target(np.full(6, 0.5))
    vmax = 0.1 * model.max_velocity_rad_s
    run_until_still(f, check=lambda pq, pqd, f: (np.abs(f.qd) <= vmax * (1 + 1e-12)).all() or pytest.fail("vmax"))
    assert np.abs(f.q - 0.5).max() <= 1e-9


def test_clamping_reported(follower, model):
    target = np.zeros(6)
    target[1] = 5.0                    # joint 2 is limited to +-110 deg
    target[4] = -9.0
    assert follower.set_target(target)
    assert follower.last_clamped.tolist() == [False, True, False, False, True, False]
    assert follower.n_clamped == 1
    run_until_still(follower)
    assert follower.q[1] == pytest.approx(model.upper_rad[1], abs=1e-9)
    assert follower.q[4] == pytest.approx(model.lower_rad[4], abs=1e-9)
    assert not follower.set_target(np.zeros(6))
    assert follower.n_clamped == 1


def test_bad_commands_raise(follower):
    with pytest.raises(InputError):
        follower.set_target([0.0] * 5)
    with pytest.raises(InputError):
        follower.set_target([0.0, np.nan, 0, 0, 0, 0])
    with pytest.raises(InputError):
        follower.set_trajectory([0.5, 0.5], np.zeros((2, 6)))
    with pytest.raises(InputError):
        follower.set_trajectory([0.5], np.zeros((1, 5)))
    with pytest.raises(InputError):
        follower.step(0.0)
    with pytest.raises(InputError):
        JointFollower(lower_rad=[-1.0] * 6, upper_rad=[1.0] * 6, max_velocity_rad_s=1.0, q0=[2.0] + [0.0] * 5)


def test_trajectory_interpolation(model):
    # Slow enough that the drive tracks closely; the target is linear in time between points.
    f = JointFollower.from_model(model, q0=np.zeros(6), max_acceleration_rad_s2=100.0)
    p1 = np.array([0.1, -0.1, 0.05, 0.2, -0.2, 0.3])
    p2 = np.array([0.2, 0.0, 0.15, 0.0, -0.1, 0.1])
    f.set_trajectory([1.0, 2.0], [p1, p2])
    assert f.trajectory_active and f.moving
    samples = {}
    for k in range(1, 1001):               # 4 s
        f.step(DT)
        for ts in (0.5, 1.0, 1.5):
            if abs(k * DT - ts) < DT / 2:
                samples[ts] = f.target.copy()
    assert samples[0.5] == pytest.approx(0.5 * p1, abs=1e-12)
    assert samples[1.0] == pytest.approx(p1, abs=1e-12)
    assert samples[1.5] == pytest.approx(0.5 * (p1 + p2), abs=1e-12)
    assert not f.trajectory_active and not f.moving
    assert np.abs(f.q - p2).max() <= 1e-9


def test_trajectory_tracks_and_holds_last(model):
    f = JointFollower.from_model(model, q0=np.zeros(6))
    pts = np.array([[0.0] * 6, [0.3] * 6, [0.3, 0.1, 0.1, 0.1, 0.1, 0.1]])
    f.set_trajectory([0.0, 1.0, 2.0], pts)
    lag = 0.0
    for _ in range(int(2.0 / DT)):
        f.step(DT)
        lag = max(lag, float(np.abs(f.q - f.target).max()))
    assert lag < 0.01                      # 0.3 rad/s ramps, 30 rad/s^2: small lag
    run_until_still(f)
    assert np.abs(f.q - pts[-1]).max() <= 1e-9


def test_trajectory_clamped_and_new_target_cancels(model, follower):
    assert follower.set_trajectory([0.5], [[0, 3.0, 0, 0, 0, 0]])
    assert follower.final_target[1] == pytest.approx(model.upper_rad[1])
    follower.step(DT)
    follower.set_target(np.full(6, 0.01))
    assert not follower.trajectory_active
    run_until_still(follower)
    assert np.abs(follower.q - 0.01).max() <= 1e-9


def test_stop_brakes(follower):
    follower.set_target(np.full(6, 1.5))
    for _ in range(50):
        follower.step(DT)
    v = np.abs(follower.qd)
    q_stop = follower.q + v ** 2 / 60.0
    follower.stop()
    t = run_until_still(follower)
    assert t <= (v / 30.0).max() + 3 * DT
    assert follower.q == pytest.approx(q_stop, abs=1e-9)
    assert (follower.q < 1.5).all()


# ------------------------------------------------------------------ encoders

def test_encoder_white_noise_std():
    enc = EncoderModel(noise_rad=1e-5, bias_rad=0.0, seed=3)
    q = np.linspace(-1, 1, 6)
    r = np.array([enc.read(q) for _ in range(20000)]) - q
    assert np.abs(r.mean(axis=0)).max() < 1e-6
    assert r.std(axis=0) == pytest.approx(np.full(6, 1e-5), rel=0.05)


def test_encoder_bias_constant_while_still_redrawn_after_move():
    enc = EncoderModel(noise_rad=0.0, bias_rad=1e-4, seed=5)
    q = np.zeros(6)
    first = enc.read(q)
    assert np.abs(first).max() > 0
    for _ in range(100):
        assert (enc.read(q) == first).all()
    enc.read(q, moving=True)
    enc.read(q, moving=True)
    second = enc.read(q, moving=False)
    assert not np.allclose(second, first)
    assert (enc.read(q) == second).all()
    assert enc.n_bias_draws == 2
    # statistics of the bias over many rests
    biases = []
    for _ in range(3000):
        enc.read(q, moving=True)
        biases.append(enc.read(q))
    assert np.std(biases) == pytest.approx(1e-4, rel=0.05)


def test_encoder_quantisation():
    res = 1e-4
    enc = EncoderModel(noise_rad=3e-4, bias_rad=0.0, resolution_rad=res, seed=1)
    r = np.array([enc.read(np.full(6, 0.123456)) for _ in range(200)])
    k = r / res
    assert np.abs(k - np.round(k)).max() < 1e-6
    assert len(np.unique(r)) > 3
    exact = EncoderModel(resolution_rad=res)
    assert exact.read(np.full(6, 0.12344)) == pytest.approx(np.full(6, 0.1234))


def test_encoder_seeded_and_validated():
    a = EncoderModel(noise_rad=1e-5, bias_rad=1e-5, seed=11)
    b = EncoderModel(noise_rad=1e-5, bias_rad=1e-5, seed=11)
    assert (a.read(np.zeros(6)) == b.read(np.zeros(6))).all()
    with pytest.raises(InputError):
        EncoderModel(noise_rad=-1.0)
    with pytest.raises(InputError):
        a.read(np.zeros(5))


def test_follower_and_encoder_together(model):
    """The bias is redrawn exactly once per rest: on the follower's moving -> still edge."""
    f = JointFollower.from_model(model, q0=np.zeros(6))
    enc = EncoderModel(bias_rad=1e-5, seed=2)
    for target in (0.1, 0.2):
        f.set_target(np.full(6, target))
        while f.moving:
            f.step(DT)
            enc.read(f.q, f.moving)
        for _ in range(10):
            f.step(DT)
            enc.read(f.q, f.moving)
    assert enc.n_bias_draws == 3


def test_ring_down_after_a_stop_lasts_settle_s_and_its_velocity_is_its_derivative(model):
    from dual_psd_calib.sim.robot_sim import SETTLE_LAG_S
    f = JointFollower.from_model(model, q0=np.zeros(6), max_acceleration_rad_s2=30.0, settle_s=0.2)
    target = np.array([0.3, -0.2, 0.1, 0.4, 0.05, -0.6])
    f.set_target(target)
    peak = np.zeros(6)
    run_until_still(f, check=lambda _q, _qd, g: np.maximum(peak, np.abs(g.qd), out=peak))
    assert np.array_equal(f.q, target)                 # the drive itself is exactly there
    t, pos, vel = 0.0, [], []
    while f.settling:
        p, v = f.residual()
        pos.append(p)
        vel.append(v)
        f.step(DT)
        t += DT
        assert t < 1.0
    assert t == pytest.approx(0.2, abs=2 * DT)         # rings for settle_s, then stops dead
    assert not np.any(f.residual()[0]) and not np.any(f.residual()[1])
    pos, vel = np.array(pos), np.array(vel)
    # Starts at the tracking lag of the move's peak speed, and decays.
    assert np.allclose(np.abs(pos[0]), SETTLE_LAG_S * peak, rtol=1e-9)
    assert np.abs(pos[-5:]).max() < 0.05 * np.abs(pos[0]).max()
    # The reported velocity is the derivative of the reported position (central differences).
    fd = (pos[2:] - pos[:-2]) / (2 * DT)
    assert np.abs(fd - vel[1:-1]).max() < 0.05 * np.abs(vel).max()
    # Without settle_s the arm stops dead.
    g = JointFollower.from_model(model, q0=np.zeros(6), max_acceleration_rad_s2=30.0)
    g.set_target(target)
    run_until_still(g)
    g.step(DT)
    assert not g.settling and not np.any(g.residual()[0])
    with pytest.raises(InputError):
        JointFollower.from_model(model, settle_s=-0.1)
