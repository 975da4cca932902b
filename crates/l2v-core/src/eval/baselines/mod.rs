//! The methods compared in `l2v eval`, each a [`super::Baseline`]. The hand-engineered ones
//! are our own implementations from the published descriptions (no code of the originals).

pub mod embedding_l2;
pub mod keypoints;
pub mod laser2vec;
pub mod raw_scan;
pub mod scan_context;
