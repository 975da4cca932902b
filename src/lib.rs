//! laser2vec: the PostgreSQL extension. Thin glue over `l2v-core`: the embedding type, the
//! encoding and similarity functions, and the top-k evaluator over a collection table.

use pgrx::prelude::*;

mod catalog;
mod comments;
mod collections;
mod direct_read;
mod episodes;
mod errors;
mod functions;
mod gucs;
mod index;
mod model;
mod model_check;
mod security;
mod shards;
mod spi;
mod types;

pgrx::pg_module_magic!();

#[pg_guard]
pub extern "C-unwind" fn _PG_init() {
    gucs::init();
    gucs::apply_malloc_keep();
    catalog::init();
    index::init();
}

#[cfg(any(test, feature = "pg_test"))]
mod tests;

/// Required by `cargo pgrx test`.
#[cfg(test)]
pub mod pg_test {
    pub fn setup(_options: Vec<&str>) {}

    pub fn postgresql_conf_options() -> Vec<&'static str> {
        vec![]
    }
}
