"""/aimer/acquire over ROS: from rough poses of the sim cell to aimed, and a search that finds nothing."""

import time

import numpy as np
import pytest
from rostest import wait_aimer_hears_its_streams


def _graph(ros, cell, placement, q0, *aimer_args):
    ros.procs.start("sim_robot", "-p", f"initial_positions:={[float(v) for v in q0]}",
                    "-p", "max_acceleration_rad_s2:=60.0", "-p", "encoder_noise_rad:=2e-6",
                    "-p", "max_command_step_rad:=0.1")
    ros.procs.start("psd_driver", "-p", f"placement:={placement.label}", "-p", "rate_hz:=250.0")
    ros.procs.start("aimer", "-p", "velocity_scale:=0.5", "-p", "acceleration_scale:=1.0", "-p", "spot_samples:=5",
                    *aimer_args)


def _joints(ros):
    from rclpy.qos import qos_profile_sensor_data
    from sensor_msgs.msg import JointState
    state = {"q": None}
    ros.node.create_subscription(JointState, "/joint_states", lambda m: state.update(q=np.array(m.position)),
                                 qos_profile_sensor_data)
    return state


def _spots(ros, seconds=1.0):
    from geometry_msgs.msg import PointStamped
    got = {1: [], 2: []}
    for k in (1, 2):
        ros.node.create_subscription(PointStamped, f"/psd{k}/spot", lambda m, k=k: got[k].append(
            (m.point.x, m.point.y)), 50)
    ros.spin_until(lambda: False, seconds)
    return {k: np.array(v) for k, v in got.items()}


@pytest.mark.parametrize("k, offset_m, tilt_deg", [(1, 0.013, 1.1), (2, 0.028, 2.6)])
def test_acquire_from_rough_poses_over_ros(ros, cell, k, offset_m, tilt_deg):
    from std_srvs.srv import Trigger
    pl = cell.placements[k]
    q0 = cell.rough_pose(pl, offset_m, np.radians(tilt_deg), 0.9 * k)
    _graph(ros, cell, pl, q0)
    state = _joints(ros)
    assert ros.spin_until(lambda: state["q"] is not None, 30.0)
    wait_aimer_hears_its_streams(ros)
    res = ros.call(ros.node.create_client(Trigger, "/aimer/acquire"), Trigger.Request(), 180.0)
    assert res.success, res.message
    assert res.message.startswith("acquired: acquired in")
    sp = _spots(ros, 1.5)
    assert len(sp[1]) > 50 and np.all(np.isfinite(sp[1])) and np.all(np.isfinite(sp[2]))
    # Independent average of ~300 samples of 2 um noise: centred to the aimer's 2 um tolerance.
    assert np.max(np.abs(np.r_[sp[1].mean(axis=0), sp[2].mean(axis=0)])) < 2e-6 + 0.6e-6


def test_acquire_that_finds_nothing_returns_to_its_start_over_ros(ros, cell):
    """The device 60 mm away from where the operator left the beam: a 12 mm search sees nothing and goes back."""
    from std_srvs.srv import Trigger
    pl = cell.placements[0]
    q0 = cell.rough_pose(pl, 0.06, 0.0)
    _graph(ros, cell, pl, q0, "-p", "acquire_radius_m:=0.012")
    state = _joints(ros)
    assert ros.spin_until(lambda: state["q"] is not None, 30.0)
    wait_aimer_hears_its_streams(ros)
    t0 = time.monotonic()
    res = ros.call(ros.node.create_client(Trigger, "/aimer/acquire"), Trigger.Request(), 180.0)
    assert not res.success and res.message.startswith("[failed]"), res.message
    assert "no spot on PSD1 within 12 mm" in res.message and "back at the start pose" in res.message
    ros.spin_until(lambda: False, 1.0)
    assert np.abs(state["q"] - q0).max() < 2e-4                # where it started (reading noise 2e-6)
    assert time.monotonic() - t0 < 120
