//! Registered collections (`l2v_register_collection`, table `l2v_collections`) in the
//! viewer: any table with an id and an embedding column, its rows grouped by a log column
//! and ordered by a time column when it has them, its bitmaps drawn by `l2v_render` when it
//! holds the ranges, its top-k by `l2v_topk(query, k, collection)`.
//!
//! The table and its columns come from the catalog (a column the URL names is used only
//! once the catalog has it), and reach SQL only through the server's own
//! `pg_catalog.format('%I', ...)`: never spliced from user input. Every value is a parameter.

use super::Error;
use crate::db::err;
use postgres::Client;

/// Column names the viewer takes for a log (a run, a recording) when the URL names none.
pub const LOG_NAMES: [&str; 5] = ["log", "log_id", "log_name", "run", "run_id"];
/// ... and for a time (a number, or a timestamp read as seconds since the epoch).
pub const TIME_NAMES: [&str; 5] = ["stamp", "time", "timestamp", "ts", "t"];
/// The columns `l2v_render` draws a bitmap from (`range_max` optional: 10 m without it).
pub const RANGE_COLUMNS: [&str; 3] = ["ranges", "angle_min", "angle_increment"];

// Type OIDs (pg_type.dat): what a time column may be, and what the ranges' columns are.
const NUMBERS: [u32; 6] = [20, 21, 23, 700, 701, 1700];
const TIMESTAMPS: [u32; 2] = [1114, 1184];
const FLOAT_ARRAYS: [u32; 2] = [1021, 1022];

pub struct Column {
    pub name: String,
    pub type_name: String,
    type_oid: u32,
}

impl Column {
    fn is_time(&self) -> bool {
        NUMBERS.contains(&self.type_oid) || TIMESTAMPS.contains(&self.type_oid)
    }
}

pub struct Collection {
    pub oid: u32,
    /// `schema.table`, each part quoted by the server where it needs to be: the name the
    /// pages and their addresses use.
    pub name: String,
    /// How `regclass` prints it on this connection (unqualified when on the search_path).
    pub regclass: String,
    pub schema: String,
    pub table: String,
    pub id_column: String,
    pub embedding_column: String,
    pub model_id: String,
    /// Whether the viewer's role may read the table.
    pub readable: bool,
    /// Its row count, once counted (`count_rows`).
    pub rows: Option<i64>,
    pub columns: Vec<Column>,
}

/// The columns a collection's pages use, and why others are missing.
pub struct Layout {
    pub log: Option<String>,
    pub time: Option<String>,
    time_is_timestamp: bool,
    /// `range_max` too, when there is one.
    pub ranges: Option<bool>,
}

impl Collection {
    fn column(&self, name: &str) -> Option<&Column> {
        self.columns.iter().find(|c| c.name == name)
    }

    fn is_key(&self, name: &str) -> bool {
        name == self.id_column || name == self.embedding_column
    }

    /// The log and time columns (named by the URL, else found by name) and whether the
    /// table holds ranges. A column the URL names that the table lacks, or a time column
    /// that is not a number or timestamp, is a 400 naming what there is.
    pub fn layout(&self, log: Option<&str>, time: Option<&str>) -> Result<Layout, Error> {
        let names = || self.columns.iter().map(|c| format!("{} ({})", c.name, c.type_name)).collect::<Vec<_>>().join(", ");
        let log = match log {
            Some(l) => match self.column(l) {
                Some(c) if !self.is_key(l) => Some(c.name.clone()),
                _ => return Err(Error::BadRequest(format!("log_column {l:?}: collection {} has no such column besides its id and embedding; it has {}.", self.name, names()))),
            },
            None => LOG_NAMES.iter().find(|n| self.column(n).is_some() && !self.is_key(n)).map(|n| n.to_string()),
        };
        let time = match time {
            Some(t) => match self.column(t) {
                Some(c) if c.is_time() && !self.is_key(t) => Some(c),
                Some(c) => return Err(Error::BadRequest(format!("time_column {t:?} of collection {} is {}, not a number or timestamp.", self.name, c.type_name))),
                None => return Err(Error::BadRequest(format!("time_column {t:?}: collection {} has no such column; it has {}.", self.name, names()))),
            },
            None => TIME_NAMES.iter().filter_map(|n| self.column(n)).find(|c| c.is_time() && !self.is_key(&c.name)),
        };
        let ranges = (self.column("ranges").is_some_and(|c| FLOAT_ARRAYS.contains(&c.type_oid))
            && RANGE_COLUMNS[1..].iter().all(|n| self.column(n).is_some_and(|c| NUMBERS.contains(&c.type_oid))))
        .then(|| self.column("range_max").is_some_and(|c| NUMBERS.contains(&c.type_oid)));
        Ok(Layout { log, time_is_timestamp: time.is_some_and(|c| TIMESTAMPS.contains(&c.type_oid)), time: time.map(|c| c.name.clone()), ranges })
    }
}

