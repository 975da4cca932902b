"""The rule for the extension's own SQL (docs/privileges.md, "Threat model"), kept by a test:

1. Only src/spi.rs opens SPI, and it runs every query under search_path = pg_catalog, pg_temp.
2. Every SQL string in src/ (a Rust string literal starting with SELECT/WITH/INSERT/UPDATE/
   DELETE) names each function, operator and cast type schema-qualified: `pg_catalog.f(`,
   `OPERATOR(pg_catalog.=)`, `::pg_catalog.oid`, the extension's objects as `{schema}.x`.
3. Every function the extension's SQL defines in a procedural language pins search_path.

A hostile role's look-alike `quote_ident(name)` or `=(oid, regclass)` earlier in a caller's
search_path can then never be chosen (tests/regress/sql/09_security.sql tries them).
"""

import pathlib
import re

ROOT = pathlib.Path(__file__).resolve().parents[2]
SRC = ROOT / "src"

# SQL words that are followed by "(" without being function calls.
KEYWORDS = {
    "EXISTS", "IN", "ANY", "ALL", "VALUES", "OPERATOR", "COALESCE", "NULLIF", "CAST", "ROW",
    "ON", "AND", "OR", "NOT", "SELECT", "WHERE", "FROM", "AS", "USING", "JOIN", "CONFLICT",
    "OVER", "FILTER", "LATERAL",
}
SQL_START = re.compile(r"^\s*(SELECT|WITH|INSERT|UPDATE|DELETE)\b")
RUST_STRING = re.compile(r'"((?:[^"\\]|\\.)*)"', re.S)
OPERATOR_CHARS = re.compile(r"[+\-*/<>=~!@#%^&|`?]+")


def rust_files():
    return [p for p in SRC.rglob("*.rs") if p.name != "tests.rs"]


def sql_strings():
    """(file, sql) for every Rust string literal in src/ that is SQL."""
    out = []
    for path in rust_files():
        text = path.read_text()
        # drop comments (they may quote SQL) and char literals like '"'
        text = re.sub(r"//[^\n]*", "", text)
        text = text.replace("'\"'", "''")
        for m in RUST_STRING.finditer(text):
            body = re.sub(r"\\\n\s*", " ", m.group(1))  # line continuations
            if SQL_START.match(body):
                out.append((path.relative_to(ROOT), body))
    return out


def unqualified(sql):
    """What in `sql` is a function, operator or cast type not named with its schema."""
    s = re.sub(r"'(?:[^']|'')*'", " 'lit' ", sql)   # string literals
    s = re.sub(r'\\?"(?:[^"\\]|\\.)*\\?"', " qi ", s)  # quoted identifiers
    s = re.sub(r"\{[a-z_]*\}", " qi ", s)            # format! placeholders (quoted in Rust)
    s = re.sub(r"\$\d+", " param ", s)
    problems = []
    # OPERATOR(schema.op) is the qualified spelling: take it out first
    for m in re.finditer(r"OPERATOR\(([^)]*)\)", s):
        if not re.fullmatch(r"\s*(pg_catalog|qi)\s*\.\S+\s*", m.group(1)):
            problems.append(f"operator {m.group(0)} is not schema-qualified")
    s = re.sub(r"OPERATOR\([^)]*\)", " op ", s)
    for m in re.finditer(r"::\s*([\w ]+?)(\.\w+|\b)", s):
        if not m.group(2).startswith("."):
            problems.append(f"cast to {m.group(1).strip()} is not schema-qualified")
    s = re.sub(r"::\s*\w+\.\w+(\[\])?", " ", s)
    for m in re.finditer(r"(?<![\w.])([A-Za-z_]\w*)\s*\(", s):
        if m.group(1).upper() not in KEYWORDS:
            problems.append(f"function {m.group(1)}( is not schema-qualified")
    s = s.replace("(*)", " ")
    s = re.sub(r"\bSELECT\s+\*", "SELECT ", s)
    s = re.sub(r"'lit'", " ", s)
    for m in OPERATOR_CHARS.finditer(s):
        problems.append(f"operator {m.group(0)} is not written OPERATOR(pg_catalog.{m.group(0)})")
    return problems


def test_only_spi_rs_opens_spi():
    offenders = [
        str(p.relative_to(ROOT)) for p in rust_files()
        if p.name != "spi.rs" and re.search(r"\bSpi::", re.sub(r"//[^\n]*", "", p.read_text()))
    ]
    assert offenders == [], f"SPI opened outside src/spi.rs (its queries would skip the pinned search_path): {offenders}"
    spi = (SRC / "spi.rs").read_text()
    for fn in ("pub fn one", "pub fn connect"):
        body = spi[spi.index(fn):]
        body = body[: body.index("\n}\n")]
        assert "PinnedSearchPath::new()" in body, f"{fn} in src/spi.rs does not pin search_path"


def test_internal_sql_is_schema_qualified():
    found = sql_strings()
    # the look-ups of collections.rs, catalog.rs: if none were found the scan is broken
    assert len(found) >= 5, found
    bad = {f"{path}: {sql.strip()[:90]}...": unqualified(sql) for path, sql in found}
    bad = {k: v for k, v in bad.items() if v}
    assert bad == {}, "\n".join(f"{k}\n    {v}" for k, v in bad.items())


def test_the_lint_catches_the_probe_attacks():
    # the two statements the security probe abused (before the fix), and a few more shapes
    assert unqualified("SELECT quote_ident(n.nspname) FROM pg_extension e WHERE e.extname = 'laser2vec'")
    assert unqualified("SELECT collection::oid FROM x.l2v_collections WHERE collection::oid = $1")
    assert unqualified("SELECT {id}::bigint, {emb} FROM t ORDER BY {emb} OPERATOR(<~>) $1")
    assert unqualified("SELECT count(*) FROM {schema}.l2v_collections")
    assert not unqualified("SELECT pg_catalog.count(*) FROM {schema}.l2v_collections c "
                           "WHERE c.collection::pg_catalog.oid OPERATOR(pg_catalog.=) $1")


def test_procedural_functions_pin_search_path():
    checked = 0
    for path in rust_files():
        text = path.read_text()
        for m in re.finditer(r"CREATE (?:OR REPLACE )?FUNCTION\s+(\w+)(.*?)\bAS \$(\w*)\$", text, re.S):
            header = m.group(2)
            if re.search(r"LANGUAGE\s+(plpgsql|sql)\b", header):
                checked += 1
                assert "SET search_path = pg_catalog, pg_temp" in header, f"{path.name}: {m.group(1)} does not pin search_path"
    for path in sorted((ROOT / "sql").glob("laser2vec--*--*.sql")):
        text = path.read_text()
        if "0.1.0--0.2.0" in path.name:
            continue  # older scripts are history; their functions are replaced by later ones
        for m in re.finditer(r"CREATE (?:OR REPLACE )?FUNCTION\s+(\w+)(.*?)\bAS \$(\w*)\$", text, re.S):
            if re.search(r"LANGUAGE\s+(plpgsql|sql)\b", m.group(2)):
                checked += 1
                assert "SET search_path = pg_catalog, pg_temp" in m.group(2), f"{path.name}: {m.group(1)}"
    assert checked >= 3
