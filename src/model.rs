//! Model bundles inside a backend, side by side and addressed by `model_id`: the bundle
//! built into the extension, the one `l2v.model_dir` names (superuser), and every bundle
//! installed under `l2v.model_path` (each in its own directory; default
//! `$libdir/laser2vec/models`). Embeddings of two models are not comparable, so whatever
//! holds embeddings records its model (a collection in `l2v_collections`, an `l2v` index in
//! its meta page) and is searched with that model, never silently another.
//!
//! The session's model (`l2v.model`; empty = `l2v.model_dir`'s bundle if set, else the
//! built-in one) is what `l2v_encode`, `l2v_similarity` and `<~>` use when no model is
//! named. Bundles are loaded on first use and kept for the life of the backend.

use crate::gucs;
use l2v_core::bundle::Bundle;
use l2v_core::encoder::{Encoder, RUNTIME_FILE};
use pgrx::prelude::*;
use std::cell::RefCell;
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::rc::Rc;

pub struct Loaded {
    pub bundle: Bundle,
    encoder: Option<Encoder>,
}

pub type Model = Rc<RefCell<Loaded>>;

/// Where a bundle comes from.
#[derive(Clone, PartialEq)]
enum Source {
    BuiltIn,
    Dir(PathBuf),
}

#[derive(Default)]
struct Cache {
    /// Loaded bundles by source (a directory's contents are read once per backend).
    loaded: HashMap<String, Model>,
    /// Look-ups by model_id and of the session's model, valid for the settings they were
    /// made under (`l2v.model_dir`, `l2v.model_path`, and for the session's, `l2v.model`):
    /// scoring calls these once per row, so they must not touch the file system.
    settings: (Option<String>, Option<String>),
    by_id: HashMap<String, Model>,
    current: Option<(Option<String>, Model)>,
    /// model_id → source of the installed bundles, for the `l2v.model_path` value it was
    /// scanned with.
    installed: Option<(String, Vec<(String, PathBuf)>)>,
}

thread_local! {
    static CACHE: RefCell<Cache> = RefCell::new(Cache::default());
}

fn model_error(msg: String) -> ! {
    crate::errors::raise(PgSqlErrorCode::ERRCODE_CONFIG_FILE_ERROR, msg)
}

fn key(s: &Source) -> String {
    match s {
        Source::BuiltIn => "built-in".into(),
        Source::Dir(d) => d.display().to_string(),
    }
}

fn load(source: &Source) -> Model {
    let k = key(source);
    if let Some(m) = CACHE.with(|c| c.borrow().loaded.get(&k).cloned()) {
        return m;
    }
    let bundle = match source {
        Source::Dir(d) => Bundle::from_dir(d).unwrap_or_else(|e| {
            if gucs::get(&gucs::MODEL_DIR).as_deref() == Some(&k) {
                model_error(format!("{e} (check the setting l2v.model_dir = '{k}')"))
            }
            model_error(format!("{e} (an installed bundle, {k}: check the setting l2v.model_path)"))
        }),
        Source::BuiltIn => match Bundle::built_in() {
            Some(Ok(b)) => b,
            Some(Err(e)) => model_error(format!("built-in {e}")),
            None => model_error("this build of laser2vec has no built-in model bundle; set l2v.model_dir to a bundle directory".into()),
        },
    };
    let m = Rc::new(RefCell::new(Loaded { bundle, encoder: None }));
    CACHE.with(|c| c.borrow_mut().loaded.insert(k, m.clone()));
    m
}

/// The directories of `l2v.model_path` (default `$libdir/laser2vec/models`).
fn model_path() -> (String, Vec<PathBuf>) {
    let v = gucs::get(&gucs::MODEL_PATH).unwrap_or_else(|| default_models_dir().display().to_string());
    let dirs = v.split(':').map(str::trim).filter(|s| !s.is_empty()).map(PathBuf::from).collect();
    (v, dirs)
}

