"""Helpers the tests share (a module of its own name: training/tests has a conftest too)."""

import os
import subprocess
import sys
import textwrap


def fresh_python(code, dsn):
    """Runs code in a new interpreter (adapter and reflection registrations are process-wide,
    so "before registering" must be checked where nothing registered yet); its output."""
    env = dict(os.environ, DSN=dsn, PYTHONPATH=os.path.join(os.path.dirname(__file__), ".."))
    r = subprocess.run([sys.executable, "-c", textwrap.dedent(code)], env=env, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    return r.stdout
