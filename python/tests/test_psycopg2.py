"""psycopg2: numpy <-> l2v_embedding (text), lists, encode_ranges."""

import math

import numpy as np
import psycopg2
import pytest

from laser2vec import encode_ranges
from laser2vec.psycopg2 import register_embedding

from l2v_helpers import fresh_python


def test_numpy_arrays_need_the_adapters(dsn):
    # the failing call, in a fresh interpreter (psycopg2's adapters are process-wide)
    out = fresh_python(
        """
        import os, numpy as np, psycopg2
        conn = psycopg2.connect(os.environ["DSN"])
        try:
            conn.cursor().execute("SELECT %s::l2v_embedding", (np.zeros(32, np.float32),))
        except psycopg2.ProgrammingError as e:
            print("refused:", e)
        """,
        dsn,
    )
    assert "refused: can't adapt type 'numpy.ndarray'" in out


def test_round_trip_and_lists(dsn, vectors):
    conn = psycopg2.connect(dsn)
    try:
        register_embedding(conn)
        cur = conn.cursor()
        cur.execute("CREATE TEMP TABLE t (id int, embedding l2v_embedding)")
        cur.executemany("INSERT INTO t VALUES (%s, %s)", [(0, vectors[0]), (1, vectors[1])])
        # a list is ARRAY[...] (numeric[]): the assignment cast makes it an embedding
        cur.execute("INSERT INTO t VALUES (2, %s)", (vectors[2].tolist(),))
        cur.execute("SELECT id, embedding FROM t ORDER BY id")
        for (i, got), want in zip(cur.fetchall(), vectors):
            assert isinstance(got, np.ndarray) and got.dtype == np.float32 and np.array_equal(got, want), i
        cur.execute("SELECT array_agg(embedding ORDER BY id) FROM t")
        arr = cur.fetchone()[0]
        assert len(arr) == 3 and all(np.array_equal(a, b) for a, b in zip(arr, vectors))
        cur.execute("SELECT id FROM t ORDER BY embedding <=> %s LIMIT 1", (vectors[2],))
        assert cur.fetchone()[0] == 2
        with pytest.raises(ValueError, match="32 components"):
            cur.execute("SELECT %s", (np.zeros(3, np.float32),))
        assert np.array_equal(encode_ranges(conn, [1.0, 2.0, None, 3.0], -0.1, 0.05, 10.0), encode_ranges(conn, [1.0, 2.0, math.inf, 3.0], -0.1, 0.05, 10.0))
    finally:
        conn.close()
