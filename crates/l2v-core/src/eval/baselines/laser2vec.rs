//! Laser2Vec: the learned similarity MLP on the embeddings (what the extension ranks by).

use crate::embedding::BYTES;
use crate::eval::{Baseline, Index, Item};
use crate::similarity::SimilarityMlp;

pub struct Laser2Vec {
    pub mlp: SimilarityMlp,
}

struct MlpIndex<'a> {
    mlp: &'a SimilarityMlp,
    rows: Vec<crate::embedding::Embedding>,
}

impl Baseline for Laser2Vec {
    fn name(&self) -> &'static str {
        "laser2vec"
    }
    fn paper_row(&self) -> Option<&'static str> {
        Some("Laser2Vec")
    }
    fn index<'a>(&'a self, db: &'a [Item]) -> Box<dyn Index + 'a> {
        Box::new(MlpIndex { mlp: &self.mlp, rows: db.iter().map(|d| d.embedding).collect() })
    }
}

impl Index for MlpIndex<'_> {
    fn scores(&self, q: &Item) -> Vec<f32> {
        let pq = self.mlp.prepare(&q.embedding);
        self.rows.chunks(256).flat_map(|c| pq.score_many(c)).collect()
    }
    fn bytes(&self, _: usize) -> usize {
        BYTES
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::eval::test_util::{item, room};

    #[test]
    fn scores_are_the_mlp() {
        let mlp = crate::similarity::tests::test_mlp();
        let db = vec![item(room(2.0, 5.0)), item(room(3.0, 4.0))];
        let l = Laser2Vec { mlp: mlp.clone() };
        let s = l.index(&db).scores(&db[1]);
        for (d, got) in db.iter().zip(s) {
            assert!((got - mlp.similarity(&db[1].embedding, &d.embedding)).abs() < 1e-6);
        }
    }
}
