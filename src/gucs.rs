//! Settings (`SHOW l2v.*`). Paths to server files are superuser-only: a non-superuser must
//! not make the server read files of its choosing.

use pgrx::guc::{GucContext, GucFlags, GucRegistry, GucSetting};
use std::ffi::CString;

pub static MODEL_DIR: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static ONNXRUNTIME_LIBRARY: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static MODEL: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static MODEL_PATH: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static COLLECTION: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);

pub fn init() {
    GucRegistry::define_string_guc(
        c"l2v.model_dir",
        c"Directory of a Laser2Vec model bundle (manifest.json, encoder.onnx, similarity.json).",
        c"Empty (the default) uses the bundle built into the extension.",
        &MODEL_DIR,
        GucContext::Suset,
        GucFlags::default(),
    );
    GucRegistry::define_string_guc(
        c"l2v.onnxruntime_library",
        c"Path of the ONNX Runtime shared library used by l2v_encode.",
        c"Empty (the default) means $libdir/laser2vec/libonnxruntime.so.1.32.0, where scripts/setup.sh installs it.",
        &ONNXRUNTIME_LIBRARY,
        GucContext::Suset,
        GucFlags::default(),
    );
    GucRegistry::define_string_guc(
        c"l2v.model",
        c"model_id of the model this session encodes and scores with when none is named.",
        c"Empty (the default) means the bundle of l2v.model_dir if set, else the built-in one. SELECT * FROM l2v_models() lists the installed models. Collections and l2v indexes are searched with the model they were made with.",
        &MODEL,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_string_guc(
        c"l2v.model_path",
        c"Directories (separated by ':') holding installed model bundles, one bundle per subdirectory.",
        c"Empty (the default) means $libdir/laser2vec/models.",
        &MODEL_PATH,
        GucContext::Suset,
        GucFlags::default(),
    );
    GucRegistry::define_string_guc(
        c"l2v.collection",
        c"Collection table l2v_topk searches when none is named.",
        c"A table registered with l2v_register_collection(); empty means the only registered one.",
        &COLLECTION,
        GucContext::Userset,
        GucFlags::default(),
    );
}

pub fn get(s: &GucSetting<Option<CString>>) -> Option<String> {
    s.get().map(|c| c.to_string_lossy().into_owned()).filter(|v| !v.trim().is_empty())
}
