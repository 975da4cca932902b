// Compiles the shipped model bundle (models/ at the workspace root) into the crate when it
// is there, so the extension needs no file beside it; without one, a bundle directory must
// be named at run time.
fn main() {
    println!("cargo::rustc-check-cfg=cfg(l2v_built_in_bundle)");
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../models");
    for f in ["manifest.json", "encoder.onnx", "similarity.json"] {
        println!("cargo::rerun-if-changed={}", dir.join(f).display());
    }
    if ["manifest.json", "encoder.onnx", "similarity.json"].iter().all(|f| dir.join(f).is_file()) {
        println!("cargo::rustc-cfg=l2v_built_in_bundle");
        println!("cargo::rustc-env=L2V_MODELS_DIR={}", dir.canonicalize().unwrap().display());
    }
}
