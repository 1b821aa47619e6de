#!/usr/bin/env bash
# Download, here (where pip reaches the package index), the wheels the GPU route needs
# and the device image lacks (trimesh and embreex, for recording the dataset), into .whl/
# (git-ignored), for Python 3.12 on x86-64 Linux. The device call carries .whl.
set -euo pipefail
cd "$(dirname "$0")/.."
grep -qxF /.whl/ .git/info/exclude 2>/dev/null || echo /.whl/ >> .git/info/exclude
ver() { python -m pip show "$1" | sed -n 's/^Version: //p'; }
python -m pip download --no-deps --only-binary=:all: --python-version 3.12 --implementation cp \
  --platform manylinux_2_28_x86_64 --platform manylinux_2_27_x86_64 \
  --platform manylinux_2_17_x86_64 --platform manylinux2014_x86_64 -d .whl \
  "trimesh==$(ver trimesh)" "embreex==$(ver embreex)"
ls -la .whl
