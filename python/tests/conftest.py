"""A database of its own with laser2vec created, on the cluster of L2V_TEST_DB_URL (a libpq
key=value string as a role that may CREATE DATABASE; scripts/test.sh sets it to its
throwaway cluster). Without it every test here is skipped, saying why."""

import os
import sys

import numpy as np
import pytest

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))


@pytest.fixture(scope="session")
def dsn():
    admin = os.environ.get("L2V_TEST_DB_URL", "").strip()
    if not admin:
        pytest.skip("L2V_TEST_DB_URL is not set (a libpq connection string to a cluster with laser2vec installed)")
    import psycopg

    name = "l2v_py_%d" % os.getpid()
    with psycopg.connect(admin, autocommit=True) as c:
        c.execute("DROP DATABASE IF EXISTS %s" % name)
        c.execute("CREATE DATABASE %s" % name)
    url = "%s dbname=%s" % (admin, name)
    with psycopg.connect(url, autocommit=True) as c:
        c.execute("CREATE EXTENSION laser2vec")
    yield url
    with psycopg.connect(admin, autocommit=True) as c:
        c.execute("DROP DATABASE IF EXISTS %s WITH (FORCE)" % name)


@pytest.fixture
def vectors():
    """Three distinct embeddings, with values whose text form is long (round trips must keep
    every bit) and a -0."""
    rng = np.random.default_rng(7)
    v = rng.standard_normal((3, 32)).astype(np.float32)
    v[0, 0] = np.float32(1e-30)
    v[1, 1] = np.float32(-0.0)
    v[2, 2] = np.float32(123456.789)
    return v
