//! Random sampling without replacement (Algorithm 1's `getNewRandNode`, lines 5–9): every
//! row or leaf once, in an order fixed by a seed.

use crate::util::SplitMix64;

/// Every position in `0..n` once, in an order fixed by the seed, without storing it: a
/// keyed bijection on `b`-bit integers (`2^b ≥ n`; odd multiplies, xor-shifts and adds
/// modulo `2^b` are each invertible), skipping values `≥ n` (cycle walking, < 2× overhead).
#[derive(Clone, Debug)]
pub struct RandomOrder {
    n: u64,
    bits: u32,
    mask: u64,
    keys: [u64; 6],
    next: u64,
}

impl RandomOrder {
    pub fn new(n: usize, seed: u64) -> Self {
        let bits = (64 - (n.max(2) as u64 - 1).leading_zeros()).max(1);
        let mut r = SplitMix64(seed);
        let keys = std::array::from_fn(|i| if i % 2 == 0 { r.next_u64() | 1 } else { r.next_u64() });
        RandomOrder { n: n as u64, bits, mask: if bits == 64 { u64::MAX } else { (1 << bits) - 1 }, keys, next: 0 }
    }

    fn permute(&self, mut x: u64) -> u64 {
        let half = self.bits.div_ceil(2);
        for r in 0..3 {
            x = x.wrapping_mul(self.keys[2 * r]).wrapping_add(self.keys[2 * r + 1]) & self.mask;
            x ^= x >> half;
        }
        x
    }
}

impl Iterator for RandomOrder {
    type Item = u32;
    fn next(&mut self) -> Option<u32> {
        while self.next <= self.mask {
            let x = self.permute(self.next);
            self.next += 1;
            if x < self.n {
                return Some(x as u32);
            }
        }
        None
    }
}
