//! The one order of results and the one top-k set every evaluator shares.
//!
//! [`Ranked`] is the key: higher similarity first, ties to the smaller id, so every answer
//! is deterministic whatever order rows arrive in. Its `Ord` says *greater is better*, so a
//! `BinaryHeap<Ranked<T>>` pops the best first (the index's rows waiting to be returned,
//! Algorithm 1's frontier, the bounds' best-first walk) and [`TopK`] keeps the worst on top
//! through `Reverse`.

use std::cmp::{Ordering, Reverse};
use std::collections::BinaryHeap;
use std::sync::atomic::{AtomicU32, Ordering as MemOrder};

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

/// The best k-th score any of several top-k sets over parts of the same rows has reached:
/// a row scoring below it is in none of the global top k (the set that reached it holds k
/// rows scoring at least that), so every part may skip such rows; ties with it may still
/// enter (by id). Threads share one: a monotone maximum of the f32's bits, in the order of
/// `f32::total_cmp` (the order of [`Ranked`]), lock-free.
#[derive(Debug)]
pub struct SharedThreshold(AtomicU32);

impl Default for SharedThreshold {
    fn default() -> Self {
        SharedThreshold::new()
    }
}

impl SharedThreshold {
    /// None yet (`0`: no f32's key, see `key`).
    pub fn new() -> Self {
        SharedThreshold(AtomicU32::new(0))
    }

    /// Raises the shared value to `t` if `t` is higher (`total_cmp`).
    pub fn raise(&self, t: f32) {
        self.0.fetch_max(key(t), MemOrder::Relaxed);
    }

    /// The highest value raised so far, if any.
    pub fn get(&self) -> Option<f32> {
        match self.0.load(MemOrder::Relaxed) {
            0 => None,
            k => Some(unkey(k)),
        }
    }
}

/// A u32 whose order is `f32::total_cmp`'s: negative values' bits flipped, positive values'
/// sign bit set. Only the negative NaN with every bit set maps to 0; it is mapped to 1
/// (next to the other negative NaNs, below every number), so 0 stays "none".
fn key(t: f32) -> u32 {
    let b = t.to_bits();
    let k = if b >> 31 == 1 { !b } else { b | 0x8000_0000 };
    k.max(1)
}

fn unkey(k: u32) -> f32 {
    f32::from_bits(if k >> 31 == 1 { k & 0x7fff_ffff } else { !k })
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
    fn shared_threshold_is_the_maximum_in_total_order() {
        let s = SharedThreshold::new();
        assert_eq!(s.get(), None);
        for t in [0.5f32, -0.0, 0.0, 0.75, f32::NEG_INFINITY, 0.7499999] {
            s.raise(t);
        }
        assert_eq!(s.get().map(f32::to_bits), Some(0.75f32.to_bits()));
        // The key's order is total_cmp's, signed zeros and infinities included.
        let v = [f32::NEG_INFINITY, -1.0, -0.0, 0.0, 1e-45, 0.5, 1.0, f32::INFINITY];
        for w in v.windows(2) {
            assert!(key(w[0]) < key(w[1]), "{} {}", w[0], w[1]);
            assert_eq!(unkey(key(w[0])).to_bits(), w[0].to_bits());
        }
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