/// The extension's schema (a name for `%I`); None without the extension.
fn extension_schema(c: &mut Client) -> Result<Option<String>, Error> {
    let r = c
        .query_opt(
            "SELECT n.nspname::pg_catalog.text FROM pg_catalog.pg_extension e
               JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) e.extnamespace
              WHERE e.extname OPERATOR(pg_catalog.=) 'laser2vec'::pg_catalog.name",
            &[],
        )
        .map_err(err("looking for the laser2vec extension"))?;
    Ok(r.map(|r| r.get(0)))
}

/// `template` with its `%I`s replaced by `idents`, quoted by the server's `format`.
fn sql(c: &mut Client, template: &str, idents: &[&str]) -> Result<String, Error> {
    let r = c
        .query_one("SELECT pg_catalog.format($1::pg_catalog.text, VARIADIC $2::pg_catalog.text[])", &[&template, &idents])
        .map_err(err("quoting the collection's names"))?;
    Ok(r.get(0))
}

/// Every registered collection, by name (without the extension: none), rows not counted.
pub fn collections(c: &mut Client) -> Result<Vec<Collection>, Error> {
    let Some(ext) = extension_schema(c)? else { return Ok(Vec::new()) };
    let q = sql(
        c,
        "SELECT r.oid, pg_catalog.format('%%I.%%I'::pg_catalog.text, n.nspname, r.relname), r.oid::pg_catalog.regclass::pg_catalog.text,
                        n.nspname::pg_catalog.text, r.relname::pg_catalog.text, c.id_column::pg_catalog.text, c.embedding_column::pg_catalog.text, c.model_id,
                        pg_catalog.has_table_privilege(r.oid, 'SELECT'::pg_catalog.text)
                   FROM %I.l2v_collections c JOIN pg_catalog.pg_class r ON r.oid OPERATOR(pg_catalog.=) c.collection::pg_catalog.oid
                   JOIN pg_catalog.pg_namespace n ON n.oid OPERATOR(pg_catalog.=) r.relnamespace
                  ORDER BY 2",
        &[&ext],
    )?;
    let rows = c.query(&q, &[]).map_err(err("reading l2v_collections"))?;
    let mut out = Vec::with_capacity(rows.len());
    for r in rows {
        let oid: u32 = r.get(0);
        let columns = c
            .query(
                "SELECT a.attname::pg_catalog.text, pg_catalog.format_type(a.atttypid, a.atttypmod), a.atttypid FROM pg_catalog.pg_attribute a
                  WHERE a.attrelid OPERATOR(pg_catalog.=) $1 AND a.attnum OPERATOR(pg_catalog.>) 0::pg_catalog.int2 AND NOT a.attisdropped ORDER BY a.attnum",
                &[&oid],
            )
            .map_err(err("reading the collection's columns"))?
            .iter()
            .map(|a| Column { name: a.get(0), type_name: a.get(1), type_oid: a.get(2) })
            .collect();
        out.push(Collection {
            oid,
            name: r.get(1),
            regclass: r.get(2),
            schema: r.get(3),
            table: r.get(4),
            id_column: r.get(5),
            embedding_column: r.get(6),
            model_id: r.get(7),
            readable: r.get(8),
            rows: None,
            columns,
        });
    }
    Ok(out)
}

/// Counts the collection's rows, where the viewer's role may read it.
pub fn count_rows(c: &mut Client, col: &mut Collection) -> Result<(), Error> {
    if col.readable {
        let q = sql(c, "SELECT pg_catalog.count(*) FROM %I.%I", &[&col.schema, &col.table])?;
        col.rows = Some(c.query_one(&q, &[]).map_err(err("counting the collection's rows"))?.get(0));
    }
    Ok(())
}

