//! The model bundle and ONNX Runtime inside a backend: loaded on first use, kept for the
//! life of the backend, reloaded when `l2v.model_dir` changes.

use crate::gucs;
use l2v_core::bundle::Bundle;
use l2v_core::encoder::{Encoder, RUNTIME_FILE};
use pgrx::prelude::*;
use std::cell::RefCell;
use std::path::PathBuf;
use std::rc::Rc;

pub struct Loaded {
    pub bundle: Bundle,
    dir: Option<String>,
    encoder: Option<Encoder>,
}

thread_local! {
    static MODEL: RefCell<Option<Rc<RefCell<Loaded>>>> = const { RefCell::new(None) };
}

fn model_error(msg: String) -> ! {
    crate::errors::raise(PgSqlErrorCode::ERRCODE_CONFIG_FILE_ERROR, msg)
}

/// The bundle in force: `l2v.model_dir` when set, else the one built in.
pub fn current() -> Rc<RefCell<Loaded>> {
    let dir = gucs::get(&gucs::MODEL_DIR);
    MODEL.with(|m| {
        if let Some(l) = m.borrow().as_ref() {
            if l.borrow().dir == dir {
                return l.clone();
            }
        }
        let bundle = match &dir {
            Some(d) => Bundle::from_dir(std::path::Path::new(d))
                .unwrap_or_else(|e| model_error(format!("{e} (check the setting l2v.model_dir = '{d}')"))),
            None => match Bundle::built_in() {
                Some(Ok(b)) => b,
                Some(Err(e)) => model_error(format!("built-in {e}")),
                None => model_error("this build of laser2vec has no built-in model bundle; set l2v.model_dir to a bundle directory".into()),
            },
        };
        let l = Rc::new(RefCell::new(Loaded { bundle, dir: dir.clone(), encoder: None }));
        *m.borrow_mut() = Some(l.clone());
        l
    })
}

/// Default place of the ONNX Runtime library: `$libdir/laser2vec/`.
pub fn runtime_library() -> PathBuf {
    if let Some(p) = gucs::get(&gucs::ONNXRUNTIME_LIBRARY) {
        return PathBuf::from(p);
    }
    let libdir = unsafe { std::ffi::CStr::from_ptr(std::ptr::addr_of!(pg_sys::pkglib_path).cast()) };
    PathBuf::from(libdir.to_string_lossy().into_owned()).join("laser2vec").join(RUNTIME_FILE)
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
