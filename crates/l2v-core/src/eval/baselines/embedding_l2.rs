//! L2 on embeddings: Euclidean distance between the shipped encoder's embeddings, what a
//! generic vector index would rank by (the paper argues a learned similarity beats it).

use crate::embedding::BYTES;
use crate::eval::{Baseline, Index, Item};

pub struct EmbeddingL2;

struct L2Index<'a> {
    db: &'a [Item],
}

impl Baseline for EmbeddingL2 {
    fn name(&self) -> &'static str {
        "embedding_l2"
    }
    fn paper_row(&self) -> Option<&'static str> {
        None
    }
    fn index<'a>(&'a self, db: &'a [Item]) -> Box<dyn Index + 'a> {
        Box::new(L2Index { db })
    }
}

impl Index for L2Index<'_> {
    fn scores(&self, q: &Item) -> Vec<f32> {
        self.db.iter().map(|d| -q.embedding.l2(&d.embedding)).collect()
    }
    fn bytes(&self, _: usize) -> usize {
        BYTES
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::embedding::Embedding;
    use crate::eval::test_util::{item, room};

    #[test]
    fn nearer_embeddings_score_higher() {
        let mut db = vec![item(room(2.0, 5.0)), item(room(2.0, 5.0))];
        db[0].embedding = Embedding([0.0; 32]);
        db[1].embedding = Embedding([1.0; 32]);
        let mut q = db[0].clone();
        q.embedding = Embedding([0.25; 32]);
        let s = EmbeddingL2.index(&db).scores(&q);
        assert!((s[0] + (32f32 * 0.0625).sqrt()).abs() < 1e-6);
        assert!(s[0] > s[1]);
    }
}
