"""The simulated cell: the hidden truth, the simulated arm and the virtual dual PSD.

Only the simulation nodes (sim_robot, psd_driver in mode sim, fake_psd_device) and the offline
``simulate`` read this package. The estimator (``core``) never does: it sees the cell through
topics and bags, as it sees a real one.
"""
