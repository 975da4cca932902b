#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    l2v_fuzz::embedding_text(data);
});
