#!/usr/bin/env bash
# Installs what the README's two commands need on a fresh machine: the Rust components and the
# embedded target the controller is built for, the example CT, and the Python protocol peers
# the driver tests talk to (scripts/setup-peers.sh). Idempotent.
set -euo pipefail
cd "$(dirname "$0")/.."
rustup component add rustfmt clippy >/dev/null
rustup target add thumbv7em-none-eabihf >/dev/null
./scripts/fetch-ct.sh >/dev/null
./scripts/setup-peers.sh
echo "setup: rustfmt, clippy, thumbv7em-none-eabihf, the example CT and the protocol peers are installed"
