//! The viewer's pages: server-rendered HTML, no JavaScript; bitmaps are `<img>`s of
//! `/png/LOG/SEQ` (PNG), trajectories inline SVG whose points link to their scans.

use super::collection::{Collection, Group, Layout, Row, LOG_NAMES, RANGE_COLUMNS, TIME_NAMES};
use super::data::{Log, Pose};
use crate::query::{time_text, Match};
use l2v_core::scan::Window;
use percent_encoding::{utf8_percent_encode, AsciiSet, NON_ALPHANUMERIC};
use std::fmt::Write;

/// Text for HTML (element content and quoted attributes).
pub fn esc(s: &str) -> String {
    let mut o = String::with_capacity(s.len());
    for ch in s.chars() {
        match ch {
            '&' => o.push_str("&amp;"),
            '<' => o.push_str("&lt;"),
            '>' => o.push_str("&gt;"),
            '"' => o.push_str("&quot;"),
            '\'' => o.push_str("&#39;"),
            c => o.push(c),
        }
    }
    o
}

const STYLE: &str = "
body{font-family:system-ui,sans-serif;margin:1.2em 2em;color:#222;background:#fafafa}
a{color:#0b5cad;text-decoration:none} a:hover{text-decoration:underline}
h1{font-size:1.4em;margin:.2em 0} h2{font-size:1.1em;margin:1.2em 0 .4em}
nav{margin-bottom:.8em;color:#666}
table{border-collapse:collapse} td,th{padding:.25em .7em;border-bottom:1px solid #ddd;text-align:left;vertical-align:middle}
img.bm{background:#000;image-rendering:pixelated;border-radius:3px}
.cards{display:flex;flex-wrap:wrap;gap:.6em}
.card{background:#fff;border:1px solid #ddd;border-radius:5px;padding:.4em;font-size:.75em;width:128px;overflow-wrap:anywhere}
.card img{width:128px;height:128px;display:block;margin-bottom:.3em}
.card.self{border-color:#d33}
.strip{display:flex;flex-wrap:wrap;gap:4px}
.strip img{width:96px;height:96px}
.row{display:flex;flex-wrap:wrap;gap:1.5em;align-items:flex-start}
form{background:#fff;border:1px solid #ddd;border-radius:5px;padding:.6em;display:inline-block}
form input{width:5em;margin-right:.8em}
svg.traj{background:#fff;border:1px solid #ddd;border-radius:5px}
svg.traj polyline{fill:none;stroke:#888;stroke-width:1.2}
svg.traj circle.scan{fill:#0b5cad;opacity:.55} svg.traj circle.match{fill:#e69500;stroke:#222;stroke-width:.6}
svg.traj circle.query{fill:#d33;stroke:#222;stroke-width:.8} svg.traj text{font-size:10px;fill:#222}
svg.traj polyline.pass{stroke:#1a9850;stroke-width:5;opacity:.45;stroke-linecap:round} svg.traj circle.pass{fill:#1a9850;stroke:#222;stroke-width:.6}
svg.traj text.pass{fill:#1a9850;font-weight:bold}
.noimg{width:128px;height:128px;display:flex;align-items:center;justify-content:center;text-align:center;background:#eee;color:#777;margin-bottom:.3em}
.err{background:#fff;border:1px solid #d33;border-radius:5px;padding:1em;max-width:50em}
.muted{color:#777}
";

/// What an address part escapes: all but RFC 3986's unreserved characters.
const URL_PART: &AsciiSet = &NON_ALPHANUMERIC.remove(b'-').remove(b'.').remove(b'_').remove(b'~');

/// Text for one part of an address (a path segment or a query value).
pub fn url_part(s: &str) -> String {
    utf8_percent_encode(s, URL_PART).to_string()
}

fn layout(title: &str, body: &str) -> String {
    format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{} · laser2vec</title><style>{STYLE}</style></head>\n<body><nav><a href=\"/\">laser2vec logs and collections</a></nav>\n{body}\n</body></html>\n",
        esc(title)
    )
}

pub fn error_page(status: u16, title: &str, text: &str) -> String {
    layout(title, &format!("<h1>{status} · {}</h1><div class=\"err\" id=\"error\">{}</div>", esc(title), esc(text)))
}

fn png_url(log: i64, seq: i32, window: Option<Window>) -> String {
    match window {
        Some(w) => format!("/png/{log}/{seq}?first={}&amp;last={}", w.first, w.last),
        None => format!("/png/{log}/{seq}"),
    }
}

fn span_text(start: Option<std::time::SystemTime>, end: Option<std::time::SystemTime>) -> String {
    match (start, end) {
        (Some(s), Some(e)) => {
            let secs = e.duration_since(s).map(|d| d.as_secs_f64()).unwrap_or(0.0);
            format!("{} → {} ({secs:.1} s)", time_text(Some(s)), time_text(Some(e)))
        }
        _ => "-".into(),
    }
}

pub fn index_page(logs: Option<&[Log]>, collections: &[(Collection, Layout)]) -> String {
    let Some(logs) = logs else {
        let b = "<h1>No logs</h1><p>This database has no <code>l2v_logs</code>/<code>l2v_scans</code> yet: ingest a log with <code>l2v ingest FILE --db URL</code>.</p>";
        return layout("No logs", &(b.to_string() + &collection_table(collections)));
    };
    let mut b = String::from("<h1>Logs</h1>");
    if logs.is_empty() {
        b += "<p>No log is ingested yet (<code>l2v ingest FILE --db URL</code>).</p>";
    }
    b += "<table id=\"logs\"><tr><th></th><th>log</th><th>file</th><th>format</th><th>robot</th><th>scans</th><th>with poses</th><th>time span (s since the epoch)</th><th>status</th></tr>";
    for l in logs {
        let thumb = l.middle_seq.map(|s| format!("<a href=\"/scan/{}/{s}\"><img class=\"bm\" src=\"{}\" width=\"64\" height=\"64\" alt=\"scan {s}\"></a>", l.id, png_url(l.id, s, None))).unwrap_or_default();
        let _ = write!(
            b,
            "<tr class=\"log\" data-id=\"{id}\" data-scans=\"{n}\"><td>{thumb}</td><td><a href=\"/log/{id}\">{id}</a></td><td title=\"{path}\"><a href=\"/log/{id}\">{file}</a></td><td>{fmt}</td><td>{robot}</td><td>{n}</td><td>{posed}</td><td>{span}</td><td>{status}</td></tr>",
            id = l.id,
            n = l.scans,
            path = esc(&l.path),
            file = esc(l.file()),
            fmt = esc(&l.format),
            robot = esc(l.robot.as_deref().unwrap_or("-")),
            posed = l.posed,
            span = span_text(l.start, l.end),
            status = esc(&l.status),
        );
    }
    b += "</table>";
    b += &collection_table(collections);
    layout("Logs", &b)
}

/// The registered collections (`l2v_collections`), each with the columns its page uses.
fn collection_table(collections: &[(Collection, Layout)]) -> String {
    let mut b = String::from("<h2>Collections</h2>");
    if collections.is_empty() {
        b += "<p class=\"muted\">No table is registered with <code>l2v_register_collection</code> (or the extension is not installed).</p>";
        return b;
    }
    b += "<p class=\"muted\">Tables registered with <code>l2v_register_collection</code>: searched by <code>l2v_topk(query, k, collection)</code>.</p>";
    b += "<table id=\"collections\"><tr><th>collection</th><th>rows</th><th>id</th><th>embedding</th><th>log column</th><th>time column</th><th>bitmaps</th><th>model</th></tr>";
    for (c, l) in collections {
        let rows = c.rows.map(|n| n.to_string()).unwrap_or_else(|| "no SELECT privilege".into());
        let _ = write!(
            b,
            "<tr class=\"collection\" data-name=\"{name}\" data-rows=\"{rows}\"><td><a href=\"/c/{url}\">{name}</a></td><td>{rows}</td><td>{id}</td><td>{emb}</td><td>{log}</td><td>{time}</td><td>{bm}</td><td>{model}</td></tr>",
            name = esc(&c.name),
            url = url_part(&c.name),
            id = esc(&c.id_column),
            emb = esc(&c.embedding_column),
            log = esc(l.log.as_deref().unwrap_or("-")),
            time = esc(l.time.as_deref().unwrap_or("-")),
            bm = if l.ranges.is_some() { "l2v_render" } else { "embedding only" },
            model = esc(&c.model_id),
        );
    }
    b += "</table>";
    b
}

/// A point of interest on a trajectory: the query or a match, with its label.
pub struct Mark {
    pub seq: i32,
    pub label: String,
    pub class: &'static str,
    pub title: String,
}

/// A pass (`l2v_topk_episodes`) on a trajectory: its best scan, and the stretch of the log
/// within `gap` seconds of it.
pub struct Pass {
    pub seq: i32,
    pub rank: usize,
    pub stamp: Option<f64>,
    pub gap: f64,
    pub title: String,
}

/// A log's trajectory as SVG: its path, every `link_every`-th scan a link to its page, the
/// passes (a highlighted stretch, the best scan a dot), the marks on top. North up (y
/// flipped), equal scales.
pub fn trajectory_svg(log: i64, poses: &[Pose], link_every: usize, marks: &[Mark], passes: &[Pass], width: f64, height: f64) -> String {
    if poses.is_empty() {
        return "<p class=\"muted\">No poses in this log, so no trajectory.</p>".into();
    }
    let (mut x0, mut x1, mut y0, mut y1) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in poses {
        x0 = x0.min(p.x);
        x1 = x1.max(p.x);
        y0 = y0.min(p.y);
        y1 = y1.max(p.y);
    }
    let pad = 12.0;
    let scale = ((width - 2.0 * pad) / (x1 - x0).max(1e-9)).min((height - 2.0 * pad) / (y1 - y0).max(1e-9));
    let at = |p: &Pose| (pad + (p.x - x0) * scale, height - pad - (p.y - y0) * scale);
    let mut s = format!("<svg class=\"traj\" data-log=\"{log}\" xmlns=\"http://www.w3.org/2000/svg\" width=\"{width}\" height=\"{height}\" viewBox=\"0 0 {width} {height}\"><polyline points=\"");
    // At most ~2000 vertices: enough for the eye, small for the page.
    let step = poses.len().div_ceil(2000).max(1);
    let last = ((poses.len() - 1) % step != 0).then(|| &poses[poses.len() - 1]);
    for p in poses.iter().step_by(step).chain(last) {
        let (x, y) = at(p);
        let _ = write!(s, "{x:.1},{y:.1} ");
    }
    s += "\"/>";
    for p in poses.iter().step_by(link_every.max(1)) {
        let (x, y) = at(p);
        let _ = write!(s, "<a href=\"/scan/{log}/{seq}\"><circle class=\"scan\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"2.5\"><title>scan {seq}</title></circle></a>", seq = p.seq);
    }
    for pass in passes {
        let Some(best) = poses.iter().find(|p| p.seq == pass.seq) else { continue };
        if let Some(t) = pass.stamp {
            let _ = write!(s, "<polyline class=\"pass\" data-seq=\"{}\" points=\"", pass.seq);
            for p in poses.iter().filter(|p| p.stamp.is_some_and(|u| (u - t).abs() <= pass.gap)) {
                let (x, y) = at(p);
                let _ = write!(s, "{x:.1},{y:.1} ");
            }
            let _ = write!(s, "\"><title>{}</title></polyline>", esc(&pass.title));
        }
        let (x, y) = at(best);
        let _ = write!(
            s,
            "<a href=\"/scan/{log}/{seq}\"><circle class=\"pass\" data-seq=\"{seq}\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"4\"><title>{title}</title></circle><text class=\"pass\" x=\"{tx:.1}\" y=\"{ty:.1}\">P{rank}</text></a>",
            seq = pass.seq,
            title = esc(&pass.title),
            tx = x + 5.0,
            ty = y + 12.0,
            rank = pass.rank,
        );
    }
    for m in marks {
        let Some(p) = poses.iter().find(|p| p.seq == m.seq) else { continue };
        let (x, y) = at(p);
        let r = if m.class == "query" { 6.0 } else { 4.5 };
        let _ = write!(
            s,
            "<a href=\"/scan/{log}/{seq}\"><circle class=\"{class}\" data-seq=\"{seq}\" cx=\"{x:.1}\" cy=\"{y:.1}\" r=\"{r}\"><title>{title}</title></circle><text x=\"{tx:.1}\" y=\"{ty:.1}\">{label}</text></a>",
            seq = m.seq,
            class = m.class,
            title = esc(&m.title),
            tx = x + 5.0,
            ty = y - 5.0,
            label = esc(&m.label),
        );
    }
    s += "</svg>";
    s
}

pub fn log_page(l: &Log, poses: &[Pose], strip: &[i32]) -> String {
    let mut b = format!("<h1>Log {} · {}</h1><p class=\"muted\">{} · {} log · {} scans ({} with poses) · {}</p>", l.id, esc(l.file()), esc(&l.path), esc(&l.format), l.scans, l.posed, span_text(l.start, l.end));
    b += "<h2>Trajectory</h2><p class=\"muted\">Each dot is a scan: click one to see it and the scans most like it.</p>";
    b += &trajectory_svg(l.id, poses, poses.len().div_ceil(400), &[], &[], 720.0, 520.0);
    b += "<h2>Bitmaps along the log</h2><div class=\"strip\" id=\"strip\">";
    for &s in strip {
        let _ = write!(b, "<a href=\"/scan/{id}/{s}\" title=\"scan {s}\"><img class=\"bm\" src=\"{}\" alt=\"scan {s}\"></a>", png_url(l.id, s, None), id = l.id);
    }
    b += "</div>";
    layout(&format!("Log {}", l.id), &b)
}

pub struct ScanView<'a> {
    pub query: &'a Match,
    pub k: i32,
    pub window: Option<Window>,
    pub gap: f64,
    pub frames: &'a Result<Vec<Match>, String>,
    pub episodes: &'a Result<Vec<Match>, String>,
    /// Each log's poses: the query's log first, then the matches' and passes' logs.
    pub trajectories: &'a [(i64, Vec<Pose>)],
    pub neighbours: (Option<i32>, Option<i32>),
}

fn file_of(m: &Match) -> &str {
    std::path::Path::new(&m.path).file_name().and_then(|f| f.to_str()).unwrap_or(&m.path)
}

/// Why a match's distance is not shown: it is only measured within the query's log.
const OTHER_FRAME: &str = "distance only within the same log: logs have their own map frames";

/// The distance between two scans' positions, where both have poses in one log (one map
/// frame); other logs' frames are not comparable, and the card says so.
fn distance(q: &Match, m: &Match) -> String {
    match (q.pose, m.pose) {
        _ if q.log_id != m.log_id => format!("<span class=\"muted\" title=\"{OTHER_FRAME}\">distance: another log</span>"),
        (Some((qx, qy, _)), Some((mx, my, _))) => format!("{:.2} m away", ((qx - mx).powi(2) + (qy - my).powi(2)).sqrt()),
        _ => "<span class=\"muted\" title=\"the query or the match has no pose\">no pose</span>".into(),
    }
}

/// One match as a card: its image (or why there is none), rank, similarity and `text`.
struct Card {
    rank: usize,
    id: i64,
    similarity: f32,
    own: bool,
    href: String,
    /// The bitmap's address; None: `no_image` says why there is none.
    image: Option<String>,
    text: String,
}

fn card_image(href: &str, image: Option<&str>, alt: &str, no_image: &str) -> String {
    match image {
        Some(src) => format!("<a href=\"{href}\"><img class=\"bm\" src=\"{src}\" alt=\"{}\"></a>", esc(alt)),
        None => format!("<a href=\"{href}\"><div class=\"noimg\">{}</div></a>", esc(no_image)),
    }
}

/// A section of cards, or the reason it has none.
fn card_list(id: &str, cards: Result<Vec<Card>, &String>, no_image: &str) -> String {
    let cards = match cards {
        Ok(c) => c,
        Err(e) => return format!("<div class=\"err\" id=\"{id}\">{}</div>", esc(e)),
    };
    if cards.is_empty() {
        return format!("<p class=\"muted\" id=\"{id}\">No scan matches.</p>");
    }
    let mut b = format!("<div class=\"cards\" id=\"{id}\">");
    for c in cards {
        let _ = write!(
            b,
            "<div class=\"card{cls}\" data-rank=\"{rank}\" data-id=\"{cid}\" data-similarity=\"{sim}\">{img}<b>#{rank}</b> similarity {sim:.4}{me}<br>{text}</div>",
            cls = if c.own { " self" } else { "" },
            rank = c.rank,
            cid = c.id,
            sim = c.similarity,
            img = card_image(&c.href, c.image.as_deref(), &format!("#{}", c.rank), no_image),
            me = if c.own { " (itself)" } else { "" },
            text = c.text,
        );
    }
    b += "</div>";
    b
}

fn cards(id: &str, q: &Match, matches: &Result<Vec<Match>, String>) -> String {
    let cards = matches.as_ref().map(|ms| {
        ms.iter()
            .enumerate()
            .map(|(i, m)| Card {
                rank: i + 1,
                id: m.scan_id,
                similarity: m.similarity,
                own: m.scan_id == q.scan_id,
                href: format!("/scan/{}/{}", m.log_id, m.seq),
                image: Some(png_url(m.log_id, m.seq, None)),
                text: format!(
                    "<a href=\"/log/{log}\">log {log}</a> {file}<br>scan <a href=\"/scan/{log}/{seq}\">{seq}</a> · t {t}<br>{dist}",
                    log = m.log_id,
                    seq = m.seq,
                    file = esc(file_of(m)),
                    t = time_text(m.stamp),
                    dist = distance(q, m),
                ),
            })
            .collect()
    });
    card_list(id, cards, "")
}

fn seconds(t: Option<std::time::SystemTime>) -> Option<f64> {
    t.and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok()).map(|d| d.as_secs_f64())
}

pub fn scan_page(v: &ScanView) -> String {
    let q = v.query;
    let mut b = format!("<h1>Scan {} of log {} · {}</h1>", q.seq, q.log_id, esc(file_of(q)));
    let pose = q.pose.map(|(x, y, t)| format!("pose x {x:.2} m, y {y:.2} m, θ {t:.2} rad")).unwrap_or_else(|| "no pose".into());
    let _ = write!(b, "<p class=\"muted\">t {} · {} · {} beams · topic {} · ", time_text(q.stamp), pose, q.beams, esc(q.topic.as_deref().unwrap_or("-")));
    let nav = |s: Option<i32>, text: &str| s.map(|s| format!("<a href=\"/scan/{}/{s}\">{text}</a>", q.log_id)).unwrap_or_else(|| format!("<span>{text}</span>"));
    let _ = write!(b, "{} · {} · <a href=\"/log/{}\">the log</a></p>", nav(v.neighbours.0, "← previous scan"), nav(v.neighbours.1, "next scan →"), q.log_id);
    let (first, last) = v.window.map(|w| (w.first.to_string(), w.last.to_string())).unwrap_or_default();
    let window = v.window.map(|w| format!(", beams {}–{} only", w.first, w.last)).unwrap_or_default();
    let _ = write!(
        b,
        "<div class=\"row\"><div><img class=\"bm\" id=\"query\" src=\"{src}\" width=\"256\" height=\"256\" alt=\"the query\"><br><span class=\"muted\">the bitmap the encoder sees{window}</span></div>\
         <div><form method=\"get\" action=\"/scan/{log}/{seq}\"><label>k <input name=\"k\" type=\"number\" min=\"1\" max=\"{max}\" value=\"{k}\"></label>\
         <label>beams from <input name=\"first\" type=\"number\" min=\"0\" max=\"{lastbeam}\" value=\"{first}\"></label><label>to <input name=\"last\" type=\"number\" min=\"0\" max=\"{lastbeam}\" value=\"{last}\"></label>\
         <label>pass gap (s) <input name=\"gap\" type=\"number\" min=\"0\" step=\"any\" value=\"{gap}\"></label><button>search</button>\
         <br><span class=\"muted\">Beams empty: the whole scan; else the partial scan of beams first..last (0 to {lastbeam}).</span></form></div></div>",
        src = png_url(q.log_id, q.seq, v.window),
        log = q.log_id,
        seq = q.seq,
        max = super::MAX_K,
        k = v.k,
        lastbeam = q.beams - 1,
        gap = v.gap,
    );
    let _ = write!(b, "<h2>The {} scans most like it (l2v_topk{window})</h2>", v.k);
    b += &cards("topk", q, v.frames);
    let _ = write!(
        b,
        "<h2>Where they are</h2><p class=\"muted\">Red: the query; orange: the top-k, numbered by rank; green: the passes, P1 the best, each its best scan (a dot) and the stretch of its log within {} s of it. Each log in its own frame (so distances are only given within the query's log).</p><div class=\"row\">",
        v.gap
    );
    for (log, poses) in v.trajectories {
        let mut marks = Vec::new();
        if *log == q.log_id {
            marks.push(Mark { seq: q.seq, label: "query".into(), class: "query", title: format!("the query, scan {}", q.seq) });
        }
        for (i, m) in v.frames.iter().flatten().enumerate() {
            if m.log_id == *log && m.scan_id != q.scan_id {
                marks.push(Mark { seq: m.seq, label: (i + 1).to_string(), class: "match", title: format!("#{} scan {}, similarity {:.4}", i + 1, m.seq, m.similarity) });
            }
        }
        // The query's mark drawn last, on top.
        marks.rotate_left(usize::from(*log == q.log_id));
        let passes: Vec<Pass> = v
            .episodes
            .iter()
            .flatten()
            .enumerate()
            .filter(|(_, m)| m.log_id == *log)
            .map(|(i, m)| Pass { seq: m.seq, rank: i + 1, stamp: seconds(m.stamp), gap: v.gap, title: format!("pass P{}: best scan {}, similarity {:.4}", i + 1, m.seq, m.similarity) })
            .collect();
        let name = v.frames.iter().flatten().chain(v.episodes.iter().flatten()).chain(std::iter::once(q)).find(|m| m.log_id == *log).map(file_of).unwrap_or("");
        let _ = write!(b, "<div><a href=\"/log/{log}\">log {log}</a> {}<br>{}</div>", esc(name), trajectory_svg(*log, poses, poses.len().div_ceil(150), &marks, &passes, 420.0, 320.0));
    }
    b += "</div>";
    let _ = write!(b, "<h2>Its {} best passes (l2v_topk_episodes, a pass = scans of one log at most {} s apart)</h2>", v.k, v.gap);
    b += &cards("episodes", q, v.episodes);
    layout(&format!("Scan {} of log {}", q.seq, q.log_id), &b)
}

/// A collection page's address: `/c/NAME` (+ `/rest`), carrying the columns it uses.
fn collection_url(c: &Collection, l: &Layout, rest: &str, query: &[(&str, &str)]) -> String {
    let mut q: Vec<String> = Vec::new();
    for (k, v) in [("log_column", l.log.as_deref()), ("time_column", l.time.as_deref())].into_iter().chain(query.iter().map(|(k, v)| (*k, Some(*v)))) {
        if let Some(v) = v {
            q.push(format!("{k}={}", url_part(v)));
        }
    }
    let q = if q.is_empty() { String::new() } else { format!("?{}", q.join("&amp;")) };
    format!("/c/{}{rest}{q}", url_part(&c.name))
}

fn seconds_text(t: Option<f64>) -> String {
    t.map(|t| format!("{t:.3}")).unwrap_or_else(|| "-".into())
}

fn names(ns: &[&str]) -> String {
    ns.iter().map(|n| format!("<code>{n}</code>")).collect::<Vec<_>>().join(", ")
}

/// Why a collection has no passes: it needs a time column.
pub fn no_time_text(c: &Collection) -> String {
    format!(
        "Collection {} has no time column, so its passes (l2v_topk_episodes) cannot be found: they need a number or timestamp column named {} (or name one: ?time_column=COLUMN).",
        c.name,
        TIME_NAMES.join(", ")
    )
}

/// What the collection's pages use, and which column is needed for what is missing.
fn layout_text(c: &Collection, l: &Layout) -> String {
    let type_of = |n: &str| c.columns.iter().find(|x| x.name == n).map(|x| esc(&x.type_name)).unwrap_or_default();
    let mut b = String::from("<ul id=\"layout\">");
    match &l.log {
        Some(n) => { let _ = write!(b, "<li id=\"log-column\">Grouped by the log column <code>{}</code> ({}).</li>", esc(n), type_of(n)); }
        None => { let _ = write!(b, "<li id=\"no-log-column\">No log column: the rows are one log. A column named {} (or <code>?log_column=COLUMN</code>) groups them by log.</li>", names(&LOG_NAMES)); }
    }
    match &l.time {
        Some(n) => { let _ = write!(b, "<li id=\"time-column\">Ordered by the time column <code>{}</code> ({}, shown in seconds{}).</li>", esc(n), type_of(n), if type_of(n).starts_with("timestamp") { " since the epoch" } else { "" }); }
        None => { let _ = write!(b, "<li id=\"no-time-column\">No time column: the rows are in <code>{}</code> order, and passes need one: a number or timestamp column named {} (or <code>?time_column=COLUMN</code>).</li>", esc(&c.id_column), names(&TIME_NAMES)); }
    }
    match l.ranges {
        Some(max) => { let _ = write!(b, "<li id=\"ranges\">Bitmaps drawn by <code>l2v_render</code> from {}{}.</li>", names(&RANGE_COLUMNS), if max { ", <code>range_max</code>" } else { " (no <code>range_max</code> column: 10 m)" }); }
        None => { let _ = write!(b, "<li id=\"no-ranges\">The embedding only: no bitmaps, as the table holds no ranges (columns {}, <code>range_max</code> optional, draw them).</li>", names(&RANGE_COLUMNS)); }
    }
    b += "</ul>";
    b
}

fn row_text(c: &Collection, l: &Layout, r: &Row) -> String {
    let log = match (&l.log, &r.log) {
        (Some(_), Some(g)) => format!("log <a href=\"{}\">{}</a> · ", collection_url(c, l, "", &[("log", g)]), esc(g)),
        (Some(_), None) => "no log · ".into(),
        (None, _) => String::new(),
    };
    let time = if l.time.is_some() { format!(" · t {}", seconds_text(r.time)) } else { String::new() };
    format!("{log}{} <a href=\"{}\">{}</a>{time}", esc(&c.id_column), collection_url(c, l, &format!("/{}", r.id), &[]), r.id)
}

fn row_image(c: &Collection, l: &Layout, r: &Row) -> Option<String> {
    r.has_ranges.then(|| collection_url(c, l, &format!("/{}/png", r.id), &[]))
}

fn no_image(l: &Layout) -> &'static str {
    if l.ranges.is_some() { "no ranges in this row" } else { "embedding only" }
}

pub fn collection_page(c: &Collection, l: &Layout, groups: &[Group], group: Option<&str>, rows: &[Row]) -> String {
    let mut b = format!(
        "<h1>Collection {}</h1><p class=\"muted\">{} rows · id column <code>{}</code> · embedding column <code>{}</code> · model {} · searched by <code>l2v_topk(query, k, {})</code></p>",
        esc(&c.name),
        c.rows.unwrap_or(0),
        esc(&c.id_column),
        esc(&c.embedding_column),
        esc(&c.model_id),
        esc(&c.regclass),
    );
    b += &layout_text(c, l);
    if l.log.is_some() {
        b += "<h2>Logs</h2><table id=\"groups\"><tr><th>log</th><th>rows</th><th>time span (s)</th></tr>";
        for g in groups {
            let name = match &g.log {
                Some(v) => format!("<a href=\"{}\">{}</a>", collection_url(c, l, "", &[("log", v)]), esc(v)),
                None => "<span class=\"muted\">NULL</span>".into(),
            };
            let span = match (g.start, g.end) {
                (Some(s), Some(e)) => format!("{s:.3} → {e:.3} ({:.1} s)", e - s),
                _ => "-".into(),
            };
            let _ = write!(b, "<tr class=\"group\" data-log=\"{}\" data-rows=\"{}\"><td>{name}</td><td>{}</td><td>{span}</td></tr>", esc(g.log.as_deref().unwrap_or("")), g.rows, g.rows);
        }
        b += "</table>";
    }
    let _ = write!(
        b,
        "<h2>{}</h2><div class=\"cards\" id=\"rows\">",
        match group {
            Some(g) => format!("Rows of log {} (<a href=\"{}\">all logs</a>)", esc(g), collection_url(c, l, "", &[])),
            None => "Rows along the collection".into(),
        }
    );
    for r in rows {
        let href = collection_url(c, l, &format!("/{}", r.id), &[]);
        let _ = write!(b, "<div class=\"card\" data-row=\"{}\">{}{}</div>", r.id, card_image(&href, row_image(c, l, r).as_deref(), &format!("row {}", r.id), no_image(l)), row_text(c, l, r));
    }
    b += "</div>";
    if rows.is_empty() {
        b += "<p class=\"muted\">The collection has no rows.</p>";
    }
    layout(&format!("Collection {}", c.name), &b)
}

pub struct RowView<'a> {
    pub collection: &'a Collection,
    pub layout: &'a Layout,
    pub row: &'a Row,
    pub k: i32,
    pub gap: f64,
    pub frames: &'a Result<Vec<Row>, String>,
    pub episodes: &'a Result<Vec<Row>, String>,
}

fn row_cards(v: &RowView, id: &str, rows: &Result<Vec<Row>, String>) -> String {
    let (c, l) = (v.collection, v.layout);
    let cards = rows.as_ref().map(|rs| {
        rs.iter()
            .enumerate()
            .map(|(i, r)| Card {
                rank: i + 1,
                id: r.id,
                similarity: r.similarity,
                own: r.id == v.row.id,
                href: collection_url(c, l, &format!("/{}", r.id), &[]),
                image: row_image(c, l, r),
                text: row_text(c, l, r),
            })
            .collect()
    });
    card_list(id, cards, no_image(l))
}

pub fn collection_row_page(v: &RowView) -> String {
    let (c, l, r) = (v.collection, v.layout, v.row);
    let mut b = format!("<h1>Row {} of collection {}</h1><p class=\"muted\">{} · <a href=\"{}\">the collection</a></p>", r.id, esc(&c.name), row_text(c, l, r), collection_url(c, l, "", &[]));
    b += &layout_text(c, l);
    let hidden: String = [("log_column", &l.log), ("time_column", &l.time)]
        .iter()
        .filter_map(|(k, v)| v.as_ref().map(|v| format!("<input type=\"hidden\" name=\"{k}\" value=\"{}\">", esc(v))))
        .collect();
    let _ = write!(
        b,
        "<div class=\"row\"><div>{img}</div><div><form method=\"get\" action=\"{action}\">{hidden}<label>k <input name=\"k\" type=\"number\" min=\"1\" max=\"{max}\" value=\"{k}\"></label>\
         {gap}<button>search</button></form></div></div>",
        img = match row_image(c, l, r) {
            Some(src) => format!("<img class=\"bm\" id=\"query\" src=\"{src}\" width=\"256\" height=\"256\" alt=\"the row's bitmap\">"),
            None => format!("<div class=\"noimg\" id=\"query\">{}</div>", no_image(l)),
        },
        action = esc(&format!("/c/{}/{}", url_part(&c.name), r.id)),
        max = super::MAX_K,
        k = v.k,
        // Passes need a time column.
        gap = if l.time.is_some() { format!("<label>pass gap <input name=\"gap\" type=\"number\" min=\"0\" step=\"any\" value=\"{}\"></label>", v.gap) } else { String::new() },
    );
    let _ = write!(b, "<h2>The {} rows most like it (l2v_topk(query, {}, {}))</h2>", v.k, v.k, esc(&c.regclass));
    b += &row_cards(v, "topk", v.frames);
    match &l.time {
        Some(t) => {
            let _ = write!(
                b,
                "<h2>Its {} best passes (l2v_topk_episodes, a pass = rows {} at most {} apart in <code>{}</code>)</h2>",
                v.k,
                match &l.log {
                    Some(g) => format!("of one <code>{}</code>", esc(g)),
                    None => "of the collection (no log column)".into(),
                },
                v.gap,
                esc(t)
            );
        }
        None => b += "<h2>Its best passes (l2v_topk_episodes)</h2>",
    }
    b += &row_cards(v, "episodes", v.episodes);
    layout(&format!("Row {} of {}", r.id, c.name), &b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_what_html_reads() {
        assert_eq!(esc("<a href=\"x\">'&'</a>"), "&lt;a href=&quot;x&quot;&gt;&#39;&amp;&#39;&lt;/a&gt;");
    }

    #[test]
    fn address_parts_escape_all_but_unreserved() {
        assert_eq!(url_part("public.my_scans-1~"), "public.my_scans-1~");
        assert_eq!(url_part("\"a/b\"; --&?#%é"), "%22a%2Fb%22%3B%20%2D%2D%26%3F%23%25%C3%A9".replace("%2D", "-"));
    }

    #[test]
    fn trajectory_is_north_up_with_equal_scales() {
        let poses = [Pose { seq: 0, x: 0.0, y: 0.0, stamp: Some(0.0) }, Pose { seq: 1, x: 10.0, y: 5.0, stamp: Some(20.0) }];
        let marks = [Mark { seq: 1, label: "1".into(), class: "match", title: "<b>".into() }];
        let svg = trajectory_svg(7, &poses, 1, &marks, &[], 220.0, 220.0);
        // 12 px of padding, 196 px for the 10 m of x: y = 5 m is 98 px up from the bottom.
        assert!(svg.contains("points=\"12.0,208.0 208.0,110.0 \""), "{svg}");
        assert!(svg.contains("<a href=\"/scan/7/1\"><circle class=\"match\" data-seq=\"1\" cx=\"208.0\" cy=\"110.0\""), "{svg}");
        assert!(svg.contains("<title>&lt;b&gt;</title>"));
        assert!(trajectory_svg(7, &[], 1, &[], &[], 10.0, 10.0).contains("No poses"));
    }

    #[test]
    fn a_pass_is_its_stretch_of_the_log_and_its_best_scan() {
        let poses: Vec<Pose> = (0..5).map(|i| Pose { seq: i, x: i as f64, y: 0.0, stamp: Some(10.0 * i as f64) }).collect();
        let pass = |gap| [Pass { seq: 2, rank: 1, stamp: Some(20.0), gap, title: "P1".into() }];
        let svg = trajectory_svg(3, &poses, 1, &[], &pass(10.0), 212.0, 212.0);
        // Scans 1..=3 are within 10 s of scan 2: x 1, 2, 3 m at 12 + 47 px each.
        assert!(svg.contains("<polyline class=\"pass\" data-seq=\"2\" points=\"59.0,200.0 106.0,200.0 153.0,200.0 \">"), "{svg}");
        assert!(svg.contains("<circle class=\"pass\" data-seq=\"2\" cx=\"106.0\" cy=\"200.0\""), "{svg}");
        assert!(trajectory_svg(3, &poses, 1, &[], &pass(0.0), 212.0, 212.0).contains("points=\"106.0,200.0 \""));
    }
}
