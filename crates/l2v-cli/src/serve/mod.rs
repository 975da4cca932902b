//! `l2v serve`: a local, read-only web viewer of the ingested logs (`l2v_logs`/`l2v_scans`)
//! and the registered collections (`collection.rs`):
//! each log's trajectory and bitmaps, each scan's top-k (`l2v_topk`) and passes
//! (`l2v_topk_episodes`) as images, marked on their logs' trajectories.
//!
//! Every request opens its own connection and runs in one read-only transaction (the
//! session is read-only too), every value a query parameter; so a database that goes away
//! makes pages that say so, and the server keeps running. Bad input is a 400/404 page.

mod collection;
mod data;
mod html;

use crate::db;
use crate::query::{self, Match, Ranking};
use axum::extract::rejection::{PathRejection, QueryRejection};
use axum::extract::{Path, Query, State};
use axum::http::{header, StatusCode};
use axum::response::{Html, IntoResponse, Response};
use axum::routing::get;
use axum::Router;
use l2v_core::bitmap::to_png;
use l2v_core::scan::Window;
use postgres::Client;
use std::collections::HashMap;
use std::net::SocketAddr;
use std::sync::Arc;

/// The most matches a page shows (each is an image).
pub const MAX_K: i32 = 100;

/// Why a page could not be made; each is a page of its own.
pub enum Error {
    NotFound(String),
    BadRequest(String),
    /// The database cannot be reached: the server stays up, the page says so.
    DbDown(String),
    Internal(String),
}

impl Error {
    /// The reason alone, for a part of a page that cannot be shown.
    fn text(&self) -> String {
        match self {
            Error::NotFound(m) | Error::BadRequest(m) | Error::DbDown(m) | Error::Internal(m) => m.clone(),
        }
    }
}

impl From<String> for Error {
    fn from(e: String) -> Self {
        Error::Internal(e)
    }
}

impl IntoResponse for Error {
    fn into_response(self) -> Response {
        let (status, title, text) = match self {
            Error::NotFound(m) => (StatusCode::NOT_FOUND, "Not found", m),
            Error::BadRequest(m) => (StatusCode::BAD_REQUEST, "Bad request", m),
            Error::DbDown(m) => (
                StatusCode::SERVICE_UNAVAILABLE,
                "The database is not reachable",
                format!("{m}. The viewer is still running: reload this page when the database is back."),
            ),
            Error::Internal(m) => (StatusCode::INTERNAL_SERVER_ERROR, "The page could not be made", m),
        };
        (status, Html(html::error_page(status.as_u16(), title, &text))).into_response()
    }
}

struct App {
    url: String,
    /// At most this many requests at the database at once (a page of k = 100 asks for
    /// 200 images), so the viewer never takes many of the server's connections.
    connections: tokio::sync::Semaphore,
}

const CONNECTIONS: usize = 4;

type Shared = State<Arc<App>>;

/// Runs `f` on a fresh read-only connection, off the async workers (the `postgres` client
/// blocks). A panic in `f` is a 500 page, not a dead server.
async fn with_db<T: Send + 'static>(app: &App, f: impl FnOnce(&mut Client) -> Result<T, Error> + Send + 'static) -> Result<T, Error> {
    let url = app.url.clone();
    let _permit = app.connections.acquire().await.map_err(|e| Error::Internal(format!("the server is stopping: {e}")))?;
    tokio::task::spawn_blocking(move || {
        // The page does not repeat the URL: it may hold a password.
        let mut c = db::connect(&url).map_err(|e| Error::DbDown(e.replace(url.as_str(), "--db URL")))?;
        c.batch_execute(
            "SET default_transaction_read_only = on; SET statement_timeout = '60s';
             BEGIN ISOLATION LEVEL REPEATABLE READ READ ONLY",
        )
        .map_err(|e| Error::DbDown(format!("cannot start a read-only transaction: {}", db::describe(&e))))?;
        let r = f(&mut c);
        // Nothing was written; ending the transaction is only tidiness.
        let _ = c.batch_execute("ROLLBACK");
        r
    })
    .await
    .map_err(|e| Error::Internal(format!("the request failed inside the server: {e}")))?
}

