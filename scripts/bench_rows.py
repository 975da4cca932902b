#!/usr/bin/env python3
"""The index benchmark's rows as a binary COPY stream (scripts/bench_index.sh).

    python3 scripts/bench_rows.py N REAL NOISE | psql ... -c "COPY bench FROM STDIN (FORMAT binary)"

REAL and NOISE are text COPY dumps of the benchmark's `real_emb (rid, v real[])` and
`noise (n, e real[])`. Row i (0 ≤ i < N) is `(i, real[i mod R])` for i < R, else
`real[i mod R] + noise[(i · 2654435761) mod 4096]` added in float4: bit for bit the rows the
SQL `plus()` generator made (that generator wrote 1.9M rows in 6.5 min; this writes 10M in
about a minute), so every N of the benchmark tiles the same way.
"""
import sys

import numpy as np

DIM = 32


def read_vectors(path):
    """`key<TAB>{x,...}` lines → float32 array ordered by key (keys 0..n−1, checked)."""
    keys, rows = [], []
    with open(path) as f:
        for line in f:
            k, v = line.rstrip("\n").split("\t")
            keys.append(int(k))
            rows.append([float(x) for x in v.strip("{}").split(",")])
    a = np.asarray(rows, dtype=np.float32)
    order = np.argsort(keys)
    if a.ndim != 2 or a.shape[1] != DIM or [keys[i] for i in order] != list(range(len(keys))):
        sys.exit(f"{path}: expected rows keyed 0..n-1 with {DIM} numbers each")
    return a[order]


def main():
    if len(sys.argv) != 4:
        sys.exit(__doc__)
    n = int(sys.argv[1])
    real = read_vectors(sys.argv[2])
    noise = read_vectors(sys.argv[3])
    if len(noise) != 4096:
        sys.exit(f"{sys.argv[3]}: expected 4096 perturbations, got {len(noise)}")
    # one binary COPY tuple: 2 fields; bigint id; l2v_embedding (32 float4, network order,
    # the type's SEND/RECEIVE form)
    row = np.dtype([("fields", ">i2"), ("id_len", ">i4"), ("id", ">i8"), ("e_len", ">i4"), ("e", ">f4", (DIM,))])
    out = sys.stdout.buffer
    out.write(b"PGCOPY\n\xff\r\n\0" + (0).to_bytes(4, "big") + (0).to_bytes(4, "big"))
    chunk = 1 << 20
    for lo in range(0, n, chunk):
        i = np.arange(lo, min(n, lo + chunk), dtype=np.int64)
        e = real[i % len(real)]
        tiled = i >= len(real)
        e[tiled] += noise[(i[tiled] * 2654435761) % 4096]
        b = np.empty(len(i), dtype=row)
        b["fields"], b["id_len"], b["id"], b["e_len"], b["e"] = 2, 8, i, 4 * DIM, e
        out.write(b.tobytes())
    out.write((-1).to_bytes(2, "big", signed=True))
    out.flush()


if __name__ == "__main__":
    main()