/// `model_id` of a bundle directory, from its manifest alone (the files are checked when
/// the bundle is loaded).
fn manifest_model_id(dir: &Path) -> Option<String> {
    let bytes = std::fs::read(dir.join("manifest.json")).ok()?;
    let v: serde_json::Value = serde_json::from_slice(&bytes).ok()?;
    v.get("model_id")?.as_str().map(str::to_owned)
}

/// Installed bundles (model_id, directory), sorted by directory; rescanned when
/// `l2v.model_path` changes or `rescan` is asked (a model_id not found yet).
fn installed(rescan: bool) -> Vec<(String, PathBuf)> {
    let (value, dirs) = model_path();
    if !rescan {
        if let Some(list) = CACHE.with(|c| c.borrow().installed.as_ref().filter(|(v, _)| *v == value).map(|(_, l)| l.clone())) {
            return list;
        }
    }
    let mut list = Vec::new();
    for d in dirs {
        let Ok(entries) = std::fs::read_dir(&d) else { continue };
        let mut subdirs: Vec<PathBuf> = entries.filter_map(|e| e.ok().map(|e| e.path())).filter(|p| p.is_dir()).collect();
        subdirs.sort();
        for s in subdirs {
            if let Some(id) = manifest_model_id(&s) {
                list.push((id, s));
            }
        }
    }
    CACHE.with(|c| c.borrow_mut().installed = Some((value, list.clone())));
    list
}

fn model_dir() -> Option<PathBuf> {
    gucs::get(&gucs::MODEL_DIR).map(PathBuf::from)
}

/// The source of the default model when `l2v.model` is empty.
fn default_source() -> Source {
    model_dir().map(Source::Dir).unwrap_or(Source::BuiltIn)
}

/// The source holding `model_id`: `l2v.model_dir`'s bundle, the built-in one, or an
/// installed one, in that order; None if none has it.
fn find(model_id: &str) -> Option<Source> {
    if let Some(d) = model_dir() {
        if manifest_model_id(&d).as_deref() == Some(model_id) {
            return Some(Source::Dir(d));
        }
    }
    if Bundle::built_in_model_id().as_deref() == Some(model_id) {
        return Some(Source::BuiltIn);
    }
    let hit = |l: Vec<(String, PathBuf)>| l.into_iter().find(|(id, _)| id == model_id).map(|(_, d)| Source::Dir(d));
    hit(installed(false)).or_else(|| hit(installed(true)))
}

/// Drops the look-ups made under other `l2v.model_dir` / `l2v.model_path` values.
fn check_settings(c: &mut Cache) {
    let now = (gucs::get(&gucs::MODEL_DIR), gucs::get(&gucs::MODEL_PATH));
    if c.settings != now {
        c.settings = now;
        c.by_id.clear();
        c.current = None;
    }
}

/// The bundle with this `model_id`, None if it is not installed.
pub fn try_get(model_id: &str) -> Option<Model> {
    let hit = CACHE.with(|c| {
        let mut c = c.borrow_mut();
        check_settings(&mut c);
        c.by_id.get(model_id).cloned()
    });
    if hit.is_some() {
        return hit;
    }
    let m = load(&find(model_id)?);
    CACHE.with(|c| c.borrow_mut().by_id.insert(model_id.to_owned(), m.clone()));
    Some(m)
}

/// How to get a model that is not installed.
pub fn install_hint(model_id: &str) -> String {
    format!(
        "See the installed models with SELECT model_id FROM l2v_models(). Install the bundle {model_id} under {} (l2v.model_path), or re-encode the data with an installed model (l2v reencode).",
        model_path().1.first().map(|p| p.display().to_string()).unwrap_or_default()
    )
}

/// The bundle with this `model_id`; an ERROR naming what to do when it is not installed.
pub fn get(model_id: &str) -> Model {
    try_get(model_id).unwrap_or_else(|| {
        crate::errors::raise_hint(PgSqlErrorCode::ERRCODE_UNDEFINED_OBJECT, format!("model {model_id} is not installed"), &install_hint(model_id))
    })
}

