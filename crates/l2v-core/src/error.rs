use thiserror::Error;

/// Every way a Laser2Vec call can fail; the extension turns each into an SQL ERROR with
/// this text.
#[derive(Debug, Error)]
pub enum Error {
    #[error("invalid scan: {0}")]
    InvalidScan(String),
    #[error("invalid embedding: {0}")]
    InvalidEmbedding(String),
    #[error("model bundle: {0}")]
    Model(String),
    #[error("ONNX Runtime: {0}")]
    Runtime(String),
    #[error("{path}: {msg}")]
    Read { path: String, msg: String },
    #[error("I/O: {0}")]
    Io(#[from] std::io::Error),
}

pub type Result<T> = std::result::Result<T, Error>;
