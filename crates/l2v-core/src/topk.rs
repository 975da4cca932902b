//! The one order of results and the one top-k set every evaluator shares.
//!
//! [`Ranked`] is the key: higher similarity first, ties to the smaller id, so every answer
//! is deterministic whatever order rows arrive in. Its `Ord` says *greater is better*, so a
//! `BinaryHeap<Ranked<T>>` pops the best first (the index's rows waiting to be returned,
//! Algorithm 1's frontier, the bounds' best-first walk) and [`TopK`] keeps the worst on top
//! through `Reverse`.

use std::cmp::{Ordering, Reverse};
use std::collections::BinaryHeap;

#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scored {
    pub id: i64,
    pub similarity: f32,
}

/// `(similarity, id)` with an item carried along: ordered by similarity (`total_cmp`), then
/// the *smaller* id, never by the item. Greater is better.
#[derive(Clone, Copy, Debug)]
pub struct Ranked<T = ()> {
    pub similarity: f32,
    pub id: i64,
    pub item: T,
}

impl<T> Ranked<T> {
    pub fn new(id: i64, similarity: f32, item: T) -> Self {
        Ranked { similarity, id, item }
    }

    pub fn scored(&self) -> Scored {
        Scored { id: self.id, similarity: self.similarity }
    }
}

impl<T> PartialEq for Ranked<T> {
    fn eq(&self, o: &Self) -> bool {
        self.cmp(o) == Ordering::Equal
    }
}
impl<T> Eq for Ranked<T> {}
impl<T> PartialOrd for Ranked<T> {
    fn partial_cmp(&self, o: &Self) -> Option<Ordering> {
        Some(self.cmp(o))
    }
}
impl<T> Ord for Ranked<T> {
    fn cmp(&self, o: &Self) -> Ordering {
        self.similarity.total_cmp(&o.similarity).then_with(|| o.id.cmp(&self.id))
    }
}

/// What [`TopK::offer_with`] did: a candidate enters only if it ranks strictly above the
/// worst member of a full set, which then leaves.
pub enum Offer<T> {
    Rejected,
    Entered { evicted: Option<T> },
}

/// The k best candidates so far (the paper's set K), each with an item (Algorithm 1 keeps
/// the row's slot, to know which row an entry pushed out).
pub struct TopK<T = ()> {
    k: usize,
    heap: BinaryHeap<Reverse<Ranked<T>>>,
}

impl<T> TopK<T> {
    pub fn new(k: usize) -> Self {
        TopK { k, heap: BinaryHeap::with_capacity(k.min(1 << 16) + 1) }
    }

    /// Offers a candidate; says whether it entered, and what it pushed out.
    pub fn offer_with(&mut self, id: i64, similarity: f32, item: T) -> Offer<T> {
        if self.k == 0 {
            return Offer::Rejected;
        }
        let c = Ranked::new(id, similarity, item);
        if self.heap.len() < self.k {
            self.heap.push(Reverse(c));
            return Offer::Entered { evicted: None };
        }
        let mut worst = self.heap.peek_mut().expect("k > 0 and heap full");
        if c <= worst.0 {
            return Offer::Rejected;
        }
        let out = std::mem::replace(&mut worst.0, c);
        Offer::Entered { evicted: Some(out.item) }
    }

    /// The k-th best similarity so far, once k rows are in.
    pub fn threshold(&self) -> Option<f32> {
        self.worst().map(|w| w.similarity)
    }

    /// The worst member once k rows are in: a row belongs to the top k iff it ranks at least
    /// as high as this one (similarity, then the smaller id).
    pub fn worst(&self) -> Option<Scored> {
        (self.heap.len() == self.k).then(|| self.heap.peek().map(|w| w.0.scored())).flatten()
    }

    /// Whether `(id, similarity)`, once offered, is (still) among the top k.
    pub fn holds(&self, id: i64, similarity: f32) -> bool {
        match self.worst() {
            None => self.k > 0,
            Some(w) => Ranked::new(id, similarity, ()) >= Ranked::new(w.id, w.similarity, ()),
        }
    }

    pub fn len(&self) -> usize {
        self.heap.len()
    }

    pub fn is_empty(&self) -> bool {
        self.heap.is_empty()
    }

    /// Best first, without consuming the set.
    pub fn sorted(&self) -> Vec<Scored> {
        let mut v: Vec<Ranked<()>> = self.heap.iter().map(|w| Ranked::new(w.0.id, w.0.similarity, ())).collect();
        v.sort_by(|a, b| b.cmp(a));
        v.into_iter().map(|r| r.scored()).collect()
    }

    /// Best first.
    pub fn into_sorted(self) -> Vec<Scored> {
        self.sorted()
    }
}

impl TopK<()> {
    /// Offers a candidate; returns whether it entered the top k.
    pub fn offer(&mut self, id: i64, similarity: f32) -> bool {
        matches!(self.offer_with(id, similarity, ()), Offer::Entered { .. })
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
