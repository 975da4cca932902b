"""laser2vec: Python side of the laser2vec PostgreSQL extension.

- ``laser2vec.psycopg.register_embedding(conn)``: psycopg 3 adapters (text and binary)
- ``laser2vec.psycopg2.register_embedding(conn)``: psycopg2 adapters
- ``laser2vec.sqlalchemy.L2VEmbedding``: SQLAlchemy column type (reflection registered)
- ``encode_ranges(conn, ranges, angle_min, angle_increment, range_max)``: l2v_encode
"""

from .embedding import DIM, as_embedding, from_binary, from_text, to_binary, to_text
from .encode import encode_many, encode_ranges

__version__ = "0.6.0"
__all__ = ["DIM", "as_embedding", "from_binary", "from_text", "to_binary", "to_text", "encode_many", "encode_ranges"]
