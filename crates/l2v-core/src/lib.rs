//! Laser2Vec core: everything but the database. The paper's pipeline is
//! scan → [`bitmap`] → [`encoder`] → [`embedding`] → [`similarity`] → [`topk`]; the query
//! evaluators ([`search`]) order the scoring with the ε-[`graph`] (Algorithm 1) or prune it
//! exactly with certified [`bounds`].
//!
//! # Each concept of the paper, and its one module
//!
//! | concept | module |
//! |---|---|
//! | laser scan, log readers | [`scan`], [`readers`] |
//! | occupancy bitmap (rasterised scan) | [`bitmap`] |
//! | encoder network → embedding | [`encoder`], [`embedding`], model bundle [`bundle`] |
//! | learned similarity network (fp32, exact) | [`similarity`]; fast kernels with certified error [`kernel`]; threads [`parallel`] |
//! | top-k set and its (similarity desc, id asc) key | [`topk`] |
//! | ε-graph (rows and their neighbours) | [`graph`]; as the index stores it (refs) [`graph::refs`] |
//! | random sampling (`getNewRandNode`) | [`sampling`] |
//! | Algorithm 1 (rows or leaves as its unit), ordered emission | [`search::algorithm1`] |
//! | where the units live (index pages, memory) | [`search::store`] |
//! | brute force, random order (linear scan), in-memory index, best-first over the tree | [`search::evaluators`] |
//! | anytime budget (evaluations and/or deadline) | [`search::budget`] |
//! | certified bounds (IBP, CROWN, slack γ(n), give-up rule, bounds tree) | [`bounds`] |
//! | leaf boxes, leaf order | [`geometry`] |
//! | the paper's experiments and metrics (NARD = residual distance, recall, ρ) | [`eval`], [`eval::metrics`] |
//!
//! No module uses, directly or through others, one that uses it (`tests/module_dag.rs`).

pub mod bitmap;
pub mod bounds;
pub mod bundle;
pub mod cascade;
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
