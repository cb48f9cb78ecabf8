"""Packaging: package.xml declares what the code imports (and nothing it does not), setup.py
installs to share/ what CMake installs, and the default policy is found from any working
directory."""

import ast
import re
import sys
from pathlib import Path

import pytest

from helpers import ROOT, needs_ros

#: Top-level modules the code imports -> the package.xml dependency that provides them.
DEPENDENCY_OF = {
    "rclpy": "rclpy", "rcl_interfaces": "rcl_interfaces", "std_msgs": "std_msgs",
    "geometry_msgs": "geometry_msgs", "sensor_msgs": "sensor_msgs",
    "visualization_msgs": "visualization_msgs", "action_msgs": "action_msgs",
    "builtin_interfaces": "builtin_interfaces", "std_srvs": "std_srvs", "launch": "launch",
    "launch_ros": "launch_ros", "ament_index_python": "ament_index_python",
    "numpy": "python3-numpy", "scipy": "python3-scipy", "numba": "python3-numba",
    "matplotlib": "python3-matplotlib", "zstandard": "python3-zstandard",
    "rosbags": "python3-rosbags-pip", "mcap": "python3-mcap-pip",
    "foxglove": "python3-foxglove-sdk-pip",
}
PACKAGES = ("arm_sim", "nops_planner", "xcsf_policy", "ceps_tuner", "reach_ros", "reach_cli",
            "launch")


def _imported_modules() -> set:
    found = set()
    for pkg in PACKAGES:
        for f in (ROOT / pkg).rglob("*.py"):
            for node in ast.walk(ast.parse(f.read_text(encoding="utf-8"))):
                if isinstance(node, ast.Import):
                    found |= {a.name.split(".")[0] for a in node.names}
                elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
                    found.add(node.module.split(".")[0])
    return found


def _declared(kinds=("depend", "exec_depend")) -> set:
    text = (ROOT / "package.xml").read_text()
    return {m.group(2) for m in re.finditer(r"<(\w+)>([^<]+)</\1>", text) if m.group(1) in kinds}


def test_package_xml_declares_every_dependency_the_code_imports_and_none_it_does_not():
    used = {DEPENDENCY_OF[m] for m in _imported_modules() if m in DEPENDENCY_OF}
    declared = _declared()
    assert used - declared == set(), "imported but not declared"
    run_only = _declared(("exec_depend",))
    unused = {d for d in run_only if d in DEPENDENCY_OF.values()} - used
    assert unused == set(), "declared, not imported"
    assert "std_srvs" not in declared
    # <depend>: what the interfaces (msg/, srv/, action/) are generated against
    cmake = (ROOT / "CMakeLists.txt").read_text()
    interfaces = re.search(r"DEPENDENCIES ([^)]*)\)", cmake).group(1).split()
    assert _declared(("depend",)) == set(interfaces)
    text = (ROOT / "package.xml").read_text()
    assert ('<maintainer email="maintainers@adaptive-reach.org">adaptive_reach maintainers'
            '</maintainer>') in text
    assert {"python3-pytest", "python3-hypothesis"} <= _declared(("test_depend",))


def _setup_kwargs() -> dict:
    import setuptools
    captured = {}
    code = compile((ROOT / "setup.py").read_text(), str(ROOT / "setup.py"), "exec")
    real, cwd = setuptools.setup, Path.cwd()
    setuptools.setup = lambda **kw: captured.update(kw)
    try:
        import os
        os.chdir(ROOT)                               # its globs are relative to the checkout
        exec(code, {"__name__": "setup_py", "__file__": str(ROOT / "setup.py")})
    finally:
        setuptools.setup = real
        os.chdir(cwd)
    return captured


