//! The model bundle (`models/`, contract in `docs/model-bundle.md`): encoder ONNX,
//! similarity weights and a manifest that names them by sha256.
//!
//! The bundle shipped in `models/` at build time is compiled into the binary, so the
//! extension finds it with no step after install; a directory can replace it.

use crate::error::{Error, Result};
use crate::similarity::SimilarityMlp;
use crate::util::sha256_hex;
use serde::Deserialize;
use std::path::Path;

pub const FORMAT_VERSION: u64 = 1;

#[derive(Deserialize, Clone, Debug)]
pub struct FileRef {
    pub path: String,
    pub sha256: String,
}

#[derive(Deserialize, Clone, Debug)]
pub struct BitmapParams {
    pub format: String,
    pub size: usize,
    pub range_m: f64,
    pub pixel_m: f64,
}

#[derive(Deserialize, Clone, Debug)]
pub struct Files {
    pub encoder: FileRef,
    pub similarity: FileRef,
}

#[derive(Deserialize, Clone, Debug)]
pub struct Manifest {
    pub format_version: u64,
    pub model_id: String,
    pub bitmap: BitmapParams,
    pub embedding_dim: usize,
    pub files: Files,
    pub epsilon: Option<f64>,
}

pub struct Bundle {
    pub manifest: Manifest,
    /// The manifest as written, for `l2v_model_info()`.
    pub manifest_json: serde_json::Value,
    pub encoder_onnx: Vec<u8>,
    pub similarity: SimilarityMlp,
    /// Where it came from: "built-in" or a directory.
    pub source: String,
}

fn check_file(name: &str, f: &FileRef, bytes: &[u8]) -> Result<()> {
    let got = sha256_hex(bytes);
    if got != f.sha256 {
        return Err(Error::Model(format!("{name} file {} has sha256 {got}, the manifest says {}", f.path, f.sha256)));
    }
    Ok(())
}

impl Bundle {
    /// Checks a bundle given as bytes: manifest fields, sha256 of each file, the bitmap
    /// parameters this build rasterizes with.
    pub fn from_parts(manifest_bytes: &[u8], encoder_onnx: Vec<u8>, similarity_json: &[u8], source: String) -> Result<Self> {
        let manifest_json: serde_json::Value =
            serde_json::from_slice(manifest_bytes).map_err(|e| Error::Model(format!("manifest.json: {e}")))?;
        let manifest: Manifest =
            serde_json::from_value(manifest_json.clone()).map_err(|e| Error::Model(format!("manifest.json: {e}")))?;
        if manifest.format_version != FORMAT_VERSION {
            return Err(Error::Model(format!("manifest format_version {} (this build reads {FORMAT_VERSION})", manifest.format_version)));
        }
        let b = &manifest.bitmap;
        if b.format != crate::bitmap::FORMAT || b.size != crate::bitmap::SIZE || b.range_m != crate::bitmap::RANGE_M || b.pixel_m != crate::bitmap::PIXEL_M {
            return Err(Error::Model(format!("manifest bitmap {b:?} differs from this build's {}", crate::bitmap::FORMAT)));
        }
        if manifest.embedding_dim != crate::embedding::DIM {
            return Err(Error::Model(format!("manifest embedding_dim {} (this build: {})", manifest.embedding_dim, crate::embedding::DIM)));
        }
        check_file("encoder", &manifest.files.encoder, &encoder_onnx)?;
        check_file("similarity", &manifest.files.similarity, similarity_json)?;
        let similarity = SimilarityMlp::from_json(similarity_json)?;
        Ok(Bundle { manifest, manifest_json, encoder_onnx, similarity, source })
    }

    pub fn from_dir(dir: &Path) -> Result<Self> {
        let read = |name: &str| -> Result<Vec<u8>> {
            let p = dir.join(name);
            std::fs::read(&p).map_err(|e| Error::Model(format!("{}: {e}", p.display())))
        };
        let manifest_bytes = read("manifest.json")?;
        let manifest: Manifest =
            serde_json::from_slice(&manifest_bytes).map_err(|e| Error::Model(format!("{}/manifest.json: {e}", dir.display())))?;
        let enc = read(&manifest.files.encoder.path)?;
        let sim = read(&manifest.files.similarity.path)?;
        Self::from_parts(&manifest_bytes, enc, &sim, dir.display().to_string())
    }

    /// The bundle compiled in from `models/` (None when the build had none).
    pub fn built_in() -> Option<Result<Self>> {
        built_in::parts().map(|(m, e, s)| Self::from_parts(m, e.to_vec(), s, "built-in".into()))
    }

    pub fn model_id(&self) -> &str {
        &self.manifest.model_id
    }

    /// `model_id` of the built-in bundle from its manifest alone (no file is hashed), for
    /// finding a bundle by id cheaply; None without a built-in bundle or if it is damaged.
    pub fn built_in_model_id() -> Option<String> {
        static ID: std::sync::OnceLock<Option<String>> = std::sync::OnceLock::new();
        ID.get_or_init(|| {
            let (m, _, _) = built_in::parts()?;
            serde_json::from_slice::<Manifest>(m).ok().map(|m| m.model_id)
        })
        .clone()
    }
}

#[cfg(l2v_built_in_bundle)]
mod built_in {
    pub fn parts() -> Option<(&'static [u8], &'static [u8], &'static [u8])> {
        Some((
            include_bytes!(concat!(env!("L2V_MODELS_DIR"), "/manifest.json")),
            include_bytes!(concat!(env!("L2V_MODELS_DIR"), "/encoder.onnx")),
            include_bytes!(concat!(env!("L2V_MODELS_DIR"), "/similarity.json")),
        ))
    }
}

#[cfg(not(l2v_built_in_bundle))]
mod built_in {
    pub fn parts() -> Option<(&'static [u8], &'static [u8], &'static [u8])> {
        None
    }
}
