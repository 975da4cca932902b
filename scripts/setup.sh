#!/usr/bin/env bash
# Everything laser2vec needs on a fresh Debian 12 machine, idempotently: system packages,
# cargo-pgrx, ONNX Runtime, Python training and test deps, and a release build installed into
# the system PostgreSQL 15. Re-running skips what is already there.
# --light (what scripts/demo.sh runs): only what the extension and the CLI need, no Python
# packages (PyTorch, ~3 GB, is for training and the tests that train; CI runs the full setup).
source "$(dirname "${BASH_SOURCE[0]}")/lib.sh"
cd "$L2V_ROOT"
LIGHT=""
case "${1:-}" in
    --light) LIGHT=1 ;;
    "") ;;
    *) echo "usage: scripts/setup.sh [--light]" >&2; exit 2 ;;
esac

SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
pkgs=(postgresql-15 postgresql-server-dev-15 libclang-dev clang pkg-config libssl-dev sudo unzip
      chromium)  # chromium: tests/serve renders the viewer headless to a screenshot
missing=()
for p in "${pkgs[@]}"; do dpkg -s "$p" >/dev/null 2>&1 || missing+=("$p"); done
if [ ${#missing[@]} -gt 0 ]; then
    log "installing ${missing[*]}"
    $SUDO apt-get update -qq
    DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${missing[@]}" >/dev/null
fi
# Debian starts a cluster on 5432 when the package is installed; we use our own clusters.

if ! cargo pgrx --version 2>/dev/null | grep -q '0\.18\.1'; then
    log "installing cargo-pgrx 0.18.1 (about 6 minutes)"
    cargo install cargo-pgrx --version 0.18.1 --locked --quiet
fi
if ! grep -qs "pg15" "$HOME/.pgrx/config.toml"; then
    log "cargo pgrx init --pg15 $PG_CONFIG"
    cargo pgrx init --pg15 "$PG_CONFIG" >/dev/null
fi

# ONNX Runtime: the shared library inside the PyPI wheel (no CDN download).
ORT_DIR="$L2V_ROOT/.ort"
if [ ! -f "$ORT_DIR/$ORT_FILE" ]; then
    log "fetching ONNX Runtime $ORT_VERSION from PyPI"
    mkdir -p "$ORT_DIR/wheel"
    python3 -m pip download --quiet --no-deps "onnxruntime==$ORT_VERSION" -d "$ORT_DIR/wheel"
    unzip -q -o -j "$ORT_DIR"/wheel/onnxruntime-"$ORT_VERSION"-*.whl "onnxruntime/capi/$ORT_FILE" -d "$ORT_DIR"
fi
PKGLIB="$("$PG_CONFIG" --pkglibdir)"
if ! cmp -s "$ORT_DIR/$ORT_FILE" "$PKGLIB/laser2vec/$ORT_FILE"; then
    log "installing $ORT_FILE into $PKGLIB/laser2vec/"
    $SUDO install -D -m 0644 "$ORT_DIR/$ORT_FILE" "$PKGLIB/laser2vec/$ORT_FILE"
fi
export L2V_ONNXRUNTIME="$ORT_DIR/$ORT_FILE"

if [ -z "$LIGHT" ] && [ -z "${L2V_SKIP_PYTHON:-}" ] && ! python3 -c "import torch, onnx, onnxruntime, numpy, pytest, PIL, sqlglot" 2>/dev/null; then
    log "installing Python training dependencies (PyTorch is large)"
    python3 -m pip install --quiet -r training/requirements.txt
fi
if [ -z "$LIGHT" ] && [ -z "${L2V_SKIP_PYTHON:-}" ] && ! python3 -c "import psycopg, psycopg2, sqlalchemy, pandas" 2>/dev/null; then
    log "installing the Python package's test dependencies (python/requirements-test.txt)"
    python3 -m pip install --quiet -r python/requirements-test.txt
fi

log "building and installing the extension (release)"
install_extension
cargo build --release -p l2v-cli --quiet
log "setup done"
