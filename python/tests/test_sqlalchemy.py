"""SQLAlchemy: reflection without warnings, ORM insert and similarity ordering, l2v_encode,
pandas.read_sql; with psycopg 3 and psycopg2."""

import math
import warnings

import numpy as np
import pandas as pd
import psycopg
import psycopg2
import pytest
from sqlalchemy import Integer, MetaData, Table, create_engine, inspect, select, text
from sqlalchemy.orm import DeclarativeBase, Mapped, Session, mapped_column

from laser2vec import encode_ranges
from laser2vec.sqlalchemy import L2VEmbedding, l2v_encode, register_adapters

from l2v_helpers import fresh_python


@pytest.fixture(params=["psycopg", "psycopg2"])
def engine(request, dsn):
    driver = {"psycopg": psycopg, "psycopg2": psycopg2}[request.param]
    e = create_engine("postgresql+%s://" % request.param, creator=lambda: driver.connect(dsn))
    with e.begin() as c:
        c.execute(text("DROP TABLE IF EXISTS scans"))
        c.execute(text("CREATE TABLE scans (id int PRIMARY KEY, embedding l2v_embedding)"))
    yield e
    e.dispose()


def test_reflection_without_the_package_warns(dsn):
    out = fresh_python(
        """
        import os, warnings, psycopg
        from sqlalchemy import create_engine, inspect, text
        e = create_engine("postgresql+psycopg://", creator=lambda: psycopg.connect(os.environ["DSN"]))
        with e.begin() as c:
            c.execute(text("CREATE TABLE IF NOT EXISTS reflected (id int, embedding l2v_embedding)"))
        with warnings.catch_warnings(record=True) as w:
            warnings.simplefilter("always")
            cols = inspect(e).get_columns("reflected")
        print(type(cols[1]["type"]).__name__, [str(x.message) for x in w])
        """,
        dsn,
    )
    assert "NullType" in out and "Did not recognize type 'l2v_embedding'" in out, out


def test_reflection_gives_l2vembedding_without_warnings(engine):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        t = Table("scans", MetaData(), autoload_with=engine)
        cols = {c["name"]: c["type"] for c in inspect(engine).get_columns("scans")}
    assert isinstance(t.c.embedding.type, L2VEmbedding) and isinstance(cols["embedding"], L2VEmbedding)


class Base(DeclarativeBase):
    pass


class Scan(Base):
    __tablename__ = "scans"
    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    embedding: Mapped[np.ndarray] = mapped_column(L2VEmbedding)


def test_orm_insert_and_similarity_ordering(engine, vectors):
    with Session(engine) as s:
        s.add_all([Scan(id=0, embedding=vectors[0]), Scan(id=1, embedding=vectors[1].tolist()), Scan(id=2, embedding=vectors[2])])
        s.commit()
        got = s.get(Scan, 1).embedding
        assert isinstance(got, np.ndarray) and got.dtype == np.float32 and np.array_equal(got, vectors[1])
        q = vectors[2]
        ranked = s.execute(select(Scan.id, Scan.embedding.similarity_distance(q), Scan.embedding.similarity_to(q)).order_by(Scan.embedding.similarity_distance(q)).limit(3)).all()
        assert ranked[0].id == 2 and sorted(r.id for r in ranked) == [0, 1, 2]
        for r in ranked:
            assert 0 <= r[2] <= 1 and math.isclose(r[1], 1 - r[2], abs_tol=1e-6)
        assert [r[1] for r in ranked] == sorted(r[1] for r in ranked)
        nearest = s.scalars(select(Scan.id).order_by(Scan.embedding.l2_distance(q)).limit(1)).one()
        assert nearest == 2
        # = (and so DISTINCT/GROUP BY) works on the column
        assert s.scalar(select(Scan.id).where(Scan.embedding == vectors[0])) == 0


def test_l2v_encode_expression_matches_encode_ranges(engine, dsn):
    ranges = [1.5 + 0.5 * math.cos(i / 7) for i in range(360)]
    with Session(engine) as s:
        got = s.scalar(select(l2v_encode(ranges, -math.pi, math.pi / 180, 20.0)))
    with psycopg.connect(dsn) as conn:
        want = encode_ranges(conn, ranges, -math.pi, math.pi / 180, 20.0)
    assert got.dtype == np.float32 and np.array_equal(got, want)


def test_pandas_read_sql(engine, vectors):
    with Session(engine) as s:
        s.add_all([Scan(id=i, embedding=v) for i, v in enumerate(vectors)])
        s.commit()
    # raw SQL goes around the column type: the driver's text comes back...
    raw = pd.read_sql(text("SELECT id, embedding FROM scans ORDER BY id"), engine)
    assert isinstance(raw.embedding[0], str)
    # ...a typed select loads arrays, and so does raw SQL once the engine's connections
    # have the driver adapters
    typed = pd.read_sql(select(Scan.id, Scan.embedding).order_by(Scan.id), engine)
    register_adapters(engine)
    engine.dispose()  # new connections, with the adapters
    adapted = pd.read_sql(text("SELECT id, embedding FROM scans ORDER BY id"), engine)
    for df in (typed, adapted):
        assert list(df.id) == [0, 1, 2]
        assert all(isinstance(e, np.ndarray) and np.array_equal(e, v) for e, v in zip(df.embedding, vectors))