def test_setup_py_installs_to_share_what_cmake_installs():
    cmake = (ROOT / "CMakeLists.txt").read_text()
    cmake_dirs = set()
    pattern = r"install\(DIRECTORY ([^)]*?) DESTINATION share/\$\{PROJECT_NAME\}"
    for m in re.finditer(pattern, cmake):
        cmake_dirs |= set(m.group(1).split())
    assert {"launch", "config", "policies"} <= cmake_dirs
    data = {dest: files for dest, files in _setup_kwargs()["data_files"]}
    for d in cmake_dirs | {"msg", "srv", "action"}:
        assert f"share/adaptive_reach/{d}" in data, d
        assert data[f"share/adaptive_reach/{d}"], d
    assert sorted(Path(f).name for f in data["share/adaptive_reach/policies"]) == \
        sorted(p.name for p in (ROOT / "policies").glob("*.npz"))
    assert "policies/pi_workspace.npz" in data["share/adaptive_reach/policies"]
    # CMake's rosidl_generate_interfaces lists every interface file setup.py installs
    for dest in ("msg", "srv", "action"):
        for f in data[f"share/adaptive_reach/{dest}"]:
            assert f'"{f}"' in cmake, f


def test_setup_py_and_cmake_install_the_same_python_packages():
    """pip (setup.py) and colcon (ament_python_install_package) install the same packages, and
    every top-level folder with an __init__.py is one of them (a new package is not forgotten)."""
    cmake = (ROOT / "CMakeLists.txt").read_text()
    in_cmake = re.findall(r"ament_python_install_package\((\w+)\)", cmake)
    in_setup = _setup_kwargs()["packages"]
    assert sorted(in_cmake) == sorted(in_setup)
    on_disk = sorted(d.name for d in ROOT.iterdir()
                     if (d / "__init__.py").is_file() and d.name not in ("test", "build"))
    assert on_disk == sorted(in_setup)
    assert "reach_ros" in in_setup


def test_the_default_policy_is_found_from_another_working_directory(tmp_path, monkeypatch):
    """xcsf_policy.default_policy_file (the policy node's policy_file default, bringup's and
    demo's): from the working directory or ADAPTIVE_REACH_ROOT when it is there, else the
    package's share folder (found through ament_index_python), else the checkout."""
    import xcsf_policy
    from xcsf_policy import DEFAULT_POLICY
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)
    monkeypatch.delenv("ADAPTIVE_REACH_ROOT", raising=False)
    prefix = tmp_path / "prefix"
    index = prefix / "share" / "ament_index" / "resource_index" / "packages"
    index.mkdir(parents=True)
    (index / "adaptive_reach").write_text("")
    shipped = prefix / "share" / "adaptive_reach" / DEFAULT_POLICY
    shipped.parent.mkdir(parents=True)
    shipped.write_bytes((ROOT / DEFAULT_POLICY).read_bytes())
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(prefix))
    pytest.importorskip("ament_index_python")
    assert xcsf_policy.default_policy_file() == str(shipped)
    # no share folder has it: the checkout's copy
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "empty"))
    monkeypatch.setattr(sys, "prefix", str(tmp_path / "empty"))
    assert xcsf_policy.default_policy_file() == str(ROOT / DEFAULT_POLICY)
    # the working directory's (or ADAPTIVE_REACH_ROOT's) copy comes first
    (elsewhere / "policies").mkdir()
    (elsewhere / DEFAULT_POLICY).write_bytes(shipped.read_bytes())
    assert xcsf_policy.default_policy_file() == str(elsewhere / DEFAULT_POLICY)
    monkeypatch.setenv("ADAPTIVE_REACH_ROOT", str(tmp_path / "nothing"))
    monkeypatch.setattr(xcsf_policy, "__file__", str(tmp_path / "site" / "xcsf_policy" / "x.py"))
    # nowhere: the first place looked at, so the error names it
    assert xcsf_policy.default_policy_file() == str(tmp_path / "nothing" / DEFAULT_POLICY)


@needs_ros
def test_the_policy_node_started_from_another_folder_loads_its_default_policy(
        tmp_path, monkeypatch, ros_context):
    from xcsf_policy import DEFAULT_POLICY
    from xcsf_policy.node import XCSFPolicyNode
    monkeypatch.chdir(tmp_path)
    monkeypatch.delenv("ADAPTIVE_REACH_ROOT", raising=False)
    node = XCSFPolicyNode()
    try:
        path = Path(node.get_parameter("policy_file").value)
        assert path.is_file() and path.name == Path(DEFAULT_POLICY).name
        assert path.read_bytes() == (ROOT / DEFAULT_POLICY).read_bytes()
    finally:
        node.destroy_node()
