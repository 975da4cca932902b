"""The l2v_embedding value on the Python side: 32 float32, as the extension stores it.

Text form: ``[f1,...,f32]`` (what ``l2v_embedding_in``/``_out`` read and write); binary form:
32 big-endian float4 (``l2v_embedding_recv``/``_send``, as ``real[]`` elements are sent).
Every adapter (psycopg 3, psycopg2, SQLAlchemy) converts through these functions only.
"""

import struct

import numpy as np

DIM = 32
_BINARY = struct.Struct(">%df" % DIM)


def as_embedding(value):
    """A numpy float32 array of shape (32,) from an array, list or tuple; ValueError when it
    is not 32 finite numbers (the server would refuse it too, with a less local message)."""
    a = np.asarray(value, dtype=np.float32)
    if a.ndim != 1 or a.shape[0] != DIM:
        raise ValueError("an l2v_embedding has %d components, got shape %s" % (DIM, a.shape))
    if not np.all(np.isfinite(a)):
        raise ValueError("an l2v_embedding has finite components only (no NaN or infinity)")
    return a


def to_text(value):
    # str() of a numpy float32 is its shortest round-trip form, so the server reads the same bits
    return "[" + ",".join(str(x) for x in as_embedding(value)) + "]"


def from_text(text):
    if text is None:
        return None
    if isinstance(text, (bytes, bytearray, memoryview)):
        text = bytes(text).decode()
    t = text.strip()
    if not (t.startswith("[") and t.endswith("]")):
        raise ValueError('not an l2v_embedding text "%s": expected "[f1,...,f%d]"' % (t[:40], DIM))
    return as_embedding([float(x) for x in t[1:-1].split(",")])


def to_binary(value):
    return _BINARY.pack(*as_embedding(value).tolist())


def from_binary(data):
    if data is None:
        return None
    data = bytes(data)
    if len(data) != _BINARY.size:
        raise ValueError("an l2v_embedding is %d bytes in binary, got %d" % (_BINARY.size, len(data)))
    return np.frombuffer(data, dtype=">f4").astype(np.float32)
