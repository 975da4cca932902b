//! `l2v check-bundle DIR`: load a model bundle the way the extension does (manifest,
//! sha256 of each file, ONNX Runtime) and check that it reproduces the PyTorch outputs its
//! `reference.json` records — bitmaps exactly, embeddings and similarities within 1e-4.

use l2v_core::bitmap::rasterize;
use l2v_core::bundle::Bundle;
use l2v_core::embedding::Embedding;
use l2v_core::encoder::Encoder;
use l2v_core::scan::Scan;
use serde_json::Value;
use std::io::Write;
use std::path::Path;

pub const TOLERANCE: f32 = 1e-4;

fn field<'v>(v: &'v Value, k: &str) -> Result<&'v Value, String> {
    v.get(k).ok_or_else(|| format!("reference.json: missing \"{k}\""))
}

fn num(v: &Value, k: &str) -> Result<f64, String> {
    field(v, k)?.as_f64().ok_or_else(|| format!("reference.json: \"{k}\" is not a number"))
}

fn floats(v: &Value, k: &str) -> Result<Vec<f32>, String> {
    serde_json::from_value(field(v, k)?.clone()).map_err(|e| format!("reference.json: \"{k}\": {e}"))
}

pub fn run(dir: &Path, onnxruntime: &Path, out: &mut impl Write) -> Result<(), String> {
    let bundle = Bundle::from_dir(dir).map_err(|e| e.to_string())?;
    let mut encoder = Encoder::load(onnxruntime, &bundle.encoder_onnx).map_err(|e| e.to_string())?;
    let text = std::fs::read(dir.join("reference.json")).map_err(|e| format!("{}/reference.json: {e}", dir.display()))?;
    let reference: Value = serde_json::from_slice(&text).map_err(|e| format!("reference.json: {e}"))?;
    let scans = field(&reference, "scans")?.as_array().ok_or("reference.json: \"scans\" is not a list")?;
    let (mut worst_embedding, mut embeddings) = (0f32, Vec::new());
    for (i, s) in scans.iter().enumerate() {
        // The extension receives angles and range_max as float4: so does this check.
        let scan = Scan::new(floats(s, "ranges")?, num(s, "angle_min")? as f32 as f64, num(s, "angle_increment")? as f32 as f64, num(s, "range_max")? as f32 as f64)
            .map_err(|e| format!("reference scan {i}: {e}"))?;
        let window = scan.window(num(s, "first_beam")? as i64, num(s, "last_beam")? as i64).map_err(|e| e.to_string())?;
        let bm = rasterize(&scan, Some(window));
        let want_sha = field(s, "bitmap_sha256")?.as_str().unwrap_or_default();
        if bm.sha256_hex() != want_sha {
            return Err(format!("reference scan {i}: bitmap sha256 {} differs from training's {want_sha}", bm.sha256_hex()));
        }
        let got = encoder.encode(&[&bm]).map_err(|e| e.to_string())?[0];
        let want = floats(s, "embedding")?;
        let err = got.0.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        if want.len() != got.0.len() || err > TOLERANCE {
            return Err(format!("reference scan {i}: embedding differs from PyTorch by {err} (tolerance {TOLERANCE})"));
        }
        worst_embedding = worst_embedding.max(err);
        embeddings.push(got);
    }
    let mut worst_similarity = 0f32;
    let pairs = field(&reference, "pairs")?.as_array().ok_or("reference.json: \"pairs\" is not a list")?;
    for p in pairs {
        let pick = |k: &str| -> Result<&Embedding, String> {
            let i = num(p, k)? as usize;
            embeddings.get(i).ok_or_else(|| format!("reference pair names scan {i}, there are {}", embeddings.len()))
        };
        let got = bundle.similarity.similarity(pick("a")?, pick("b")?);
        let err = (got - num(p, "similarity")? as f32).abs();
        if err > TOLERANCE {
            return Err(format!("reference pair {p}: similarity {got} differs from PyTorch by {err}"));
        }
        worst_similarity = worst_similarity.max(err);
    }
    writeln!(
        out,
        "{{\"model_id\":\"{}\",\"scans\":{},\"pairs\":{},\"max_embedding_error\":{worst_embedding},\"max_similarity_error\":{worst_similarity}}}",
        bundle.model_id(),
        scans.len(),
        pairs.len()
    )
    .map_err(|e| e.to_string())
}