/// `l2v serve --db URL --port P --bind ADDR`: serves until killed.
pub fn run(url: &str, port: u16, bind: &str) -> Result<(), String> {
    let ip: std::net::IpAddr = bind.parse().map_err(|_| format!("--bind {bind:?} is not an IP address (e.g. 127.0.0.1)"))?;
    let addr = SocketAddr::new(ip, port);
    // The URL is checked now, so a typo is an error at start, not on every page.
    let _: postgres::Config = url.parse().map_err(|e| format!("--db {url:?} is not a connection string: {e}"))?;
    let app = Arc::new(App { url: url.to_string(), connections: tokio::sync::Semaphore::new(CONNECTIONS) });
    let router = Router::new()
        .route("/", get(index))
        .route("/log/{log}", get(log_page))
        .route("/scan/{log}/{seq}", get(scan_page))
        .route("/png/{log}/{seq}", get(png))
        .route("/c/{collection}", get(collection_page))
        .route("/c/{collection}/{id}", get(collection_row_page))
        .route("/c/{collection}/{id}/png", get(collection_png))
        .fallback(|| async { Error::NotFound("There is no such page: the viewer has /, /log/LOG, /scan/LOG/SEQ and /c/COLLECTION.".into()) })
        .with_state(app);
    let rt = tokio::runtime::Builder::new_multi_thread().enable_all().build().map_err(|e| format!("cannot start the server's runtime: {e}"))?;
    rt.block_on(async move {
        let listener = tokio::net::TcpListener::bind(addr).await.map_err(|e| format!("cannot listen on {addr}: {e}"))?;
        eprintln!("l2v serve: http://{addr}/ (read-only; Ctrl-C stops)");
        axum::serve(listener, router).await.map_err(|e| format!("the server stopped: {e}"))
    })
}

/// The path's parts and the query string, or a page saying why they cannot be read (say,
/// percent-escapes that are not UTF-8) instead of axum's plain-text rejection.
type Parts<T> = Result<Path<T>, PathRejection>;
type Params = Result<Query<HashMap<String, String>>, QueryRejection>;

fn parts<T>(p: Parts<T>) -> Result<T, Error> {
    p.map(|Path(t)| t).map_err(|e| Error::NotFound(format!("This address names nothing: {}.", e.body_text())))
}

fn params(q: Params) -> Result<HashMap<String, String>, Error> {
    q.map(|Query(p)| p).map_err(|e| Error::BadRequest(format!("The query string cannot be read: {}.", e.body_text())))
}

/// A log id or a seq from a path: anything else names nothing, so it is a 404.
fn path_int<T: std::str::FromStr>(v: &str, what: &str) -> Result<T, Error> {
    v.parse().map_err(|_| Error::NotFound(format!("{what} {v:?} is not a number, so there is no such {what}.")))
}

/// A query-string number: absent or empty = the default; else it must parse.
fn param<T: std::str::FromStr>(p: &HashMap<String, String>, name: &str, default: Option<T>) -> Result<Option<T>, Error> {
    match p.get(name).map(|v| v.trim()).filter(|v| !v.is_empty()) {
        None => Ok(default),
        Some(v) => v.parse().map(Some).map_err(|_| Error::BadRequest(format!("{name} must be a number, got {v:?}."))),
    }
}

/// The page's settings: k, the beam window and the episodes' gap, checked.
struct Settings {
    k: i32,
    window: Option<Window>,
    gap: f64,
}

fn window_param(p: &HashMap<String, String>, beams: i32) -> Result<Option<Window>, Error> {
    match (param::<i64>(p, "first", None)?, param::<i64>(p, "last", None)?) {
        (None, None) => Ok(None),
        (Some(f), Some(l)) => Window::within(f, l, beams.max(0) as usize).map(Some).map_err(|e| Error::BadRequest(format!("{e}."))),
        _ => Err(Error::BadRequest("a beam window needs both first and last (or neither, for the whole scan).".into())),
    }
}

