#!/usr/bin/env bash
# Installs the real protocol peers the driver and emulator tests talk to (issue 8) into a
# project-local virtual environment, `.venv-peers/` (gitignored): SDU Robotics' `ur-rtde`
# (RTDE receive/control interfaces), PLUS's `ndicapi` (import name `ndicapy`, the NDI Combined
# API), `pynetdicom` + `pydicom` (a DICOM storage SCU) and `pyigtl` (OpenIGTLink). Versions are
# pinned; the tests find the interpreter at `.venv-peers/bin/python` (or `$FORAMEN_PEERS_PYTHON`).
# Idempotent: a venv that already has the pinned set is left as it is.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=.venv-peers
PY="${PYTHON:-python3}"
PINS=(ur-rtde==1.6.5 ndicapi==3.7.6 pynetdicom==3.0.4 pydicom==3.0.2 pyigtl==0.3.4 crcmod==1.7 numpy==2.4.6)
STAMP="$VENV/.pins"
if [[ -x "$VENV/bin/python" && -f "$STAMP" && "$(cat "$STAMP")" == "${PINS[*]}" ]]; then
  exit 0
fi
"$PY" -m venv "$VENV"
"$VENV/bin/python" -m pip install --quiet --disable-pip-version-check "${PINS[@]}"
"$VENV/bin/python" -c "import rtde_receive, rtde_control, ndicapy, pynetdicom, pydicom, pyigtl"
echo "${PINS[*]}" > "$STAMP"
echo "setup-peers: $VENV holds ${PINS[*]}"
