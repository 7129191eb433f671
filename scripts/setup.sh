#!/usr/bin/env bash
# Installs what the README's two commands need on a fresh machine: the Rust components and the
# embedded target the controller is built for. Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
rustup component add rustfmt clippy >/dev/null
rustup target add thumbv7em-none-eabihf >/dev/null
./scripts/fetch-ct.sh >/dev/null
echo "setup: rustfmt, clippy and thumbv7em-none-eabihf are installed"
