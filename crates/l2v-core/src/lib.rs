//! Laser2Vec core: everything but the database. The paper's pipeline is
//! scan → [`bitmap`] → [`encoder`] → [`embedding`] → [`similarity`] → [`topk`]; the query
//! [`evaluator`]s order the scoring with the ε-[`graph`] (Algorithm 1) or prune it exactly
//! with certified [`bounds`].

pub mod bitmap;
pub mod bounds;
pub mod budget;
pub mod bundle;
pub mod embedding;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod evaluator;
pub mod geometry;
pub mod graph;
pub mod kernel;
pub mod paged;
pub mod parallel;
pub mod readers;
pub mod sampling;
pub mod scan;
pub mod similarity;
pub mod topk;
pub mod util;

pub use error::{Error, Result};

// Test fixtures live outside the library (`fixtures/`); the unit tests include them by
// path, with `l2v_core` naming this crate as it does in benches and examples.
#[cfg(test)]
extern crate self as l2v_core;
#[cfg(test)]
#[path = "../fixtures/synthetic.rs"]
pub(crate) mod synthetic;
