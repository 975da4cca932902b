//! Keeping the k best (id, similarity) pairs seen so far: the state every evaluator shares.

use std::cmp::Ordering;
use std::collections::BinaryHeap;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scored {
    pub id: i64,
    pub similarity: f32,
}

/// Heap order: the *worst* entry on top. Ties in similarity prefer the smaller id, so the
/// answer is deterministic whatever order rows arrive in.
#[derive(PartialEq)]
struct Worst(Scored);
impl Eq for Worst {}
impl Ord for Worst {
    fn cmp(&self, o: &Self) -> Ordering {
        o.0.similarity.total_cmp(&self.0.similarity).then(self.0.id.cmp(&o.0.id))
    }
}
impl PartialOrd for Worst {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}

pub struct TopK {
    k: usize,
    heap: BinaryHeap<Worst>,
}

impl TopK {
    pub fn new(k: usize) -> Self {
        TopK { k, heap: BinaryHeap::with_capacity(k.min(1 << 16) + 1) }
    }

    /// Offers a candidate; returns whether it entered the top k.
    pub fn offer(&mut self, id: i64, similarity: f32) -> bool {
        if self.k == 0 {
            return false;
        }
        let c = Worst(Scored { id, similarity });
        if self.heap.len() < self.k {
            self.heap.push(c);
            return true;
        }
        let worst = self.heap.peek().expect("k > 0 and heap full");
        if c >= *worst {
            return false;
        }
        self.heap.pop();
        self.heap.push(c);
        true
    }

    /// The k-th best similarity so far, once k rows are in.
    pub fn threshold(&self) -> Option<f32> {
        (self.heap.len() == self.k).then(|| self.heap.peek().map(|w| w.0.similarity)).flatten()
    }

    /// The worst member once k rows are in: a row belongs to the top k iff it ranks at least
    /// as high as this one (similarity, then the smaller id).
    pub fn worst(&self) -> Option<Scored> {
        (self.heap.len() == self.k).then(|| self.heap.peek().map(|w| w.0)).flatten()
    }

    /// Whether `(id, similarity)`, once offered, is (still) among the top k.
    pub fn holds(&self, id: i64, similarity: f32) -> bool {
        match self.worst() {
            None => self.k > 0,
            Some(w) => Worst(Scored { id, similarity }) <= Worst(w),
        }
    }

    pub fn len(&self) -> usize {
        self.heap.len()
    }

    pub fn is_empty(&self) -> bool {
        self.heap.is_empty()
    }

    /// Best first.
    pub fn into_sorted(self) -> Vec<Scored> {
        let mut v: Vec<Scored> = self.heap.into_iter().map(|w| w.0).collect();
        v.sort_by(|a, b| b.similarity.total_cmp(&a.similarity).then(a.id.cmp(&b.id)));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keeps_the_best_k_in_order() {
        let mut t = TopK::new(3);
        for (id, s) in [(1, 0.2), (2, 0.9), (3, 0.5), (4, 0.7), (5, 0.1), (6, 0.7)] {
            t.offer(id, s);
        }
        assert_eq!(t.threshold(), Some(0.7));
        let ids: Vec<i64> = t.into_sorted().iter().map(|s| s.id).collect();
        assert_eq!(ids, vec![2, 4, 6]);
    }

    #[test]
    fn ties_prefer_small_ids_in_any_order() {
        let mut a = TopK::new(2);
        let mut b = TopK::new(2);
        for id in [5, 1, 3] {
            a.offer(id, 0.5);
        }
        for id in [3, 5, 1] {
            b.offer(id, 0.5);
        }
        assert_eq!(a.into_sorted(), b.into_sorted());
    }

    #[test]
    fn k_zero_and_fewer_rows() {
        let mut t = TopK::new(0);
        assert!(!t.offer(1, 0.5));
        assert!(t.into_sorted().is_empty());
        let mut t = TopK::new(10);
        t.offer(1, 0.5);
        assert_eq!(t.threshold(), None);
        assert_eq!(t.into_sorted().len(), 1);
    }
}
