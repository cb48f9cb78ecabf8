"""pip install of the adaptive_reach Python packages (library use without ROS, console commands).

The ROS 2 package itself (interfaces, executables under lib/adaptive_reach) is built by colcon from
package.xml/CMakeLists.txt; this file installs the same Python packages for use as a library.
"""

from glob import glob

from setuptools import setup

setup(
    name="adaptive-reach",
    version="0.1.0",
    description="Fast adaptive near-optimal reaching policies: NOPS, XCSF, CEPS for a 6-muscle arm",
    license="Apache-2.0",
    python_requires=">=3.10",
    packages=["arm_sim", "nops_planner", "xcsf_policy", "ceps_tuner", "reach_ros", "reach_cli"],
    package_data={"arm_sim": ["data/*.json"]},
    # What CMakeLists.txt installs to share/adaptive_reach too (test/test_packaging.py compares them).
    data_files=[
        ("share/adaptive_reach", ["package.xml"]),
        ("share/adaptive_reach/msg", glob("msg/*.msg")),
        ("share/adaptive_reach/srv", glob("srv/*.srv")),
        ("share/adaptive_reach/action", glob("action/*.action")),
        ("share/adaptive_reach/launch", glob("launch/*.py")),
        ("share/adaptive_reach/config", glob("config/*")),
        ("share/adaptive_reach/policies", glob("policies/*.npz")),
    ],
    # mcap >= 1.6: Writer.flush (chunks handed to the OS while recording); zstandard: read directly
    # to check chunks before decompressing them (arm_sim.bags).
    install_requires=["numpy>=1.24", "scipy>=1.10", "rosbags>=0.11", "mcap>=1.6", "zstandard>=0.21",
                      "numba>=0.59", "threadpoolctl>=3.1"],
    extras_require={"plots": ["matplotlib>=3.7"], "peer": ["xcsf==1.5.0"], "cluster": ["dask[distributed]"]},
    entry_points={"console_scripts": ["adaptive-reach = reach_cli.main:main"]},
)
