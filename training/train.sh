#!/usr/bin/env bash
# Retrain the shipped bundle from scratch (about 55-60 min on 2 CPU cores; CUDA if available).
# Usage: training/train.sh [extra options for "python3 -m training train"]
set -euo pipefail
cd "$(dirname "$0")/.."
mkdir -p training/runs
nice -n 10 python3 -m training train --out models/ --vae-minutes 35 --sim-minutes 12 "$@" \
  2>&1 | tee training/runs/train.log
