#![no_main]
libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    l2v_fuzz::log(l2v_core::readers::LogFormat::Mcap, data);
});
