//! The paper's 32-d embedding of a scan: 32 × float32 = 128 bytes.

use crate::error::{Error, Result};

pub const DIM: usize = 32;
pub const BYTES: usize = DIM * 4;

#[derive(Clone, Copy, Debug, PartialEq)]
#[repr(C)]
pub struct Embedding(pub [f32; DIM]);

/// Largest magnitude of a component. A VAE mean is a few units; beyond ~1e30 the float4
/// arithmetic of the similarity network overflows (inf − inf = NaN), so values are kept far
/// below that, with room for any sane weights.
pub const MAX_ABS: f32 = 1e9;

/// A slice of embeddings as the contiguous `n × DIM` matrix it is.
pub fn embeddings_as_f32(rows: &[Embedding]) -> &[f32] {
    // SAFETY: Embedding is repr(C) [f32; DIM], so a slice of them is a contiguous n × DIM
    // matrix of initialised f32, borrowed for as long as the slice.
    unsafe { std::slice::from_raw_parts(rows.as_ptr() as *const f32, rows.len() * DIM) }
}

impl Embedding {
    /// `v` read as an embedding where it lies (unchecked, as `Embedding(v)` is).
    pub fn of_array(v: &[f32; DIM]) -> &Embedding {
        // SAFETY: Embedding is repr(C) with the one field [f32; DIM]: the same size, alignment
        // and layout, borrowed for as long as `v`.
        unsafe { &*(v as *const [f32; DIM] as *const Embedding) }
    }

    /// A checked embedding: exactly 32 finite values of magnitude at most [`MAX_ABS`].
    pub fn from_slice(v: &[f32]) -> Result<Self> {
        if v.len() != DIM {
            return Err(Error::InvalidEmbedding(format!("expected {DIM} values, got {}", v.len())));
        }
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Err(Error::InvalidEmbedding(format!("value {} is {}; NaN and infinity are not allowed", i + 1, v[i])));
        }
        if let Some(i) = v.iter().position(|x| x.abs() > MAX_ABS) {
            return Err(Error::InvalidEmbedding(format!("value {} is {}; magnitudes above {MAX_ABS:e} are not allowed", i + 1, v[i])));
        }
        let mut a = [0f32; DIM];
        a.copy_from_slice(v);
        Ok(Embedding(a))
    }

    /// Parses the text form `[f1,...,f32]` (whitespace allowed around values).
    pub fn parse(text: &str) -> Result<Self> {
        let t = text.trim();
        let inner = t
            .strip_prefix('[')
            .and_then(|s| s.strip_suffix(']'))
            .ok_or_else(|| Error::InvalidEmbedding(format!("\"{}\": expected \"[f1,...,f{DIM}]\"", shorten(t))))?;
        let mut vals = Vec::with_capacity(DIM);
        for (i, part) in inner.split(',').enumerate() {
            let p = part.trim();
            let x: f32 = p
                .parse()
                .map_err(|_| Error::InvalidEmbedding(format!("value {} \"{}\" is not a number", i + 1, shorten(p))))?;
            vals.push(x);
            if vals.len() > DIM {
                break;
            }
        }
        if inner.trim().is_empty() {
            vals.clear();
        }
        Self::from_slice(&vals)
    }

    /// Shortest text that parses back to the same bits.
    pub fn to_text(&self) -> String {
        let parts: Vec<String> = self.0.iter().map(|x| format!("{x}")).collect();
        format!("[{}]", parts.join(","))
    }

    pub fn to_le_bytes(&self) -> [u8; BYTES] {
        let mut out = [0u8; BYTES];
        for (i, x) in self.0.iter().enumerate() {
            out[i * 4..i * 4 + 4].copy_from_slice(&x.to_le_bytes());
        }
        out
    }

    pub fn l2(&self, other: &Embedding) -> f32 {
        self.0.iter().zip(other.0.iter()).map(|(a, b)| (a - b) * (a - b)).sum::<f32>().sqrt()
    }
}

fn shorten(s: &str) -> String {
    if s.chars().count() > 40 {
        format!("{}…", s.chars().take(40).collect::<String>())
    } else {
        s.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_roundtrip_is_exact() {
        let mut v = [0f32; DIM];
        for (i, x) in v.iter_mut().enumerate() {
            *x = (i as f32 * 0.1 - 1.3) / 3.0;
        }
        let e = Embedding(v);
        assert_eq!(Embedding::parse(&e.to_text()).unwrap(), e);
    }

    #[test]
    fn rejects_malformed() {
        let ok = format!("[{}]", vec!["1"; DIM].join(","));
        assert!(Embedding::parse(&ok).is_ok());
        assert!(Embedding::parse(&format!(" {ok} ")).is_ok());
        assert!(Embedding::parse("[]").is_err());
        assert!(Embedding::parse("1,2").is_err());
        assert!(Embedding::parse(&format!("[{}]", vec!["1"; DIM - 1].join(","))).is_err());
        assert!(Embedding::parse(&format!("[{}]", vec!["1"; DIM + 1].join(","))).is_err());
        assert!(Embedding::parse(&ok.replacen('1', "NaN", 1)).is_err());
        assert!(Embedding::parse(&ok.replacen('1', "inf", 1)).is_err());
        assert!(Embedding::parse(&ok.replacen('1', "x", 1)).is_err());
        assert!(Embedding::parse(&ok.replacen('1', "1e40", 1)).is_err(), "overflows f32 to inf");
    }
}
