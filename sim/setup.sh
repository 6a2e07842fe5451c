#!/usr/bin/env bash
# Creates the simulated ALOHA's Python environment in one command.
#
#   sim/setup.sh            # venv in sim/.venv
#   FLOWACTOR_SIM_VENV=/path/to/venv sim/setup.sh
#
# What it installs, and why pinned: gym-aloha 0.1.5 carries the MuJoCo scene (and pulls mujoco and
# dm_control at the versions it was released with), eclipse-zenoh 1.10.2 is the Python twin of the
# zenoh 1.10 crate the bridge uses, rosbags is the independent CDR reference the encoder is tested
# against (the same version .ci/run installs for the Rust cross-check), pytest runs sim/tests.
# Rendering runs on the CPU through OSMesa: the Debian packages libosmesa6 and libgl1-mesa-dri, and
# MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa at run time (flowactor_sim sets both itself when unset).
#
# Re-running is cheap: an existing venv is reused and pip skips what is already installed.
set -euo pipefail
here="$(cd "$(dirname "$0")" && pwd)"
venv="${FLOWACTOR_SIM_VENV:-$here/.venv}"
python="${PYTHON:-python3}"

# 1. Debian packages for offscreen rendering.
debs=(libosmesa6 libgl1-mesa-dri)
missing=()
if command -v dpkg-query >/dev/null 2>&1; then
  for p in "${debs[@]}"; do
    if [ "$(dpkg-query -W -f='${Status}' "$p" 2>/dev/null)" != "install ok installed" ]; then
      missing+=("$p")
    fi
  done
else
  echo "sim/setup.sh: dpkg-query not found; cannot check for ${debs[*]} (OSMesa rendering needs them)" >&2
fi
if [ "${#missing[@]}" -gt 0 ]; then
  if command -v apt-get >/dev/null 2>&1 && [ "$(id -u)" = 0 ]; then
    echo "sim/setup.sh: installing ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${missing[@]}" >/dev/null
  else
    echo "sim/setup.sh: error: missing Debian packages: ${missing[*]} (offscreen rendering needs them);" \
      "install them as root: apt-get install ${missing[*]}" >&2
    exit 1
  fi
fi

# 2. The virtual environment.
if [ ! -x "$venv/bin/python" ]; then
  echo "sim/setup.sh: creating $venv"
  if ! "$python" -m venv "$venv"; then
    echo "sim/setup.sh: error: '$python -m venv' failed; on Debian install python3-venv, or set PYTHON" >&2
    exit 1
  fi
fi
echo "sim/setup.sh: installing gym-aloha (MuJoCo, dm_control), eclipse-zenoh, rosbags, pytest into $venv" \
  "(a few hundred MB the first time)"
"$venv/bin/python" -m pip install --quiet --disable-pip-version-check \
  gym-aloha==0.1.5 eclipse-zenoh==1.10.2 numpy rosbags==0.11.9 pytest

echo "sim/setup.sh: checking that the scene loads and renders offscreen"
# 3. A smoke check: the scene loads and renders one small frame, so a broken OSMesa shows here and
#    not in the middle of a test.
MUJOCO_GL=osmesa PYOPENGL_PLATFORM=osmesa "$venv/bin/python" - <<'PY'
import importlib.metadata, importlib.resources, mujoco
xml = importlib.resources.files("gym_aloha") / "assets" / "bimanual_viperx_transfer_cube.xml"
m = mujoco.MjModel.from_xml_path(str(xml))
d = mujoco.MjData(m)
mujoco.mj_forward(m, d)
r = mujoco.Renderer(m, 32, 32)
r.update_scene(d, camera="top")
img = r.render()
assert img.shape == (32, 32, 3), img.shape
# Closed here, not at interpreter exit, when OSMesa's bindings are already torn down.
r.close()
import zenoh  # noqa: F401  (importable is the check)
print(f"sim/setup.sh: ok (mujoco {mujoco.__version__}, eclipse-zenoh {importlib.metadata.version('eclipse-zenoh')}, "
      f"gym-aloha {importlib.metadata.version('gym-aloha')})")
PY
echo "sim/setup.sh: the sim's python is $venv/bin/python"