fn settings(p: &HashMap<String, String>, beams: i32) -> Result<Settings, Error> {
    let (k, gap) = k_and_gap(p)?;
    Ok(Settings { k, window: window_param(p, beams)?, gap })
}

/// k and the passes' gap, checked.
fn k_and_gap(p: &HashMap<String, String>) -> Result<(i32, f64), Error> {
    let k = param::<i64>(p, "k", Some(10))?.unwrap_or(10);
    if !(1..=MAX_K as i64).contains(&k) {
        return Err(Error::BadRequest(format!("k must be from 1 to {MAX_K} (the matches a page shows), got {k}.")));
    }
    let gap = param::<f64>(p, "gap", Some(10.0))?.unwrap_or(10.0);
    if !gap.is_finite() || gap < 0.0 {
        return Err(Error::BadRequest(format!("gap must be a finite number of seconds, 0 or more, got {gap}.")));
    }
    Ok((k as i32, gap))
}

async fn index(State(app): Shared) -> Result<Html<String>, Error> {
    let page = with_db(&app, |c| {
        let logs = if data::has_schema(c)? { Some(data::logs(c)?) } else { None };
        let mut collections = Vec::new();
        for mut col in collection::collections(c)? {
            collection::count_rows(c, &mut col)?;
            let layout = col.layout(None, None)?;
            collections.push((col, layout));
        }
        Ok(html::index_page(logs.as_deref(), &collections))
    })
    .await?;
    Ok(Html(page))
}

fn no_schema() -> Error {
    Error::NotFound("This database has no l2v_logs/l2v_scans: nothing was ingested (l2v ingest FILE --db URL).".into())
}

async fn log_page(State(app): Shared, log: Parts<String>) -> Result<Html<String>, Error> {
    let id: i64 = path_int(&parts(log)?, "log")?;
    let page = with_db(&app, move |c| {
        if !data::has_schema(c)? {
            return Err(no_schema());
        }
        let l = data::log(c, id)?.ok_or_else(|| Error::NotFound(format!("There is no log {id}.")))?;
        let poses = data::trajectory(c, id)?;
        let strip = data::spread_seqs(c, id, 24)?;
        Ok(html::log_page(&l, &poses, &strip))
    })
    .await?;
    Ok(Html(page))
}

/// A log's scan, or a 404 naming what is missing.
fn scan_of(c: &mut Client, log: i64, seq: i32) -> Result<Match, Error> {
    if !data::has_schema(c)? {
        return Err(no_schema());
    }
    if let Some(m) = query::scan_at(c, log, seq)? {
        return Ok(m);
    }
    Err(Error::NotFound(match data::log(c, log)? {
        Some(l) => format!("Log {log} ({}) has no scan {seq}.", l.file()),
        None => format!("There is no log {log}."),
    }))
}

async fn scan_page(State(app): Shared, at: Parts<(String, String)>, p: Params) -> Result<Html<String>, Error> {
    let ((log, seq), p) = (parts(at)?, params(p)?);
    let (log, seq): (i64, i32) = (path_int(&log, "log")?, path_int(&seq, "scan")?);
    let page = with_db(&app, move |c| {
        let q = scan_of(c, log, seq)?;
        let s = settings(&p, q.beams)?;
        let neighbours = data::neighbours(c, log, seq)?;
        // A scan without an embedding (or ranges, for a window) still shows; its matches
        // are replaced by the reason.
        let ranked = |c: &mut Client, r| query::ranked(c, &q, s.k, s.window, r);
        let (frames, episodes) = match ranked(c, Ranking::Frames) {
            Ok(f) => (Ok(f), ranked(c, Ranking::Episodes { gap: s.gap })),
            Err(e) => (Err(e.clone()), Err(e)),
        };
        // The trajectories of the query's log and of every log a top-k match or pass is in.
        let mut logs = vec![q.log_id];
        for m in frames.iter().flatten().chain(episodes.iter().flatten()) {
            if !logs.contains(&m.log_id) {
                logs.push(m.log_id);
            }
        }
        let mut paths = Vec::new();
        for id in logs {
            paths.push((id, data::trajectory(c, id)?));
        }
        let view = html::ScanView { query: &q, k: s.k, window: s.window, gap: s.gap, frames: &frames, episodes: &episodes, trajectories: &paths, neighbours };
        Ok(html::scan_page(&view))
    })
    .await?;
    Ok(Html(page))
}

