"""dual-psd-calib noise: spot and joint reading noise from a bag's still windows, against known noise.

The bags are laid out as the recorder writes them (LiveBag; raw streams at their arrival times, one
joint set per pose stamped at the end of its settle window, the settle window in the custom data),
with the arm moving between the poses: moving data must never count. Tolerances are computed from
the sample sizes the estimate reports (several standard errors), not guessed.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from statistics import NormalDist

import numpy as np
import pytest

from dual_psd_calib.cli.main import main
from dual_psd_calib.core import noise
from dual_psd_calib.core.jointsets import JointSets
from dual_psd_calib.core.refusals import TRANSIENT, code_of
from dual_psd_calib.device.fake import sample_line
from dual_psd_calib.device.protocol import parse_line
from dual_psd_calib.io.bag import typestore, write_joint_sets
from dual_psd_calib.io.live_bag import LiveBag
from dual_psd_calib.io.streams import measure_noise
from dual_psd_calib.sim.robot_sim import EncoderModel
from dual_psd_calib.sim.virtual_psd import VirtualPSD

NS = 1_000_000_000
WINDOW_S = 0.3
JS, PS = "sensor_msgs/msg/JointState", "geometry_msgs/msg/PointStamped"
Z = 5.0                    # standard errors allowed: a false alarm once in ~1.7 million checks


def _stamp(t_s: float):
    types = typestore().types
    sec, nanosec = divmod(int(round(t_s * NS)), NS)
    return types["std_msgs/msg/Header"], types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)


def _joint_state(t_s, names, q, frame=""):
    header, stamp = _stamp(t_s)
    return typestore().types["sensor_msgs/msg/JointState"](
        header=header(stamp=stamp, frame_id=frame), name=list(names), position=np.array(q, dtype=np.float64),
        velocity=np.zeros(0), effort=np.zeros(0))


def _point(t_s, frame, xy):
    types = typestore().types
    header, stamp = _stamp(t_s)
    return types["geometry_msgs/msg/PointStamped"](
        header=header(stamp=stamp, frame_id=frame),
        point=types["geometry_msgs/msg/Point"](x=float(xy[0]), y=float(xy[1]), z=0.0))


def recorded_bag(directory, poses, read_joints, read_spots, *, rng, names=tuple(f"joint_{i}" for i in range(1, 7)),
                 joint_hz=250.0, spot_hz=1000.0, move_s=0.6, still_s=0.5, window_s=WINDOW_S, label="placement_1",
                 custom=True, gap_s=0.0, storage="sqlite3", queued=None):
    """A recorder-like bag: the arm moves to each pose (``move_s``), stays ``still_s``, and a joint set (the
    mean of the readings over the last ``window_s``) is recorded. ``read_joints(q_true (n, 6), t (n,), moving)``
    -> readings; ``read_spots(q_true, t, moving)`` -> (spot1 (n, 2), spot2 (n, 2)). Messages arrive 0.2-3 ms
    after their stamp and are recorded at arrival, as the recorder does; none is sent in the last ``gap_s``
    before a joint set. ``queued=(first_s, delay_s)``: those stamped in the first ``first_s`` of each move
    arrive ``delay_s`` later (they queued behind a stalled recorder)."""
    store = typestore()
    meta = {"dual_psd_calib.recorder_parameters": json.dumps({"settle_window_s": window_s})} if custom else {}
    bag = LiveBag(directory, custom_data=meta, storage=storage)
    bag.add_topic("/calibration/joint_sets", "sensor_msgs/msg/JointState", latched=True, depth=1000)
    bag.add_topic("/joint_states", "sensor_msgs/msg/JointState")
    for k in (1, 2):
        bag.add_topic(f"/psd{k}/spot", "geometry_msgs/msg/PointStamped")
    t = 1_700_000_000.0
    q_prev = poses[0] + 0.05
    for q in poses:
        t_still, t_rec = t + move_s, t + move_s + still_s
        events = []
        tj = t + np.arange(1, round((t_rec - t) * joint_hz) + 1) / joint_hz       # the last one at t_rec
        frac = np.clip((tj - t) / (0.8 * move_s), 0, 1)[:, None]
        qt = q_prev + frac * (q - q_prev)
        readings = read_joints(qt, tj, tj < t_still)
        for ti, r in zip(tj, readings):
            events.append((ti, "/joint_states", store.serialize_cdr(_joint_state(ti, names, r), JS)))
        ts = t + np.arange(1, round((t_rec - t) * spot_hz) + 1) / spot_hz
        frac = np.clip((ts - t) / (0.8 * move_s), 0, 1)[:, None]
        s1, s2 = read_spots(q_prev + frac * (q - q_prev), ts, ts < t_still)
        for ti, a, b in zip(ts, s1, s2):
            events.append((ti, "/psd1/spot", store.serialize_cdr(_point(ti, "psd1", a), PS)))
            events.append((ti, "/psd2/spot", store.serialize_cdr(_point(ti, "psd2", b), PS)))
        arrivals = [(ti + rng.uniform(2e-4, 3e-3) + (queued[1] if queued and ti - t < queued[0] else 0.0),
                     topic, data) for ti, topic, data in events]
        for ta, topic, data in sorted(arrivals, key=lambda e: e[0]):
            if ta < t_rec - gap_s:
                bag.write(topic, int(round(ta * NS)), data)
        inside = (tj >= t_rec - window_s) & (tj <= t_rec)
        js = _joint_state(t_rec, names, readings[inside].mean(axis=0), frame=label)
        bag.write("/calibration/joint_sets", int(round(t_rec * NS)), store.serialize_cdr(js, JS))
        t, q_prev = t_rec, q
    bag.close()
    return bag.path


def white_spots(sigmas, rng, drift=None):
    """Spots at the centre plus white noise of per-axis ``sigmas`` ((x1, y1), (x2, y2)) [m], and, while moving,
    whatever a moving beam gives (here: millimetres off centre, changing fast)."""
    def read(q, t, moving):
        out = []
        for s in sigmas:
            xy = rng.normal(0.0, 1.0, (len(t), 2)) * np.asarray(s)
            xy += np.where(moving[:, None], 1e-3 * np.sin(40 * q[:, :2]), 0.0)
            if drift is not None:
                xy += drift(t)[:, None]
            out.append(xy)
        return out
    return read


def encoder_reader(noise_rad, resolution_rad=0.0, seed=3):
    enc = EncoderModel(noise_rad=noise_rad, resolution_rad=resolution_rad, seed=seed)
    return lambda q, t, moving: np.array([enc.read(qi, bool(m)) for qi, m in zip(q, moving)])


def poses_of(rng, n=9):
    return [np.array([0.1, 0.3, -0.2, 0.4, 0.6, -0.5]) + rng.uniform(-0.3, 0.3, 6) for _ in range(n)]


def sigma_tolerance(sigma, dof):
    """Z standard errors of a pooled sample sigma with ``dof`` degrees of freedom."""
    return Z * sigma / math.sqrt(2 * dof)


def flat_tolerance(sigma, axis):
    """Z standard errors of the flat-spectrum sigma: the median of ``band_bins`` bins, each a mean of 2 x segments
    chi-square-1 terms; Hann-windowed neighbours are correlated, so half the bins count as independent."""
    rel_level = 1.2533 * math.sqrt(2 / (2 * axis.segments)) / math.sqrt(axis.band_bins / 2)
    return Z * sigma * rel_level / 2


# ------------------------------------------------------------------ the core, on arrays


def test_flat_sigma_is_unbiased_for_white_noise(rng):
    est = [noise.flat_sigma([rng.normal(0, 1, 300) for _ in range(20)])[0] for _ in range(200)]
    _, segments, bins, _ = noise.flat_sigma([np.zeros(300)] * 20)
    se = 1.2533 * math.sqrt(1 / segments) / math.sqrt(bins / 2) / 2
    assert abs(np.mean(est) - 1.0) < Z * se / math.sqrt(200)
    assert np.std(est) < 1.5 * se                     # the stated error is not optimistic


def test_quantum_when_the_noise_reaches_it_and_when_it_does_not(rng):
    for q in (1e-6, np.radians(0.001), 1e-8):
        noisy = [np.round((rng.uniform(-2, 2) + rng.normal(0, 2 * q, 75)) / q) * q for _ in range(20)]
        got, how = noise.quantum(noisy)
        assert got == pytest.approx(q, rel=1e-9), how
        assert "within the windows" in how
    steady = [np.full(75, np.round(rng.uniform(-2, 2) / 1e-6) * 1e-6) for _ in range(20)]
    got, how = noise.quantum(steady)
    assert got == pytest.approx(1e-6, rel=1e-9) and "between the windows" in how


def test_quantum_cannot_be_told_of_continuous_or_too_few_readings(rng):
    got, how = noise.quantum([rng.uniform(-2, 2) + rng.normal(0, 1e-5, 75) for _ in range(20)])
    assert got is None and "continuous" in how
    got, how = noise.quantum([np.full(75, rng.uniform(-2, 2)) for _ in range(20)])
    assert got is None and "continuous" in how
    got, how = noise.quantum([np.full(75, 0.3), np.full(75, 0.3 + 1e-6)])
    assert got is None and "only 2 distinct" in how


# ------------------------------------------------------------------ bags: the fake device, the sim cell


def through_the_device(read):
    """Spots as the fake device sends them and psd_driver parses them ($PSD2 lines, micrometres as text)."""
    def spots(q, t, moving):
        s1, s2 = read(q, t, moving)
        frames = [parse_line(sample_line("psd2", i, a, b)) for i, (a, b) in enumerate(zip(s1, s2))]
        return (np.array([(f.x1_m, f.y1_m) for f in frames]), np.array([(f.x2_m, f.y2_m) for f in frames]))
    return spots


def test_fake_device_spot_noise_per_psd_and_axis(tmp_path, rng):
    sigmas = ((1.5e-6, 2.5e-6), (3e-6, 1e-6))
    bag = recorded_bag(tmp_path, poses_of(rng), encoder_reader(1e-5),
                       through_the_device(white_spots(sigmas, rng)), rng=rng)
    m = measure_noise(bag)
    assert m.settle_window_s == WINDOW_S and m.window_source == "bag" and m.estimate.windows == 9
    for sp, truth in zip(m.estimate.spots, sigmas):
        assert sp.windows == 9 and sp.rate_hz == pytest.approx(1000.0, rel=1e-3)
        # The windows hold only still samples: 0.3 s at 1 kHz each (the arrival jitter moves one at the edges).
        assert abs(sp.samples - 9 * 300) <= 9 * 2
        # The still spots are centred: their window means scatter by sigma / sqrt(300); moving data would be mm.
        assert sp.aim_offset_rms_m < Z * math.hypot(*truth) / math.sqrt(300)
        for axis, s in zip((sp.x, sp.y), truth):
            assert abs(axis.sigma - s) < sigma_tolerance(s, axis.dof), (sp.name, axis)
            assert abs(axis.flat_sigma - s) < flat_tolerance(s, axis), (sp.name, axis)
    rms = math.sqrt(sum(s * s for pair in sigmas for s in pair) / 4)
    assert m.estimate.sigma_psd_sample_m == pytest.approx(rms, rel=0.1)
    # Per joint set, what the fit weights: the aim offsets, each the mean of ~300 samples about the centre.
    set_rms = math.sqrt(sum(sp.aim_offset_rms_m ** 2 / 2 for sp in m.estimate.spots) / 2)
    assert m.estimate.sigma_psd_m == pytest.approx(set_rms, rel=1e-12)
    assert m.estimate.sigma_psd_m < Z * rms / math.sqrt(300)


def test_sim_cell_known_sigmas(tmp_path, cell, rng):
    """The sim cell's encoders and virtual PSD at the aimed poses of its design: the cell's own sigmas come back,
    and so does a quantum given to the encoders."""
    pl = cell.placements[0]
    poses = list(cell.designed_poses(pl).q_rad)
    vpsd = VirtualPSD(cell, pl.label, rng=np.random.default_rng(5))
    quantum = 2e-6                                # below the encoder noise: the readings step by it
    bag = recorded_bag(tmp_path, poses, encoder_reader(cell.encoder_noise_rad, quantum),
                       lambda q, t, moving: vpsd.measure(q), rng=rng, label=pl.label)
    est = measure_noise(bag).estimate
    truth_q = math.sqrt(cell.encoder_noise_rad ** 2 + quantum ** 2 / 12)     # what a quantised reading scatters
    for j in est.joints:
        assert abs(j.sigma_rad - truth_q) < sigma_tolerance(truth_q, j.dof), j
        assert j.resolution_rad == pytest.approx(quantum, rel=1e-6), j
        assert j.rate_hz == pytest.approx(250.0, rel=1e-3)
    for sp in est.spots:
        for axis in (sp.x, sp.y):
            assert abs(axis.sigma - cell.psd_noise_m) < sigma_tolerance(cell.psd_noise_m, axis.dof)
            assert abs(axis.flat_sigma - cell.psd_noise_m) < flat_tolerance(cell.psd_noise_m, axis)
    assert est.sigma_q_sample_rad == pytest.approx(truth_q, rel=0.05)
    assert est.sigma_psd_sample_m == pytest.approx(cell.psd_noise_m, rel=0.05)
    # Per joint set: a window's mean reading, sigma / sqrt(samples per window).
    per_window = np.mean([j.samples / j.windows for j in est.joints])
    assert est.sigma_q_rad == pytest.approx(truth_q / math.sqrt(per_window), rel=0.05)


def test_the_same_recording_in_mcap_and_sqlite3_gives_the_same_noise(tmp_path):
    def bag(storage):
        rng = np.random.default_rng(31)
        return recorded_bag(tmp_path / storage, poses_of(rng, 4), encoder_reader(1e-5, seed=2),
                            white_spots(((2e-6, 1e-6),) * 2, rng), rng=rng, storage=storage)
    a, b = (measure_noise(bag(s)).to_dict() for s in ("sqlite3", "mcap"))
    a.pop("bag"), b.pop("bag")
    assert a == b and a["windows"] == 4


def test_a_quantised_reading_steadier_than_its_quantum(tmp_path, rng):
    q = np.radians(0.01)
    bag = recorded_bag(tmp_path, poses_of(rng, 14), encoder_reader(q / 50, q),
                       white_spots(((2e-6, 2e-6),) * 2, rng), rng=rng)
    for j in measure_noise(bag).estimate.joints:
        assert j.resolution_rad == pytest.approx(q, rel=1e-6), j
        # Readings are steady within a window, but only known to within the quantum; averaging steady
        # readings does not make them finer.
        assert j.sigma_used_rad == pytest.approx(q / math.sqrt(12), rel=0.2)
        assert j.sigma_set_rad == pytest.approx(q / math.sqrt(12), rel=1e-12)


def test_drift_and_a_vibration_line_do_not_inflate_the_flat_sigma(tmp_path, rng):
    sigma = 2e-6
    def drift(t):           # a slow wander of 6 um and a 4 um line at 330 Hz (in the upper band)
        return 6e-6 * np.sin(2 * np.pi * 1.3 * t) + 4e-6 * np.sin(2 * np.pi * 330.0 * t)
    bag = recorded_bag(tmp_path, poses_of(rng), encoder_reader(1e-5),
                       white_spots(((sigma, sigma),) * 2, rng, drift=drift), rng=rng)
    est = measure_noise(bag).estimate
    for sp in est.spots:
        for axis in (sp.x, sp.y):
            assert axis.sigma > 1.4 * sigma               # the raw sigma sees the drift and the line
            # The line lifts the bins of a Hann main lobe (5) above the noise: the median becomes the
            # noise's (1/2 + 5/2/bins) quantile; each bin is sigma^2 chi^2_nu / nu, nu = 2 x segments.
            z = NormalDist().inv_cdf(0.5 + 5 / (2 * axis.band_bins))
            lifted = sigma * (math.sqrt(1 + z * math.sqrt(2 / (2 * axis.segments))) - 1)
            assert abs(axis.flat_sigma - sigma - lifted) < flat_tolerance(sigma, axis), (axis, lifted)
    assert est.sigma_psd_sample_m == pytest.approx(sigma, rel=0.08)
    assert any("drift or vibration" in n for n in est.notes)


def test_samples_that_queued_keep_their_stamps_time_and_stay_out_of_the_still_windows(tmp_path):
    """A recorder that stalled takes the queued samples of the moving arm (millimetres off centre) during
    the still window: they are timed by their stamps, 3.2 s before, not by their arrival."""
    def bag(name, queued):
        rng = np.random.default_rng(41)
        return recorded_bag(tmp_path / name, poses_of(rng, 4), encoder_reader(1e-5, seed=2),
                            white_spots(((2e-6, 2e-6),) * 2, rng), rng=rng, move_s=3.0, queued=queued)
    clean, late = (measure_noise(bag(n, q)).to_dict() for n, q in (("clean", None), ("late", (0.3, 3.2))))
    clean.pop("bag"), late.pop("bag")
    assert late == clean and late["windows"] == 4


# ------------------------------------------------------------------ the command line


@pytest.fixture(scope="module")
def sim_bag(tmp_path_factory, cell):
    """Nine aimed poses of the sim cell's first placement, recorded with known noise."""
    rng = np.random.default_rng(8)
    pl = cell.placements[0]
    vpsd = VirtualPSD(cell, pl.label, rng=np.random.default_rng(9))
    return recorded_bag(tmp_path_factory.mktemp("sim"), list(cell.designed_poses(pl).q_rad),
                        encoder_reader(cell.encoder_noise_rad, seed=4), lambda q, t, moving: vpsd.measure(q), rng=rng,
                        label=pl.label)


