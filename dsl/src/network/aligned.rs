//! A growable buffer whose elements start on a cache-line boundary.
//!
//! The batched passes load and store whole vectors along rows of a few hundred elements; from
//! the allocator's 16-byte alignment most 64-byte vectors straddle two cache lines (aligning
//! the passes' buffers took 5 % off `ofm bench train-step` and 9 % off `ofm bench smc-update`
//! in alternated runs, see docs/performance.md). The buffer over-allocates one line and starts
//! its slice at the first aligned element, found with the safe [`pointer::align_offset`].

use std::ops::{Deref, DerefMut};

/// Bytes of the alignment: one cache line, and one AVX-512 vector.
const ALIGN: usize = 64;

/// A `Vec`-like buffer of `Copy` elements whose slice starts 64-byte aligned (when the
/// allocation allows; otherwise at its start, which is only slower).
#[derive(Clone, Debug, Default)]
pub(crate) struct Aligned<T> {
    buf: Vec<T>,
    start: usize,
    len: usize,
}

impl<T> Aligned<T> {
    /// An empty buffer, without an allocation.
    pub const fn new() -> Self {
        Aligned {
            buf: Vec::new(),
            start: 0,
            len: 0,
        }
    }
}

impl<T: Copy + Default> Aligned<T> {
    /// Slack elements, enough to reach an aligned element from any element-aligned start.
    const SLACK: usize = ALIGN / size_of::<T>();

    /// Resizes to `len`, keeping the first `min(len, old len)` elements and filling the rest
    /// with `value`, like [`Vec::resize`].
    pub fn resize(&mut self, len: usize, value: T) {
        let kept = self.len.min(len);
        if self.buf.len() < len + Self::SLACK {
            self.buf.resize(len + Self::SLACK, T::default());
        }
        let start = match self.buf.as_ptr().align_offset(ALIGN) {
            offset if offset <= Self::SLACK => offset,
            _ => 0,
        };
        if start != self.start {
            self.buf.copy_within(self.start..self.start + kept, start);
            self.start = start;
        }
        self.buf[start + kept..start + len].fill(value);
        self.len = len;
    }

    /// Resizes to `len` for a caller that overwrites every element: the first
    /// `min(len, old len)` are kept and the rest hold whatever the allocation last held (zero
    /// when new), so a buffer reused at a steady size is never filled.
    pub fn resize_for_overwrite(&mut self, len: usize) {
        let kept = self.len.min(len);
        if self.start + len <= self.buf.len() {
            self.len = len;
        } else {
            self.len = kept;
            self.resize(len, T::default());
        }
    }

    /// Empties the buffer, keeping its allocation.
    pub fn clear(&mut self) {
        self.len = 0;
    }

    /// Shortens the buffer to `len` elements (no effect if it is shorter).
    pub fn truncate(&mut self, len: usize) {
        self.len = self.len.min(len);
    }

    /// Appends `values`.
    pub fn extend_from_slice(&mut self, values: &[T]) {
        let old = self.len;
        self.resize(old + values.len(), T::default());
        self[old..].copy_from_slice(values);
    }
}

impl<T> Deref for Aligned<T> {
    type Target = [T];
    fn deref(&self) -> &[T] {
        &self.buf[self.start..self.start + self.len]
    }
}

impl<T> DerefMut for Aligned<T> {
    fn deref_mut(&mut self) -> &mut [T] {
        &mut self.buf[self.start..self.start + self.len]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Growing, shrinking and appending keep `Vec`'s contents and leave the slice aligned.
    #[test]
    fn behaves_like_a_vec_and_stays_aligned() {
        let mut a = Aligned::<f32>::default();
        let mut v = Vec::<f32>::new();
        let mut x = 0.0;
        for &len in &[3, 17, 1, 0, 300, 299, 5000, 40, 41] {
            x += 1.0;
            a.resize(len, x);
            v.resize(len, x);
            assert_eq!(&a[..], &v[..]);
            assert_eq!(a.as_ptr() as usize % ALIGN, 0, "aligned at len {len}");
            a.extend_from_slice(&[x, -x]);
            v.extend_from_slice(&[x, -x]);
            assert_eq!(&a[..], &v[..]);
            a.truncate(len / 2);
            v.truncate(len / 2);
            assert_eq!(&a[..], &v[..]);
        }
        // Kept elements survive a resize for overwriting; the rest are some earlier values.
        a.clear();
        a.resize(6, 7.0);
        a.truncate(2);
        a.resize_for_overwrite(5000);
        assert_eq!((&a[..2], a.len()), (&[7.0, 7.0][..], 5000));
        assert_eq!(a.as_ptr() as usize % ALIGN, 0);
        a.clear();
        assert!(a.is_empty());
        let mut b = Aligned::<f64>::default();
        b.resize(9, 2.5);
        assert_eq!(&b[..], &[2.5; 9]);
        assert_eq!(b.as_ptr() as usize % ALIGN, 0);
    }
}