/// The registered collection a page names (as listed, or as `regclass` prints it), or a 404.
pub fn find(c: &mut Client, name: &str) -> Result<Collection, Error> {
    let all = collections(c)?;
    let names: Vec<String> = all.iter().map(|c| c.name.clone()).collect();
    match all.into_iter().find(|c| c.name == name || c.regclass == name) {
        Some(mut col) if col.readable => {
            count_rows(c, &mut col)?;
            Ok(col)
        }
        Some(col) => Err(Error::NotFound(format!("The viewer's role may not read collection {} (no SELECT privilege).", col.name))),
        None if names.is_empty() => Err(Error::NotFound(format!("There is no registered collection {name:?}: none is registered (SELECT l2v_register_collection('TABLE', 'id', 'embedding')).",))),
        None => Err(Error::NotFound(format!("There is no registered collection {name:?}; the registered ones are {}.", names.join(", ")))),
    }
}

/// A row of a collection as the pages show it.
pub struct Row {
    pub id: i64,
    pub log: Option<String>,
    /// Seconds (since the epoch, for a timestamp column).
    pub time: Option<f64>,
    pub has_ranges: bool,
    pub embedded: bool,
    pub similarity: f32,
}

/// A `Row`'s SELECT (id, log, time, ranges there, embedding there) from the collection,
/// then `rest`, a template whose `%I`s are `rest_idents`; all quoted by the server.
fn row_sql(c: &mut Client, col: &Collection, l: &Layout, rest: &str, rest_idents: &[&str]) -> Result<String, Error> {
    let mut idents: Vec<&str> = vec![&col.id_column];
    let log = match &l.log {
        Some(name) => {
            idents.push(name);
            "%I::pg_catalog.text"
        }
        None => "NULL::pg_catalog.text",
    };
    let time = match &l.time {
        Some(name) => {
            idents.push(name);
            time_of(l)
        }
        None => "NULL::pg_catalog.float8",
    };
    let ranges = if l.ranges.is_some() {
        idents.push("ranges");
        "%I IS NOT NULL"
    } else {
        "false"
    };
    idents.extend([col.embedding_column.as_str(), &col.schema, &col.table]);
    idents.extend(rest_idents);
    sql(c, &format!("SELECT %I::pg_catalog.int8, {log}, {time}, {ranges}, %I IS NOT NULL FROM %I.%I {rest}"), &idents)
}

/// The time column (its `%I`) as seconds: timestamps since the epoch, numbers as they are.
fn time_of(l: &Layout) -> &'static str {
    if l.time_is_timestamp {
        "pg_catalog.date_part('epoch'::pg_catalog.text, %I)"
    } else {
        "%I::pg_catalog.float8"
    }
}

fn to_row(r: &postgres::Row, similarity: f32) -> Row {
    Row { id: r.get(0), log: r.get(1), time: r.get(2), has_ranges: r.get(3), embedded: r.get(4), similarity }
}

/// One group of a collection: the rows of one log value.
pub struct Group {
    pub log: Option<String>,
    pub rows: i64,
    pub start: Option<f64>,
    pub end: Option<f64>,
}

/// The log column's values, first seen first (by time, where there is one).
pub fn groups(c: &mut Client, col: &Collection, l: &Layout) -> Result<Vec<Group>, Error> {
    let Some(log) = &l.log else { return Ok(Vec::new()) };
    let (time, mut idents): (&str, Vec<&str>) = match &l.time {
        Some(t) => (time_of(l), vec![log, t]),
        None => ("NULL::pg_catalog.float8", vec![log]),
    };
    idents.extend([col.schema.as_str(), &col.table]);
    let q = sql(
        c,
        &format!(
            "SELECT g, pg_catalog.count(*), pg_catalog.min(t), pg_catalog.max(t) FROM (SELECT %I::pg_catalog.text AS g, {time} AS t FROM %I.%I) s
              GROUP BY g ORDER BY 3 NULLS LAST, g NULLS LAST LIMIT 1000"
        ),
        &idents,
    )?;
    let rows = c.query(&q, &[]).map_err(err("reading the collection's logs"))?;
    Ok(rows.iter().map(|r| Group { log: r.get(0), rows: r.get(1), start: r.get(2), end: r.get(3) }).collect())
}