def test_cli_noise_json_and_text(sim_bag, cell, capsys):
    assert main(["noise", str(sim_bag), "--json"]) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["settle_window_s"] == WINDOW_S and doc["settle_window_from"] == "bag" and doc["windows"] == 9
    assert set(doc["psds"]) == {"psd1", "psd2"} and set(doc["joints"]) == {f"joint_{i}" for i in range(1, 7)}
    assert doc["sigma_psd_sample_m"] == pytest.approx(cell.psd_noise_m, rel=0.05)
    assert doc["sigma_q_sample_rad"] == pytest.approx(cell.encoder_noise_rad, rel=0.05)
    per_window = np.mean([j["samples"] / j["windows"] for j in doc["joints"].values()])
    assert doc["sigma_q_rad"] == pytest.approx(cell.encoder_noise_rad / math.sqrt(per_window), rel=0.05)
    assert doc["sigma_psd_m"] == pytest.approx(
        math.sqrt(sum(p["aim_offset_rms_m"] ** 2 / 2 for p in doc["psds"].values()) / 2), rel=1e-12)
    assert doc["joints"]["joint_2"]["resolution_rad"] is None
    assert "continuous" in doc["joints"]["joint_2"]["resolution"]
    assert main(["noise", str(sim_bag)]) == 0
    out = capsys.readouterr().out
    assert f"sigma_psd_m = {doc['sigma_psd_m']:.3g} m" in out and f"sigma_q_rad = {doc['sigma_q_rad']:.3g} rad" in out
    assert "9 of 9 joint sets' settle windows" in out


