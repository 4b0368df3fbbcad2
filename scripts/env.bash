# Source this to work in the built hirobot workspace: venv, ROS 2 environment, Fast DDS profile.
_hirobot_root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
[ -f "$_hirobot_root/install/setup.bash" ] || { echo "hirobot: not built yet, run scripts/setup" >&2; return 1 2>/dev/null || exit 1; }
export HIROBOT_ROOT="$_hirobot_root"   # relative checkpoint paths resolve against it
export VIRTUAL_ENV="$_hirobot_root/.venv"
export PATH="$VIRTUAL_ENV/bin:$PATH"
export AMENT_PREFIX_PATH="$VIRTUAL_ENV${AMENT_PREFIX_PATH:+:$AMENT_PREFIX_PATH}"
# colcon's setup scripts read unset variables: relax `set -u` while sourcing them, if a caller set it
case $- in *u*) _hirobot_nounset=1; set +u ;; *) _hirobot_nounset= ;; esac
# shellcheck disable=SC1091
source "$_hirobot_root/install/setup.bash"
[ -n "$_hirobot_nounset" ] && set -u
export RMW_IMPLEMENTATION="${RMW_IMPLEMENTATION:-rmw_fastrtps_cpp}"
export FASTRTPS_DEFAULT_PROFILES_FILE="${FASTRTPS_DEFAULT_PROFILES_FILE:-$_hirobot_root/src/hirobot_bringup/config/fastdds.xml}"
# one machine by default: discovery stays on this host (set SUBNET for a graph over several machines)
export ROS_AUTOMATIC_DISCOVERY_RANGE="${ROS_AUTOMATIC_DISCOVERY_RANGE:-LOCALHOST}"
export MUJOCO_GL="${MUJOCO_GL:-egl}"
unset _hirobot_root _hirobot_nounset