/// About `n` rows (of log `group`, or of all), evenly spread in (log, time, id) order.
pub fn spread_rows(c: &mut Client, col: &Collection, l: &Layout, group: Option<&str>, n: i64) -> Result<Vec<Row>, Error> {
    let inner = row_sql(c, col, l, "", &[])?;
    let group = group.filter(|_| l.log.is_some());
    let mut params: Vec<&(dyn postgres::types::ToSql + Sync)> = vec![&n];
    let filter = match &group {
        Some(g) => {
            params.push(g);
            "WHERE s.l OPERATOR(pg_catalog.=) $2::pg_catalog.text"
        }
        None => "",
    };
    let q = format!(
        "SELECT i, l, t, r, e FROM (SELECT s.*, pg_catalog.row_number() OVER (ORDER BY s.l NULLS LAST, s.t NULLS LAST, s.i) OPERATOR(pg_catalog.-) 1 AS n,
                                           pg_catalog.count(*) OVER () AS total
                                      FROM ({inner}) s (i, l, t, r, e) {filter}) w
          WHERE w.n OPERATOR(pg_catalog.%) GREATEST(w.total OPERATOR(pg_catalog./) $1::pg_catalog.int8, 1::pg_catalog.int8) OPERATOR(pg_catalog.=) 0
          ORDER BY w.n LIMIT $1::pg_catalog.int8"
    );
    let rows = c.query(&q, &params).map_err(err("reading the collection's rows"))?;
    Ok(rows.iter().map(|r| to_row(r, f32::NAN)).collect())
}

/// Row `id` of the collection, if there is one.
pub fn row(c: &mut Client, col: &Collection, l: &Layout, id: i64) -> Result<Option<Row>, Error> {
    let q = row_sql(c, col, l, "WHERE %I OPERATOR(pg_catalog.=) $1::pg_catalog.int8", &[&col.id_column])?;
    let r = c.query_opt(&q, &[&id]).map_err(err("reading the row"))?;
    Ok(r.map(|r| to_row(&r, f32::NAN)))
}

/// How a collection's rows most like one are ranked: frames by `l2v_topk`, or the best row
/// of each pass by `l2v_topk_episodes` over the layout's time and log columns.
#[derive(Clone, Copy)]
pub enum Ranking {
    Frames,
    Episodes { gap: f64 },
}

/// The k rows most like row `id` by `ranking`, best first (ties: smaller id first, as
/// `l2v_topk`), each with its log and time.
pub fn ranked(c: &mut Client, col: &Collection, l: &Layout, id: i64, k: i32, ranking: Ranking) -> Result<Vec<Row>, String> {
    let ext = extension_schema(c).map_err(|e| e.text())?.ok_or("the laser2vec extension is not installed")?;
    let search = match ranking {
        Ranking::Frames => "%I.l2v_topk(q.%I, $2::pg_catalog.int4, $3::pg_catalog.oid::pg_catalog.regclass)",
        Ranking::Episodes { .. } => {
            "%I.l2v_topk_episodes(q.%I, $2::pg_catalog.int4, $3::pg_catalog.oid::pg_catalog.regclass, gap => $4::pg_catalog.float8,
                                  time_column => $5::pg_catalog.text, log_column => $6::pg_catalog.text)"
        }
    };
    let q = sql(
        c,
        &format!("SELECT t.id, t.similarity FROM %I.%I q, {search} t WHERE q.%I OPERATOR(pg_catalog.=) $1::pg_catalog.int8 ORDER BY t.similarity DESC, t.id"),
        &[&col.schema, &col.table, &ext, &col.embedding_column, &col.id_column],
    )
    .map_err(|e| e.text())?;
    let ranked = match ranking {
        Ranking::Frames => c.query(&q, &[&id, &k, &col.oid]),
        Ranking::Episodes { gap } => {
            let time = l.time.as_deref().ok_or("passes need a time column")?;
            c.query(&q, &[&id, &k, &col.oid, &gap, &time, &l.log])
        }
    }
    .map_err(err(match ranking {
        Ranking::Frames => "l2v_topk",
        Ranking::Episodes { .. } => "l2v_topk_episodes",
    }))?;
    let ids: Vec<i64> = ranked.iter().map(|r| r.get(0)).collect();
    let q = row_sql(c, col, l, "WHERE %I OPERATOR(pg_catalog.=) ANY ($1::pg_catalog.int8[])", &[&col.id_column]).map_err(|e| e.text())?;
    let rows = c.query(&q, &[&ids]).map_err(err("reading the matches"))?;
    let mut by_id: std::collections::HashMap<i64, Row> = rows.iter().map(|r| (r.get::<_, i64>(0), to_row(r, f32::NAN))).collect();
    Ok(ranked
        .iter()
        .filter_map(|r| {
            let mut m = by_id.remove(&r.get::<_, i64>(0))?;
            m.similarity = r.get(1);
            Some(m)
        })
        .collect())
}