def test_cli_noise_bad_bags(tmp_path, capsys, rng):
    def fails(args, *words):
        assert main(["noise", *map(str, args)]) == 2
        err = capsys.readouterr().err.strip()
        assert err.count("\n") == 0 and "Traceback" not in err and all(w in err for w in words), err

    fails([tmp_path / "nothing"], "no such file")
    js = JointSets(np.tile([0.1, 0.2, 0.3, 0.4, 0.5, 0.6], (3, 1)) + np.arange(3)[:, None] * 0.01, ("p",) * 3,
                   stamps_ns=(NS, 2 * NS, 3 * NS))
    fails([write_joint_sets(tmp_path / "sets_only", js)], "no raw streams")
    bag = recorded_bag(tmp_path / "d", poses_of(rng, 3), encoder_reader(1e-5), white_spots(((2e-6, 2e-6),) * 2, rng),
                       rng=rng, custom=False)
    fails([bag], "settle window", "--window-s")
    assert main(["noise", str(bag), "--window-s", "0.3", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["settle_window_from"] == "option"
    fails([bag, "--window-s", "-1"], "--window-s")
    # Streams, but none in the settle windows: the recording paused 0.4 s before each joint set.
    gap = recorded_bag(tmp_path / "g", poses_of(rng, 3), encoder_reader(1e-5), white_spots(((2e-6, 2e-6),) * 2, rng),
                       rng=rng, gap_s=0.4)
    fails([gap], "no raw samples in the settle windows")
    (bag / "metadata.yaml").write_text("{{{ not yaml")
    fails([bag], "metadata")


def test_identify_noise_from_bag(sim_bag, capsys):
    assert main(["noise", str(sim_bag), "--json"]) == 0
    measured = json.loads(capsys.readouterr().out)
    code = main(["identify", str(sim_bag), "--json", "--noise-from-bag"])
    doc = json.loads(capsys.readouterr().out)
    assert doc["noise_from_bag"]["sigma_psd_m"] == measured["sigma_psd_m"]
    assert doc["noise_from_bag"]["sigma_q_rad"] == measured["sigma_q_rad"]
    # The fit is the one with those values given by hand (the CLI takes degrees and micrometres).
    code2 = main(["identify", str(sim_bag), "--json", "--sigma-psd-um", repr(measured["sigma_psd_m"] * 1e6),
                  "--sigma-q-deg", repr(math.degrees(measured["sigma_q_rad"]))])
    by_hand = json.loads(capsys.readouterr().out)
    assert code == code2
    for key in ("offsets_rad", "std_deg"):
        for j, v in by_hand[key].items():
            assert doc[key][j] == pytest.approx(v, rel=1e-9, abs=1e-15)
    assert main(["identify", str(sim_bag), "--noise-from-bag"]) == code
    out = capsys.readouterr().out
    assert out.startswith("noise from the bag (9 settle windows of 0.30 s): sigma_psd_m = ")
    assert main(["identify", str(sim_bag), "--noise-from-bag", "--sigma-psd-um", "2"]) == 2
    assert "not both" in capsys.readouterr().err


def test_identify_noise_from_a_bag_without_streams(tmp_path, cell, capsys):
    from dual_psd_calib.sim.simcell import simulate_campaign
    bag = write_joint_sets(tmp_path / "b", simulate_campaign(cell, np.random.default_rng(1)).joint_sets)
    assert main(["identify", str(bag), "--noise-from-bag"]) == 2
    err = capsys.readouterr().err
    assert "no raw streams" in err and err.count("\n") == 1


def test_report_shows_the_measured_noise(sim_bag, tmp_path, cell, capsys):
    assert main(["noise", str(sim_bag), "--json"]) == 0
    measured = json.loads(capsys.readouterr().out)
    main(["report", str(sim_bag), "--output", str(tmp_path / "r"), "--noise-from-bag"])
    page = (tmp_path / "r" / "index.html").read_text()
    assert "<h2>Measured noise</h2>" in page and "over 9 settle windows of 0.3 s" in page
    assert f"per joint set: sigma_psd_m = {measured['sigma_psd_m']:.3g} m" in page
    assert f"sigma_q_rad = {measured['sigma_q_rad']:.3g} rad (a window mean" in page
    # ... and that the fit used them.
    assert f"This fit assumed sigma_psd_m = {measured['sigma_psd_m']:.3g} m" in page
    for name in ("psd1", "psd2"):
        assert f"<td>{name}</td>" in page
    # A bag of joint sets alone: the report says why there is nothing to measure.
    from dual_psd_calib.sim.simcell import simulate_campaign
    bag = write_joint_sets(tmp_path / "b", simulate_campaign(cell, np.random.default_rng(1)).joint_sets)
    main(["report", str(bag), "--output", str(tmp_path / "r2")])
    page = (tmp_path / "r2" / "index.html").read_text()
    assert "not measurable from this bag" in page and "no raw streams" in page


def test_noise_of_a_bag_the_recorder_node_wrote(ros, tmp_path):
    """The real recorder over rclpy, fed joint states (2 urad, 200 Hz) and spots (0.5 um, 500 Hz) of known noise
    by test_recorder_node's Feeder, the arm jumping between four poses: the noise of its bag comes back."""
    from feeds import Feeder, settle
    from std_srvs.srv import Trigger

    out = tmp_path / "runs"
    config = Path(__file__).resolve().parent.parent / "config" / "recorder.params.yaml"
    ros.procs.start("recorder", "--params-file", str(config), "-p", f"output_dir:={out}",
                    "-p", "spot_max_age_s:=0.6", "-p", "joint_states_max_age_s:=0.6")
    feeder = Feeder(ros.node, np.random.default_rng(21))
    client = ros.node.create_client(Trigger, "/recorder/record")
    assert client.wait_for_service(timeout_sec=20)
    recorded = 0
    for k in range(4):
        feeder.q = feeder.q + 0.05 * (k + 1)          # a jump: the recorder must see it settle
        settle(ros, 0.4)
        for _ in range(8):                           # a loaded machine can stall a node: retry, as the aimer does
            r = ros.call(client, Trigger.Request())
            if r.success or code_of(r.message) not in TRANSIENT:
                break
            settle(ros, 0.3)
        assert r.success, r.message
        recorded += 1
    codes = ros.procs.stop_all()                     # the bag closed, then read
    assert codes == {"recorder": 0}, ros.procs.log("recorder")
    (bag,) = sorted(out.glob("calib_*"))
    m = measure_noise(bag)
    est = m.estimate
    assert m.window_source == "bag" and m.joint_sets == recorded == est.windows
    for j in est.joints:
        assert j.samples > 4 * 30                    # ~60 per window at 200 Hz
        assert abs(j.sigma_rad - feeder.noise) < sigma_tolerance(feeder.noise, j.dof), j
        assert "continuous" in j.resolution_note
    for sp in est.spots:
        for axis in (sp.x, sp.y):
            assert abs(axis.sigma - 0.5e-6) < sigma_tolerance(0.5e-6, axis.dof), (sp.name, axis)
            if axis.flat_sigma is not None:
                assert abs(axis.flat_sigma - 0.5e-6) < flat_tolerance(0.5e-6, axis), (sp.name, axis)
