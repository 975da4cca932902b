//! The viewer's pages: server-rendered HTML, no JavaScript; bitmaps are `<img>`s of
//! `/png/LOG/SEQ` (PNG), trajectories inline SVG whose points link to their scans.

use super::data::{Log, Pose};
use crate::query::{time_text, Match};
use l2v_core::scan::Window;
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
.err{background:#fff;border:1px solid #d33;border-radius:5px;padding:1em;max-width:50em}
.muted{color:#777}
";

fn layout(title: &str, body: &str) -> String {
    format!(
        "<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\"><title>{} · laser2vec</title><style>{STYLE}</style></head>\n<body><nav><a href=\"/\">laser2vec logs</a></nav>\n{body}\n</body></html>\n",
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

pub fn index_page(logs: Option<&[Log]>) -> String {
    let Some(logs) = logs else {
        return layout(
            "No logs",
            "<h1>No logs</h1><p>This database has no <code>l2v_logs</code>/<code>l2v_scans</code> yet: ingest a log with <code>l2v ingest FILE --db URL</code>.</p>",
        );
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
    layout("Logs", &b)
}

/// A point of interest on a trajectory: the query or a match, with its label.
pub struct Mark {
    pub seq: i32,
    pub label: String,
    pub class: &'static str,
    pub title: String,
}

/// A log's trajectory as SVG: its path, every `link_every`-th scan a link to its page, the
/// marks on top. North up (y flipped), equal scales.
pub fn trajectory_svg(log: i64, poses: &[Pose], link_every: usize, marks: &[Mark], width: f64, height: f64) -> String {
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
    b += &trajectory_svg(l.id, poses, poses.len().div_ceil(400), &[], 720.0, 520.0);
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
    /// Each log's poses: the query's log first, then the matches' logs.
    pub trajectories: &'a [(i64, Vec<Pose>)],
    pub neighbours: (Option<i32>, Option<i32>),
}

fn file_of(m: &Match) -> &str {
    std::path::Path::new(&m.path).file_name().and_then(|f| f.to_str()).unwrap_or(&m.path)
}

/// The distance between two scans' positions, where both have poses in one log (one map
/// frame); other logs' frames are not comparable.
fn distance(q: &Match, m: &Match) -> Option<f64> {
    match (q.pose, m.pose) {
        (Some((qx, qy, _)), Some((mx, my, _))) if q.log_id == m.log_id => Some(((qx - mx).powi(2) + (qy - my).powi(2)).sqrt()),
        _ => None,
    }
}

fn cards(id: &str, q: &Match, matches: &Result<Vec<Match>, String>) -> String {
    let ms = match matches {
        Ok(ms) => ms,
        Err(e) => return format!("<div class=\"err\" id=\"{id}\">{}</div>", esc(e)),
    };
    if ms.is_empty() {
        return format!("<p class=\"muted\" id=\"{id}\">No scan matches.</p>");
    }
    let mut b = format!("<div class=\"cards\" id=\"{id}\">");
    for (i, m) in ms.iter().enumerate() {
        let me = m.scan_id == q.scan_id;
        let dist = distance(q, m).map(|d| format!("{d:.2} m away")).unwrap_or_else(|| "-".into());
        let _ = write!(
            b,
            "<div class=\"card{cls}\" data-rank=\"{rank}\" data-id=\"{sid}\" data-similarity=\"{sim}\"><a href=\"/scan/{log}/{seq}\"><img class=\"bm\" src=\"{src}\" alt=\"scan {seq}\"></a>\
             <b>#{rank}</b> similarity {sim:.4}{me}<br><a href=\"/log/{log}\">log {log}</a> {file}<br>scan <a href=\"/scan/{log}/{seq}\">{seq}</a> · t {t}<br>{dist}</div>",
            cls = if me { " self" } else { "" },
            rank = i + 1,
            sid = m.scan_id,
            sim = m.similarity,
            log = m.log_id,
            seq = m.seq,
            src = png_url(m.log_id, m.seq, None),
            me = if me { " (itself)" } else { "" },
            file = esc(file_of(m)),
            t = time_text(m.stamp),
        );
    }
    b += "</div>";
    b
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
    b += "<h2>Where they are</h2><p class=\"muted\">Red: the query; orange: the top-k, numbered by rank. Each log in its own frame.</p><div class=\"row\">";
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
        let name = v.frames.iter().flatten().chain(std::iter::once(q)).find(|m| m.log_id == *log).map(file_of).unwrap_or("");
        let _ = write!(b, "<div><a href=\"/log/{log}\">log {log}</a> {}<br>{}</div>", esc(name), trajectory_svg(*log, poses, poses.len().div_ceil(150), &marks, 420.0, 320.0));
    }
    b += "</div>";
    let _ = write!(b, "<h2>Its {} best passes (l2v_topk_episodes, a pass = scans of one log at most {} s apart)</h2>", v.k, v.gap);
    b += &cards("episodes", q, v.episodes);
    layout(&format!("Scan {} of log {}", q.seq, q.log_id), &b)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn escapes_what_html_reads() {
        assert_eq!(esc("<a href=\"x\">'&'</a>"), "&lt;a href=&quot;x&quot;&gt;&#39;&amp;&#39;&lt;/a&gt;");
    }

    #[test]
    fn trajectory_is_north_up_with_equal_scales() {
        let poses = [Pose { seq: 0, x: 0.0, y: 0.0 }, Pose { seq: 1, x: 10.0, y: 5.0 }];
        let marks = [Mark { seq: 1, label: "1".into(), class: "match", title: "<b>".into() }];
        let svg = trajectory_svg(7, &poses, 1, &marks, 220.0, 220.0);
        // 12 px of padding, 196 px for the 10 m of x: y = 5 m is 98 px up from the bottom.
        assert!(svg.contains("points=\"12.0,208.0 208.0,110.0 \""), "{svg}");
        assert!(svg.contains("<a href=\"/scan/7/1\"><circle class=\"match\" data-seq=\"1\" cx=\"208.0\" cy=\"110.0\""), "{svg}");
        assert!(svg.contains("<title>&lt;b&gt;</title>"));
        assert!(trajectory_svg(7, &[], 1, &[], 10.0, 10.0).contains("No poses"));
    }
}
