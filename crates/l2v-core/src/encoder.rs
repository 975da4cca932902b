//! The compression network at inference: the VAE encoder's mean head, run by ONNX Runtime
//! (loaded at run time from a library file, so a missing library is an error to report,
//! never a crash).

use crate::bitmap::{Bitmap, SIZE};
use crate::embedding::{Embedding, DIM};
use crate::error::{Error, Result};
use ort::session::Session;
use ort::value::Tensor;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// The ONNX Runtime release the bundle is tested with (from the PyPI `onnxruntime` wheel).
pub const RUNTIME_FILE: &str = "libonnxruntime.so.1.32.0";

pub struct Encoder {
    session: Session,
    _env: Arc<ort::environment::Environment>,
}

/// ONNX Runtime allows one environment per process: it is created once, from the first
/// library loaded, and shared by every encoder after (another model, a reloaded bundle).
static ENVIRONMENT: Mutex<Option<(PathBuf, Arc<ort::environment::Environment>)>> = Mutex::new(None);

fn environment(runtime_library: &Path) -> Result<Arc<ort::environment::Environment>> {
    let mut g = ENVIRONMENT.lock().unwrap_or_else(|p| p.into_inner());
    if let Some((path, env)) = g.as_ref() {
        if path != runtime_library {
            return Err(Error::Runtime(format!(
                "ONNX Runtime was already loaded from {} in this process; {} can be used from a new connection",
                path.display(),
                runtime_library.display()
            )));
        }
        return Ok(env.clone());
    }
    let env = ort::init_from(runtime_library)
        .map_err(|e| Error::Runtime(format!("cannot load {}: {e}", runtime_library.display())))?
        .with_name("laser2vec")
        .build()
        .map_err(|e| Error::Runtime(format!("cannot create an environment: {e}")))?;
    let env = Arc::new(env);
    *g = Some((runtime_library.to_path_buf(), env.clone()));
    Ok(env)
}

impl Encoder {
    /// Loads ONNX Runtime from `runtime_library` and the encoder from `onnx` bytes.
    /// One intra-op and one inter-op thread: a database backend is one query's worth of
    /// CPU, and parallel queries come from parallel backends.
    pub fn load(runtime_library: &Path, onnx: &[u8]) -> Result<Self> {
        if !runtime_library.is_file() {
            return Err(Error::Runtime(format!("library {} does not exist", runtime_library.display())));
        }
        let env = environment(runtime_library)?;
        let rt = |e: ort::Error| Error::Runtime(e.to_string());
        let session = Session::builder(&env)
            .map_err(rt)?
            .with_intra_threads(1)
            .map_err(|e| Error::Runtime(e.to_string()))?
            .with_inter_threads(1)
            .map_err(|e| Error::Runtime(e.to_string()))?
            .commit_from_memory(onnx)
            .map_err(|e| Error::Model(format!("encoder ONNX does not load: {e}")))?;
        let inputs: Vec<String> = session.inputs().iter().map(|i| i.name().to_string()).collect();
        let outputs: Vec<String> = session.outputs().iter().map(|o| o.name().to_string()).collect();
        if inputs != ["bitmap"] || !outputs.iter().any(|o| o == "embedding") {
            return Err(Error::Model(format!(
                "encoder ONNX must have input \"bitmap\" and output \"embedding\", has inputs {inputs:?} outputs {outputs:?}"
            )));
        }
        Ok(Encoder { session, _env: env })
    }

    /// Embeds a batch of bitmaps.
    pub fn encode(&mut self, bitmaps: &[&Bitmap]) -> Result<Vec<Embedding>> {
        let n = bitmaps.len();
        if n == 0 {
            return Ok(vec![]);
        }
        let mut input = vec![0f32; n * SIZE * SIZE];
        for (bm, chunk) in bitmaps.iter().zip(input.chunks_mut(SIZE * SIZE)) {
            bm.write_f32(chunk);
        }
        let rt = |e: ort::Error| Error::Runtime(e.to_string());
        let tensor = Tensor::<f32>::from_array(([n, 1, SIZE, SIZE], input)).map_err(rt)?;
        let outputs = self.session.run(ort::inputs!["bitmap" => tensor]).map_err(rt)?;
        let (shape, data) = outputs["embedding"].try_extract_tensor::<f32>().map_err(rt)?;
        if shape.len() != 2 || shape[0] as usize != n || shape[1] as usize != DIM {
            return Err(Error::Model(format!("encoder output has shape {shape:?}, expected [{n}, {DIM}]")));
        }
        data.chunks(DIM)
            .map(|c| Embedding::from_slice(c).map_err(|e| Error::Model(format!("encoder produced an invalid embedding: {e}"))))
            .collect()
    }
}
