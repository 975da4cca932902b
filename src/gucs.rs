//! Settings (`SHOW l2v.*`). Paths to server files are superuser-only: a non-superuser must
//! not make the server read files of its choosing.

use pgrx::guc::{GucContext, GucFlags, GucRegistry, GucSetting};
use std::ffi::CString;

pub static MODEL_DIR: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static ONNXRUNTIME_LIBRARY: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static MODEL: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static MODEL_PATH: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static KERNEL: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static COLLECTION: GucSetting<Option<CString>> = GucSetting::<Option<CString>>::new(None);
pub static THREADS: GucSetting<i32> = GucSetting::<i32>::new(0);
pub static TOPK_DIRECT_READ: GucSetting<bool> = GucSetting::<bool>::new(true);
pub static CASCADE: GucSetting<bool> = GucSetting::<bool>::new(true);
pub static MALLOC_KEEP_MB: GucSetting<i32> = GucSetting::<i32>::new(16);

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
        c"l2v.kernel",
        c"Scoring kernel: auto, f32-scalar, f32-avx2, f32-avx512, bf16-avx512 or bf16-amx.",
        c"Every path gives the same exact answers (fast paths rescore in fp32 where their certified error bound could change the top k); auto (the default) picks the fastest this CPU has (AMX, else AVX512-BF16, else fp32) and turns to fp32 in a search where the fast bound rescores more than a quarter of the rows. A path the CPU lacks falls back to the best fp32 one.",
        &KERNEL,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_bool_guc(
        c"l2v.cascade",
        c"Rule rows out of an exact search by a certified truncated network first (monotone models).",
        c"On (the default), a model whose head is monotone (the built-in one) scores each row first with a fraction of its first layer's units, which bounds the full score from above with its rounding error certified; rows whose bound is below the running k-th score are skipped. Answers are the same on and off; other models ignore it.",
        &CASCADE,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_int_guc(
        c"l2v.malloc_keep_mb",
        c"Freed memory a backend keeps for reuse instead of returning it to the system (glibc's malloc), set when the library loads.",
        c"A search allocates ~1 MB of working memory; with glibc's default thresholds it went back to the system after each query and was faulted in again by the next, ~0.5 ms of a 2 ms anytime index scan at 1M rows. 16 (the default): allocations under 4 MB come from the backend's heap and up to 16 MB of free heap is kept (glibc's own adaptive thresholds go up to 32 and 64 MB). 0 leaves glibc's settings as they are. Read when a backend loads laser2vec: set it in postgresql.conf or with ALTER ROLE/DATABASE ... SET.",
        &MALLOC_KEEP_MB,
        0,
        1024,
        GucContext::Suset,
        GucFlags::UNIT_MB,
    );
    GucRegistry::define_int_guc(
        c"l2v.threads",
        c"Threads that score one exact search (l2v_topk, an l2v index's exact scan).",
        c"0 (the default) means the cores this server may use, at most 8. The threads only compute scores of rows the backend read (l2v_topk without an index: the backend reads the next batch while n - 1 threads score the last); answers are the same for every value.",
        &THREADS,
        0,
        l2v_core::parallel::MAX_THREADS as i32,
        GucContext::Userset,
        GucFlags::default(),
    );
    GucRegistry::define_bool_guc(
        c"l2v.topk_direct_read",
        c"Whether l2v_topk reads a collection directly (its l2v index's ordered scan, or its rows through the table access method) rather than through an SQL query.",
        c"On (the default) is faster and sees what a SELECT would (same snapshot, privileges and locks); tables where a SELECT does more (row-level security that applies to you, inheritance children) are read through SQL either way. Answers are the same.",
        &TOPK_DIRECT_READ,
        GucContext::Userset,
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

/// Makes `l2v.kernel` the process-wide scoring path, `l2v.cascade` its cascade setting and
/// `l2v.threads` its thread count
/// (called where scoring starts: l2v_topk and each l2v index scan); an unknown kernel name
/// is an ERROR listing the known ones.
pub fn apply_kernel() {
    use l2v_core::kernel::{set_kernel_path, KernelPath};
    let path = match get(&KERNEL) {
        None => KernelPath::Auto,
        Some(name) => KernelPath::from_name(name.trim()).unwrap_or_else(|| {
            crate::errors::raise(
                pgrx::PgSqlErrorCode::ERRCODE_INVALID_PARAMETER_VALUE,
                format!("l2v.kernel = '{name}' is not a kernel: use auto, f32-scalar, f32-avx2, f32-avx512, bf16-avx512 or bf16-amx"),
            )
        }),
    };
    set_kernel_path(path);
    l2v_core::cascade::set_enabled(CASCADE.get());
    l2v_core::parallel::set_threads(THREADS.get().max(0) as usize);
}

/// Applies `l2v.malloc_keep_mb` to this backend's malloc (once, as the library loads; see the
/// setting's description). glibc only: elsewhere malloc keeps its own behaviour.
pub fn apply_malloc_keep() {
    let keep = MALLOC_KEEP_MB.get();
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    if keep > 0 {
        // SAFETY: mallopt only changes two thresholds of glibc's allocator (no memory is
        // touched); setting them also ends glibc's adaptive adjustment of both, as intended.
        unsafe {
            libc::mallopt(libc::M_MMAP_THRESHOLD, (4 << 20).min(keep << 20));
            libc::mallopt(libc::M_TRIM_THRESHOLD, keep << 20);
        }
    }
    let _ = keep;
}
