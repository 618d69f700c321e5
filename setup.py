"""ament_python package: ``colcon build`` on a ROS install, ``pip install`` elsewhere."""

from glob import glob

from setuptools import find_packages, setup

PACKAGE = "dual_psd_calib"

# ROS executables; setup.cfg installs them to lib/dual_psd_calib so that
# `ros2 run dual_psd_calib <name>` finds them after `colcon build`.
NODES = ("sim_robot", "psd_driver", "aimer", "recorder", "calibration_service", "bag_replay", "fake_psd_device")

setup(
    name=PACKAGE,
    version="0.1.0",
    packages=find_packages(exclude=["test", "test.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{PACKAGE}"]),
        (f"share/{PACKAGE}", ["package.xml"]),
        (f"share/{PACKAGE}/config", glob("config/*.yaml") + glob("config/*.rviz")),
        (f"share/{PACKAGE}/launch", glob("launch/*.py")),
    ],
    python_requires=">=3.10",
    install_requires=["numpy>=1.24", "scipy>=1.10", "PyYAML>=6", "rosbags>=0.11.9,<0.12", "pyserial>=3.5",
                      "ruamel.yaml>=0.17", "matplotlib>=3.6"],
    zip_safe=True,
    maintainer="dual_psd_calib maintainers",
    maintainer_email="calib@dual-psd-calib.dev",
    description="Joint zero-offset calibration with a laser pointer and a dual-PSD device.",
    license="Apache-2.0",
    entry_points={
        "console_scripts": [
            "dual-psd-calib = dual_psd_calib.cli.main:main",
            *(f"{n} = dual_psd_calib.nodes.{n}:main" for n in NODES),
        ],
    },
)
