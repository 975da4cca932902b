//! Laser2Vec core: everything but the database. The paper's pipeline is
//! scan → [`bitmap`] → [`encoder`] → [`embedding`] → [`similarity`] → [`topk`].

pub mod bitmap;
pub mod box_bounds;
pub mod bundle;
pub mod embedding;
pub mod encoder;
pub mod error;
pub mod readers;
pub mod scan;
pub mod similarity;
pub mod topk;
pub mod util;

pub use error::{Error, Result};