async fn png(State(app): Shared, at: Parts<(String, String)>, p: Params) -> Result<Response, Error> {
    let ((log, seq), p) = (parts(at)?, params(p)?);
    let (log, seq): (i64, i32) = (path_int(&log, "log")?, path_int(&seq, "scan")?);
    let bytes = with_db(&app, move |c| {
        let m = scan_of(c, log, seq)?;
        let window = window_param(&p, m.beams)?;
        let bm = query::bitmap_of(c, &m, window, &mut HashMap::new())?;
        Ok(to_png(&bm))
    })
    .await?;
    Ok(([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "max-age=60")], bytes).into_response())
}

/// A string of the query string, absent or empty = None.
fn text_param<'a>(p: &'a HashMap<String, String>, name: &str) -> Option<&'a str> {
    p.get(name).map(|v| v.as_str()).filter(|v| !v.is_empty())
}

/// A collection and the columns its pages use (the URL's log_column and time_column, else
/// found by name).
fn collection_of(c: &mut Client, name: &str, p: &HashMap<String, String>) -> Result<(collection::Collection, collection::Layout), Error> {
    let col = collection::find(c, name)?;
    let layout = col.layout(text_param(p, "log_column"), text_param(p, "time_column"))?;
    Ok((col, layout))
}

async fn collection_page(State(app): Shared, name: Parts<String>, p: Params) -> Result<Html<String>, Error> {
    let (name, p) = (parts(name)?, params(p)?);
    let page = with_db(&app, move |c| {
        let (col, layout) = collection_of(c, &name, &p)?;
        let group = text_param(&p, "log").filter(|_| layout.log.is_some());
        let groups = collection::groups(c, &col, &layout)?;
        if let Some(g) = group {
            if !groups.iter().any(|x| x.log.as_deref() == Some(g)) {
                return Err(Error::NotFound(format!("Collection {} has no rows of log {g:?}.", col.name)));
            }
        }
        let rows = collection::spread_rows(c, &col, &layout, group, 48)?;
        Ok(html::collection_page(&col, &layout, &groups, group, &rows))
    })
    .await?;
    Ok(Html(page))
}

/// A row id from a path, and the collection's row of that id (else a 404).
fn collection_row(c: &mut Client, col: &collection::Collection, layout: &collection::Layout, id: &str) -> Result<collection::Row, Error> {
    let n: i64 = path_int(id, "row")?;
    collection::row(c, col, layout, n)?.ok_or_else(|| Error::NotFound(format!("Collection {} has no row with {} = {n}.", col.name, col.id_column)))
}

async fn collection_row_page(State(app): Shared, at: Parts<(String, String)>, p: Params) -> Result<Html<String>, Error> {
    let ((name, id), p) = (parts(at)?, params(p)?);
    let page = with_db(&app, move |c| {
        let (col, layout) = collection_of(c, &name, &p)?;
        let q = collection_row(c, &col, &layout, &id)?;
        let (k, gap) = k_and_gap(&p)?;
        if text_param(&p, "first").is_some() || text_param(&p, "last").is_some() {
            return Err(Error::BadRequest("A beam window is for the scans of l2v_scans; a collection's row is searched by its embedding.".into()));
        }
        let ranked = |c: &mut Client, r| {
            if !q.embedded {
                return Err(format!("Row {} has no embedding ({} is NULL), so nothing can be ranked against it.", q.id, col.embedding_column));
            }
            collection::ranked(c, &col, &layout, q.id, k, r)
        };
        let frames = ranked(c, collection::Ranking::Frames);
        let episodes = match &layout.time {
            Some(_) => ranked(c, collection::Ranking::Episodes { gap }),
            None => Err(html::no_time_text(&col)),
        };
        Ok(html::collection_row_page(&html::RowView { collection: &col, layout: &layout, row: &q, k, gap, frames: &frames, episodes: &episodes }))
    })
    .await?;
    Ok(Html(page))
}

