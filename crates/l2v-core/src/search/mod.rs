//! Query evaluation (paper: Query Evaluation): which rows to score, in which order, for a
//! top-k query under the learned similarity — one search stack.
//!
//! * [`algorithm1`]: **the one Algorithm 1** ([`PagedSearch`]): random sampling, then the
//!   ε-graph neighbours of the best rows, with certified pruning of units by their bound
//!   and an exact ordered emission. Its unit is a leaf of rows; the `l2v` index runs it over
//!   pages, [`evaluators`] over the rows of an in-memory index as one-row leaves.
//! * [`store`]: where the leaves live ([`LeafStore`]).
//! * [`evaluators`]: the in-memory [`Index`] and its evaluators — brute force (storage
//!   order, in blocks), [`LinearScan`] (random order), [`Algorithm1`] (both over
//!   [`PagedSearch`]) and [`Index::bounded`] (best-first over the bounds tree).
//! * [`budget`]: the one [`Budget`] (rows and/or deadline) of every anytime search.

pub mod algorithm1;
pub mod budget;
pub mod evaluators;
pub mod store;

pub use algorithm1::{AnytimeOrder, PagedSearch, SearchParams, SearchStats, UnitBoxes};
pub use budget::Budget;
pub use evaluators::{brute_force, Algorithm1, Anytime, Index, LinearScan};
pub use store::{LeafRows, LeafStore, MemoryLeaves};
