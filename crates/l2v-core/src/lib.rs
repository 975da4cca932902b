//! Laser2Vec core: everything but the database. The paper's pipeline is
//! scan → [`bitmap`] → [`encoder`] → [`embedding`] → [`similarity`] → [`topk`]; the query
//! [`evaluator`]s order the scoring with the ε-[`graph`] (Algorithm 1) or prune it exactly
//! with certified [`bounds`].

pub mod bitmap;
pub mod bounds;
pub mod bundle;
pub mod embedding;
pub mod encoder;
pub mod error;
pub mod eval;
pub mod geometry;
pub mod graph;
pub mod kernel;
pub mod parallel;
pub mod readers;
pub mod sampling;
pub mod scan;
pub mod search;
pub mod similarity;
pub mod topk;
pub mod util;

pub use error::{Error, Result};

/// The index's evaluator at its old path (`src/index`, examples): [`search::algorithm1`],
/// its [`search::store`] and the graph's [`graph::refs`].
pub mod paged {
    pub use crate::graph::refs::*;
    pub use crate::search::algorithm1::*;
    pub use crate::search::store::*;
}

/// The in-memory evaluators at their old path (benches, the CLI): [`search::evaluators`].
pub mod evaluator {
    pub use crate::search::evaluators::*;
}

// Test fixtures live outside the library (`fixtures/`); the unit tests include them by
// path, with `l2v_core` naming this crate as it does in benches and examples.
#[cfg(test)]
extern crate self as l2v_core;
#[cfg(test)]
#[path = "../fixtures/synthetic.rs"]
pub(crate) mod synthetic;