async fn collection_png(State(app): Shared, at: Parts<(String, String)>, p: Params) -> Result<Response, Error> {
    let ((name, id), p) = (parts(at)?, params(p)?);
    let bytes = with_db(&app, move |c| {
        let (col, layout) = collection_of(c, &name, &p)?;
        let n: i64 = path_int(&id, "row")?;
        match collection::png(c, &col, &layout, n)? {
            Some(Some(png)) => Ok(png),
            Some(None) => Err(Error::NotFound(format!("Row {n} of collection {} has no ranges (NULL), so no bitmap.", col.name))),
            None => Err(Error::NotFound(format!("Collection {} has no row with {} = {n}.", col.name, col.id_column))),
        }
    })
    .await?;
    Ok(([(header::CONTENT_TYPE, "image/png"), (header::CACHE_CONTROL, "max-age=60")], bytes).into_response())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn query(kv: &[(&str, &str)]) -> HashMap<String, String> {
        kv.iter().map(|(k, v)| (k.to_string(), v.to_string())).collect()
    }

    fn bad(kv: &[(&str, &str)]) -> String {
        match settings(&query(kv), 180) {
            Err(Error::BadRequest(m)) => m,
            Err(_) => panic!("{kv:?}: not a 400"),
            Ok(_) => panic!("{kv:?} was accepted"),
        }
    }

    #[test]
    fn settings_default_and_parse() {
        let s = settings(&query(&[("k", ""), ("first", " "), ("last", "")]), 180).ok().unwrap();
        assert_eq!((s.k, s.window, s.gap), (10, None, 10.0));
        let s = settings(&query(&[("k", "100"), ("first", "0"), ("last", "179"), ("gap", "0")]), 180).ok().unwrap();
        assert_eq!((s.k, s.window, s.gap), (100, Some(Window { first: 0, last: 179 }), 0.0));
    }

    #[test]
    fn bad_settings_say_why() {
        assert_eq!(bad(&[("k", "0")]), "k must be from 1 to 100 (the matches a page shows), got 0.");
        assert!(bad(&[("k", "101")]).contains("got 101"));
        assert_eq!(bad(&[("k", "ten")]), "k must be a number, got \"ten\".");
        assert!(bad(&[("first", "3")]).contains("needs both first and last"));
        assert!(bad(&[("first", "0"), ("last", "180")]).contains("last_beam < 180"));
        assert!(bad(&[("first", "9"), ("last", "8")]).contains("beam window [9, 8]"));
        assert!(bad(&[("gap", "-1")]).starts_with("gap must be"));
        assert!(bad(&[("gap", "NaN")]).starts_with("gap must be"));
    }

    #[test]
    fn path_parts_that_are_not_numbers_are_404s() {
        assert!(matches!(path_int::<i64>("12", "log"), Ok(12)));
        assert!(matches!(path_int::<i32>("x1", "scan"), Err(Error::NotFound(m)) if m.contains("\"x1\" is not a number")));
    }

    #[test]
    fn bad_bind_and_url_are_errors_at_start() {
        assert!(run("host=/tmp dbname=x", 0, "localhost:1").unwrap_err().contains("is not an IP address"));
        assert!(run("postgresql://[::1", 0, "127.0.0.1").unwrap_err().contains("is not a connection string"));
    }
}
