"""``encode_ranges``: a scan's ranges to its embedding by the server's ``l2v_encode``, from a
psycopg 3 or psycopg2 connection, with or without laser2vec's adapters registered."""

import math

from .embedding import from_text


def _sql_query(model):
    # float8 arguments: the overload drivers' Python floats and lists resolve to
    return "SELECT l2v_encode(%s::float8[], %s::float8, %s::float8, %s::float8" + (", %s::text" if model is not None else "") + ")::text"


def encode_ranges(conn, ranges, angle_min, angle_increment, range_max, model=None):
    """The embedding (numpy float32, shape (32,)) of one scan: ``ranges`` in metres (None, NaN
    or infinity: no return), angles in radians, under the session's model or ``model``."""
    return encode_many(conn, [(ranges, angle_min, angle_increment, range_max)], model)[0]


def encode_many(conn, scans, model=None):
    """Embeddings of many scans ``(ranges, angle_min, angle_increment, range_max)``, in order,
    one round trip each on one cursor."""
    sql = _sql_query(model)
    out = []
    with conn.cursor() as cur:
        for ranges, angle_min, angle_increment, range_max in scans:
            rs = [None if r is None or not math.isfinite(float(r)) else float(r) for r in ranges]
            params = [rs, float(angle_min), float(angle_increment), float(range_max)] + ([model] if model is not None else [])
            cur.execute(sql, params)
            out.append(from_text(cur.fetchone()[0]))
    return out
