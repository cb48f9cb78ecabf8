# Source this file (bash/zsh) for a shell where the nodes, the interfaces and adaptive-reach work:
#   source scripts/env.sh
# It activates the repo's venv (ROS 2 Jazzy from PyPI wheels) and the colcon install/ overlay.
# Run `make setup` (or any make target) first.
_ar_root="$(cd "$(dirname "${BASH_SOURCE[0]:-$0}")/.." && pwd)"
if [ ! -x "$_ar_root/.venv/bin/python" ] || [ ! -f "$_ar_root/install/setup.sh" ]; then
  echo "adaptive_reach: not set up yet; run 'make setup' in $_ar_root" >&2
else
  . "$_ar_root/.venv/bin/activate"
  _ar_py="$(ls -d "$_ar_root"/install/lib/python3*/site-packages 2>/dev/null | head -n1)"
  export AMENT_PREFIX_PATH="$_ar_root/install:$_ar_root/.venv${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
  export CMAKE_PREFIX_PATH="$_ar_root/install:$_ar_root/.venv${CMAKE_PREFIX_PATH:+:$CMAKE_PREFIX_PATH}"
  # The sources first (colcon's symlink install holds only the files present at build time), then
  # the generated interfaces.
  export PYTHONPATH="$_ar_root:$_ar_py${PYTHONPATH:+:$PYTHONPATH}"
  export LD_LIBRARY_PATH="$_ar_root/install/lib${LD_LIBRARY_PATH:+:$LD_LIBRARY_PATH}"
  export PATH="$_ar_root/install/lib/adaptive_reach:$PATH"
  export ADAPTIVE_REACH_ROOT="$_ar_root"
  unset _ar_py
fi
unset _ar_root
