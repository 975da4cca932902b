"""psycopg 3: numpy arrays <-> l2v_embedding, in text and in binary.

``register_embedding(conn)`` makes numpy arrays dump as l2v_embedding on that connection
(``%s``, ``%t`` and ``%b`` placeholders) and l2v_embedding columns load as numpy float32
arrays, from text and binary cursors alike. Lists stay PostgreSQL arrays (psycopg's rule):
they insert into an embedding column through the extension's assignment cast from
``double precision[]``; elsewhere pass ``as_embedding(list)`` or write ``%s::l2v_embedding``.
"""

import numpy as np
from psycopg.adapt import Dumper, Loader
from psycopg.pq import Format
from psycopg.types import TypeInfo

from .embedding import from_binary, from_text, to_binary, to_text


def register_embedding(context):
    """Registers the adapters on a connection or cursor (or their class-wide context)."""
    conn = getattr(context, "connection", context)
    info = TypeInfo.fetch(conn, "l2v_embedding")
    if info is None:
        raise LookupError("type l2v_embedding not found: CREATE EXTENSION laser2vec in this database first")
    info.register(context)

    class EmbeddingTextDumper(Dumper):
        format = Format.TEXT
        oid = info.oid

        def dump(self, obj):
            return to_text(obj).encode()

    class EmbeddingBinaryDumper(EmbeddingTextDumper):
        format = Format.BINARY

        def dump(self, obj):
            return to_binary(obj)

    class EmbeddingTextLoader(Loader):
        format = Format.TEXT

        def load(self, data):
            return from_text(data)

    class EmbeddingBinaryLoader(Loader):
        format = Format.BINARY

        def load(self, data):
            return from_binary(data)

    adapters = context.adapters
    adapters.register_dumper(np.ndarray, EmbeddingTextDumper)
    adapters.register_dumper(np.ndarray, EmbeddingBinaryDumper)
    adapters.register_loader(info.oid, EmbeddingTextLoader)
    adapters.register_loader(info.oid, EmbeddingBinaryLoader)
    return info