/// Row `id`'s bitmap as PNG, drawn by `l2v_render` from its ranges: None if there is no
/// such row, Some(None) if its ranges are NULL.
pub fn png(c: &mut Client, col: &Collection, l: &Layout, id: i64) -> Result<Option<Option<Vec<u8>>>, Error> {
    let Some(ext) = extension_schema(c)? else { return Err(Error::NotFound("The laser2vec extension is not installed.".into())) };
    let Some(has_max) = l.ranges else {
        return Err(Error::NotFound(format!("Collection {} holds no ranges (columns {}), only embeddings: there is no bitmap to draw.", col.name, RANGE_COLUMNS.join(", "))));
    };
    let mut idents = vec![ext.as_str(), "ranges", "angle_min", "angle_increment"];
    let max = if has_max {
        idents.push("range_max");
        "COALESCE(%I::pg_catalog.float8, 10::pg_catalog.float8)"
    } else {
        "10::pg_catalog.float8"
    };
    idents.extend([col.schema.as_str(), &col.table, &col.id_column]);
    let q = sql(
        c,
        &format!(
            "SELECT %I.l2v_render(%I::pg_catalog.float8[], %I::pg_catalog.float8, %I::pg_catalog.float8, {max}) FROM %I.%I WHERE %I OPERATOR(pg_catalog.=) $1::pg_catalog.int8"
        ),
        &idents,
    )?;
    let r = c.query_opt(&q, &[&id]).map_err(err("l2v_render"))?;
    Ok(r.map(|r| r.get(0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn table(columns: &[(&str, u32)]) -> Collection {
        Collection {
            oid: 1,
            name: "public.t".into(),
            regclass: "t".into(),
            schema: "public".into(),
            table: "t".into(),
            id_column: "id".into(),
            embedding_column: "embedding".into(),
            model_id: "m".into(),
            readable: true,
            rows: Some(0),
            columns: columns.iter().map(|&(n, t)| Column { name: n.into(), type_name: format!("type {t}"), type_oid: t }).collect(),
        }
    }

    #[test]
    fn columns_found_by_name_and_type() {
        let t = table(&[("id", 20), ("embedding", 1), ("log_id", 20), ("time", 25), ("stamp", 1184), ("ranges", 1021), ("angle_min", 700), ("angle_increment", 700)]);
        let l = t.layout(None, None).ok().unwrap();
        // "time" is text, so not a time: "stamp" is, a timestamptz; no range_max (10 m).
        assert_eq!((l.log.as_deref(), l.time.as_deref(), l.time_is_timestamp, l.ranges), (Some("log_id"), Some("stamp"), true, Some(false)));
        let bare = table(&[("id", 23), ("embedding", 1), ("ranges", 25)]).layout(None, None).ok().unwrap();
        assert_eq!((bare.log, bare.time, bare.ranges), (None, None, None));
    }

    #[test]
    fn columns_the_url_names_are_checked() {
        let t = table(&[("id", 20), ("embedding", 1), ("run", 25), ("t;ime", 701)]);
        let l = t.layout(Some("run"), Some("t;ime")).ok().unwrap();
        assert_eq!((l.log.as_deref(), l.time.as_deref(), l.time_is_timestamp), (Some("run"), Some("t;ime"), false));
        let bad = |log, time| match t.layout(log, time) {
            Err(Error::BadRequest(m)) => m,
            _ => panic!("{log:?} {time:?} accepted"),
        };
        assert!(bad(Some("nope"), None).contains("has no such column besides its id and embedding; it has id (type 20)"));
        assert!(bad(Some("embedding"), None).contains("no such column besides its id and embedding"));
        assert!(bad(None, Some("run")).contains("is type 25, not a number or timestamp"));
        assert!(bad(None, Some("nope")).contains("has no such column"));
    }
}
