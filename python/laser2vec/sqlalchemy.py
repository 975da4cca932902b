"""SQLAlchemy: the ``L2VEmbedding`` column type.

Importing this module registers ``l2v_embedding`` in the PostgreSQL dialect's reflection
table, so ``Table(..., autoload_with=engine)`` and ``inspect(engine).get_columns`` give
``L2VEmbedding`` instead of ``NullType`` with "SAWarning: Did not recognize type". Values bind
and load as numpy float32 arrays (lists bind too) through the text form, with any driver.

Ordering by similarity: ``Scan.embedding.similarity_distance(q)`` is ``embedding <=> q``
(``1 - l2v_similarity(q, embedding)``, what the l2v index orders by: ``.order_by(...)
.limit(k)``); ``.similarity_to(q)`` is ``l2v_similarity(q, embedding)``;
``.l2_distance(q)`` is ``embedding <-> q``.
"""

from sqlalchemy import Float, bindparam, cast, event, func
from sqlalchemy.dialects.postgresql import ARRAY
from sqlalchemy.dialects.postgresql.base import ischema_names
from sqlalchemy.sql.elements import ClauseElement
from sqlalchemy.types import DOUBLE_PRECISION, UserDefinedType

from .embedding import as_embedding, from_text, to_text


class L2VEmbedding(UserDefinedType):
    cache_ok = True

    def get_col_spec(self, **kw):
        return "l2v_embedding"

    def bind_processor(self, dialect):
        def process(value):
            return None if value is None else to_text(value)

        return process

    def bind_expression(self, bindvalue):
        # the text form is sent as a string: the cast makes it an embedding in any context
        return cast(bindvalue, self)

    def literal_processor(self, dialect):
        def process(value):
            return "'%s'::l2v_embedding" % to_text(value)

        return process

    def result_processor(self, dialect, coltype):
        def process(value):
            # a driver with laser2vec's adapters registered already gives an array
            if value is None or not isinstance(value, (str, bytes)):
                return None if value is None else as_embedding(value)
            return from_text(value)

        return process

    class comparator_factory(UserDefinedType.Comparator):
        def similarity_distance(self, query):
            """``embedding <=> query``: 1 - similarity, ascending = most similar first."""
            return self.op("<=>", return_type=Float)(query)

        def l2_distance(self, query):
            return self.op("<->", return_type=Float)(query)

        def similarity_to(self, query):
            return func.l2v_similarity(cast_embedding(query), self.expr, type_=Float)


def _is_sql(value):
    return isinstance(value, ClauseElement) or hasattr(value, "__clause_element__")


def cast_embedding(value):
    """A bound embedding (array or list) typed as l2v_embedding, or an SQL expression as is."""
    return value if _is_sql(value) else bindparam(None, as_embedding(value), type_=L2VEmbedding())


def l2v_encode(ranges, angle_min, angle_increment, range_max, model=None):
    """``l2v_encode(ranges, angle_min, angle_increment, range_max[, model])`` as an SQL
    expression of type L2VEmbedding (ranges: a column or a list of floats, angles in radians)."""
    # Python numbers as double precision, whatever the driver sends them as (psycopg2 writes
    # numeric literals, which would pick the real overload and round the angles to float4)
    if not _is_sql(ranges):
        ranges = cast([None if r is None else float(r) for r in ranges], ARRAY(DOUBLE_PRECISION))
    scalars = [x if _is_sql(x) else cast(float(x), DOUBLE_PRECISION) for x in (angle_min, angle_increment, range_max)]
    args = [ranges] + scalars + ([model] if model is not None else [])
    return func.l2v_encode(*args, type_=L2VEmbedding())


def register_adapters(engine):
    """Registers laser2vec's driver adapters (psycopg 3 or psycopg2) on every connection the
    engine opens, so that raw SQL (``text()``, ``pandas.read_sql``) loads embeddings as numpy
    arrays too, not only columns typed L2VEmbedding."""

    @event.listens_for(engine, "connect")
    def _register(dbapi_connection, _record):
        conn = getattr(dbapi_connection, "driver_connection", dbapi_connection)
        if type(conn).__module__.startswith("psycopg2"):
            from .psycopg2 import register_embedding
        else:
            from .psycopg import register_embedding
        register_embedding(conn)
        if not getattr(conn, "autocommit", True):
            conn.commit()  # the type lookup opened a transaction; the pool expects none

    return engine


ischema_names["l2v_embedding"] = L2VEmbedding
