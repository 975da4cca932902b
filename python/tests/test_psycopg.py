"""psycopg 3: numpy <-> l2v_embedding in text and binary; lists; encode_ranges."""

import math

import numpy as np
import psycopg
import pytest

from laser2vec import as_embedding, encode_ranges
from laser2vec.psycopg import register_embedding


def test_numpy_arrays_need_the_adapters(dsn, vectors):
    with psycopg.connect(dsn) as conn:
        # the failing call: psycopg 3 cannot send a numpy array, and reads the text form back
        with pytest.raises(psycopg.ProgrammingError, match="cannot adapt type 'ndarray'"):
            conn.execute("SELECT %s::l2v_embedding", (vectors[0],))
        conn.rollback()
        got = conn.execute("SELECT %s::text::l2v_embedding", ("[" + ",".join(["0.5"] * 32) + "]",)).fetchone()[0]
        assert isinstance(got, str)
        register_embedding(conn)
        got = conn.execute("SELECT %s::l2v_embedding", (vectors[0],)).fetchone()[0]
        assert got.dtype == np.float32 and got.shape == (32,)
        assert got.tobytes() == vectors[0].tobytes()


@pytest.mark.parametrize("placeholder", ["%s", "%t", "%b"])
@pytest.mark.parametrize("binary_results", [False, True])
def test_round_trip_text_and_binary(dsn, vectors, placeholder, binary_results):
    with psycopg.connect(dsn) as conn:
        register_embedding(conn)
        conn.execute("CREATE TEMP TABLE t (id int, embedding l2v_embedding)")
        with conn.cursor() as cur:
            cur.executemany("INSERT INTO t VALUES (%%s, %s)" % placeholder, [(i, v) for i, v in enumerate(vectors)])
        with conn.cursor(binary=binary_results) as cur:
            rows = cur.execute("SELECT id, embedding FROM t ORDER BY id").fetchall()
        assert [r[0] for r in rows] == [0, 1, 2]
        for (_, got), want in zip(rows, vectors):
            assert isinstance(got, np.ndarray) and got.dtype == np.float32
            # bit for bit, but -0 and 0 are one value to the server (=, and text "-0" reads as -0)
            assert np.array_equal(got, want)
        # the server's own text of what we sent equals what the text dumper writes
        text = conn.execute("SELECT embedding::text FROM t WHERE id = 0").fetchone()[0]
        assert np.array_equal(np.array([float(x) for x in text[1:-1].split(",")], np.float32), vectors[0])


def test_lists_insert_through_the_cast_and_order_by_similarity(dsn, vectors):
    with psycopg.connect(dsn) as conn:
        register_embedding(conn)
        conn.execute("CREATE TEMP TABLE t (id int, embedding l2v_embedding)")
        # a Python list is a double precision[]: the assignment cast makes it an embedding
        conn.execute("INSERT INTO t VALUES (0, %s), (1, %s), (2, %s)", [v.tolist() for v in vectors])
        ids = [r[0] for r in conn.execute("SELECT id FROM t ORDER BY embedding <=> %s LIMIT 3", (vectors[1],))]
        assert ids[0] == 1 and sorted(ids) == [0, 1, 2]
        # a list where no cast applies (an operator argument) says so; as_embedding fixes it
        with pytest.raises(psycopg.errors.UndefinedFunction):
            conn.execute("SELECT id FROM t ORDER BY embedding <=> %s LIMIT 1", (vectors[1].tolist(),))
        conn.rollback()
        conn.execute("CREATE TEMP TABLE t (id int, embedding l2v_embedding)")
        conn.execute("INSERT INTO t VALUES (0, %s)", (as_embedding(vectors[0].tolist()),))
        assert conn.execute("SELECT count(*) FROM t WHERE embedding = %s", (vectors[0],)).fetchone()[0] == 1


def test_bad_values_are_clear_errors(dsn):
    with psycopg.connect(dsn) as conn:
        register_embedding(conn)
        with pytest.raises(ValueError, match="32 components"):
            conn.execute("SELECT %s::l2v_embedding", (np.zeros(31, np.float32),))
        with pytest.raises(ValueError, match="finite"):
            conn.execute("SELECT %s::l2v_embedding", (np.full(32, np.nan, np.float32),))
        conn.rollback()
        # the server's error for a bad list stays the server's, clear and nothing written
        with pytest.raises(psycopg.errors.InvalidParameterValue, match="expected 32 values, got 31"):
            conn.execute("SELECT %s::float8[]::l2v_embedding", ([1.0] * 31,))


def test_encode_ranges_from_python_floats(dsn):
    ranges = [2.0 + math.sin(i / 9) for i in range(181)]
    ranges[5] = float("nan")
    ranges[6] = None
    with psycopg.connect(dsn) as conn:
        got = encode_ranges(conn, ranges, -math.pi / 2, math.pi / 180, 30.0)
        register_embedding(conn)
        want = conn.execute(
            "SELECT l2v_encode(%s::float8[], %s::float8, %s::float8, %s::float8)",
            ([r if r is not None and not math.isnan(r) else None for r in ranges], -math.pi / 2, math.pi / 180, 30.0),
        ).fetchone()[0]
        assert got.dtype == np.float32 and np.array_equal(got, want)
        with pytest.raises(psycopg.errors.NullValueNotAllowed):
            conn.execute("SELECT l2v_encode(%s::float8[], NULL::float8, 0.1::float8, 30::float8)", (ranges,))
