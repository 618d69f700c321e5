"""ament_python package: ``colcon build`` on a ROS install, ``pip install`` elsewhere."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "dual_psd_calib"

# ROS executables; each is also installed to lib/dual_psd_calib (setup.cfg)
# so that `ros2 run dual_psd_calib <name>` resolves after `colcon build`.
NODES = {
    "psd_driver": "dual_psd_calib.nodes.psd_driver:main",
    "sim_robot": "dual_psd_calib.nodes.sim_robot:main",
    "aimer": "dual_psd_calib.nodes.aimer:main",
    "recorder": "dual_psd_calib.nodes.recorder:main",
    "calibration_service": "dual_psd_calib.nodes.calibration_service:main",
    "bag_replay": "dual_psd_calib.nodes.bag_replay:main",
}

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
    ],
    python_requires=">=3.10",
    install_requires=["numpy>=1.24", "scipy>=1.10", "PyYAML>=6", "rosbags>=0.10", "pyserial>=3.5"],
    zip_safe=True,
    maintainer="dual_psd_calib maintainers",
    maintainer_email="calib@dual-psd-calib.dev",
    description="Joint zero-offset calibration with a laser pointer and a dual-PSD device.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "dual-psd-calib = dual_psd_calib.cli.main:main",
        ],
    },
)