/// The session's model: `l2v.model`, else `l2v.model_dir`'s bundle, else the built-in one.
pub fn current() -> Model {
    let want = gucs::get(&gucs::MODEL);
    let hit = CACHE.with(|c| {
        let mut c = c.borrow_mut();
        check_settings(&mut c);
        c.current.as_ref().filter(|(k, _)| *k == want).map(|(_, m)| m.clone())
    });
    if let Some(m) = hit {
        return m;
    }
    let m = match &want {
        Some(id) => get(id),
        None => load(&default_source()),
    };
    CACHE.with(|c| c.borrow_mut().current = Some((want, m.clone())));
    m
}

/// `model_id` of the session's model.
pub fn current_id() -> String {
    current().borrow().bundle.model_id().to_owned()
}

/// What fixes the order a model scores rows in: its model_id and the sha256 of its
/// similarity weights, so a bundle installed again under the same id with other weights
/// (another `l2v.model_dir`, a replaced directory in a new backend) differs too.
pub fn fingerprint(m: &Model) -> String {
    let m = m.borrow();
    format!("{} (similarity sha256 {})", m.bundle.model_id(), m.bundle.manifest.files.similarity.sha256)
}

/// A model named in a call, or the session's when None.
pub fn named(model_id: Option<&str>) -> Model {
    match model_id {
        Some(id) => get(id),
        None => current(),
    }
}

/// Every bundle this backend can use: (model_id, source, manifest), the built-in one first,
/// then `l2v.model_dir`'s, then the installed ones. A directory whose manifest does not
/// parse is left out (loading it by id would report why).
pub fn catalog() -> Vec<(String, String, serde_json::Value)> {
    let mut out = Vec::new();
    let manifest = |d: &Path| -> Option<serde_json::Value> { serde_json::from_slice(&std::fs::read(d.join("manifest.json")).ok()?).ok() };
    if let Some(Ok(b)) = Bundle::built_in() {
        out.push((b.model_id().to_owned(), "built-in".to_owned(), b.manifest_json.clone()));
    }
    let mut dirs: Vec<PathBuf> = model_dir().into_iter().collect();
    dirs.extend(installed(true).into_iter().map(|(_, d)| d));
    for d in dirs {
        if let Some(m) = manifest(&d) {
            if let Some(id) = m.get("model_id").and_then(|v| v.as_str()).map(str::to_owned) {
                if !out.iter().any(|(i, s, _)| *i == id && *s == d.display().to_string()) {
                    out.push((id, d.display().to_string(), m));
                }
            }
        }
    }
    out
}

fn pkglib_dir() -> PathBuf {
    // SAFETY: pkglib_path is a NUL-terminated path PostgreSQL sets at start-up.
    let libdir = unsafe { std::ffi::CStr::from_ptr(std::ptr::addr_of!(pg_sys::pkglib_path).cast()) };
    PathBuf::from(libdir.to_string_lossy().into_owned()).join("laser2vec")
}

/// Default place of installed bundles: `$libdir/laser2vec/models/`.
pub fn default_models_dir() -> PathBuf {
    pkglib_dir().join("models")
}

/// Default place of the ONNX Runtime library: `$libdir/laser2vec/`.
pub fn runtime_library() -> PathBuf {
    if let Some(p) = gucs::get(&gucs::ONNXRUNTIME_LIBRARY) {
        return PathBuf::from(p);
    }
    pkglib_dir().join(RUNTIME_FILE)
}

impl Loaded {
    pub fn encoder(&mut self) -> &mut Encoder {
        if self.encoder.is_none() {
            let lib = runtime_library();
            let enc = Encoder::load(&lib, &self.bundle.encoder_onnx).unwrap_or_else(|e| match e {
                // Only a runtime that cannot be loaded is an installation problem.
                l2v_core::Error::Runtime(_) => model_error(format!(
                    "{e}; install it with scripts/setup.sh or point the setting l2v.onnxruntime_library at {RUNTIME_FILE}"
                )),
                e => model_error(e.to_string()),
            });
            self.encoder = Some(enc);
        }
        self.encoder.as_mut().expect("just loaded")
    }
}
