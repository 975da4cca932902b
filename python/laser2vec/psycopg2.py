"""psycopg2: numpy arrays <-> l2v_embedding (psycopg2 speaks text only).

``register_embedding(conn)`` makes numpy arrays quote as ``'[...]'::l2v_embedding`` (process-
wide: psycopg2 adapters are global) and l2v_embedding columns of that connection load as numpy
float32 arrays. Lists stay arrays (``ARRAY[...]``), which insert into an embedding column
through the extension's assignment cast.
"""

import numpy as np
from psycopg2.extensions import QuotedString, new_array_type, new_type, register_adapter, register_type

from .embedding import from_text, to_text


class _EmbeddingAdapter:
    def __init__(self, value):
        self.value = value

    def prepare(self, conn):
        self.conn = conn

    def getquoted(self):
        q = QuotedString(to_text(self.value))
        if getattr(self, "conn", None) is not None:
            q.prepare(self.conn)
        return q.getquoted() + b"::l2v_embedding"


def register_embedding(conn_or_cursor):
    cur = conn_or_cursor.cursor() if hasattr(conn_or_cursor, "cursor") else conn_or_cursor
    cur.execute("SELECT 'l2v_embedding'::regtype::oid, 'l2v_embedding[]'::regtype::oid")
    oid, array_oid = cur.fetchone()
    scope = cur.connection
    embedding = new_type((oid,), "L2V_EMBEDDING", lambda value, _cur: from_text(value))
    register_type(embedding, scope)
    register_type(new_array_type((array_oid,), "L2V_EMBEDDING[]", embedding), scope)
    register_adapter(np.ndarray, _EmbeddingAdapter)
    return oid
