"""Every ```sql block of the README parses with sqlglot's postgres dialect, the parser of
Apache Superset's SQL Lab (issue 14: Superset answered HTTP 422 "Error parsing near '>'" for
ORDER BY embedding <~> q), and regenerates with its operators intact (Superset rewrites the
SQL it parsed, e.g. to apply a LIMIT). The README orders by `<=>`, which parses; `<~>` does
not, which this test also pins down so the README's advice stays true.
"""

import pathlib
import re

import sqlglot
import sqlglot.errors

ROOT = pathlib.Path(__file__).resolve().parents[2]
SUPERSET_QUERY = "SELECT id FROM scans ORDER BY embedding {op} (SELECT embedding FROM scans WHERE id = 42) LIMIT 10"


def readme_sql_blocks():
    text = (ROOT / "README.md").read_text()
    return re.findall(r"^```sql\n(.*?)^```", text, re.S | re.M)


def test_readme_has_sql_blocks():
    assert len(readme_sql_blocks()) >= 2


def test_every_readme_sql_block_parses_with_sqlglot_postgres():
    for block in readme_sql_blocks():
        statements = sqlglot.parse(block, read="postgres", error_level=sqlglot.ErrorLevel.RAISE)
        out = "\n".join(s.sql(dialect="postgres") for s in statements if s is not None)
        # the distance operators survive the round trip (not turned into IS NOT DISTINCT FROM)
        for op in ("<=>", "<->"):
            assert out.count(op) == block.count(op), (op, block, out)


def test_readme_orders_by_the_superset_spelling():
    sql = "\n".join(readme_sql_blocks())
    assert "ORDER BY embedding <=>" in sql
    assert "<~>" not in sql, "README SQL blocks must use <=> (sqlglot rejects <~>)"


def test_superset_style_query_spellings():
    ok = sqlglot.parse_one(SUPERSET_QUERY.format(op="<=>"), read="postgres")
    assert "<=>" in ok.sql(dialect="postgres")
    try:
        sqlglot.parse_one(SUPERSET_QUERY.format(op="<~>"), read="postgres")
    except sqlglot.errors.ParseError:
        pass  # what Superset reported; <=> is the spelling to use
    else:
        raise AssertionError("sqlglot now parses <~>: the README could use it again")
