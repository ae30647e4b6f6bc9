//! A little-endian byte writer and a bounds-checked reader for the dataset format.
//!
//! The format is small and fixed, so it is written by hand instead of through a serialisation
//! crate: every field has an explicit width, the reader never panics on short or corrupt
//! input (it returns [`Truncated`] with the offset), and the bytes are the same on every
//! platform.

use glam::Vec2;

/// The reader ran past the end of the data.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Truncated {
    /// Offset at which more bytes were needed.
    pub offset: usize,
    /// How many bytes were needed there.
    pub needed: usize,
}

/// Appends fixed-width little-endian values to a buffer.
#[derive(Default, Debug)]
pub struct Writer {
    /// The bytes written so far.
    pub buf: Vec<u8>,
}

impl Writer {
    /// Appends raw bytes.
    pub fn bytes(&mut self, b: &[u8]) {
        self.buf.extend_from_slice(b);
    }
    /// Appends a `u8`.
    pub fn u8(&mut self, x: u8) {
        self.buf.push(x);
    }
    /// Appends a `u32`.
    pub fn u32(&mut self, x: u32) {
        self.bytes(&x.to_le_bytes());
    }
    /// Appends a `u64`.
    pub fn u64(&mut self, x: u64) {
        self.bytes(&x.to_le_bytes());
    }
    /// Appends an `f32` (exact bits).
    pub fn f32(&mut self, x: f32) {
        self.bytes(&x.to_le_bytes());
    }
    /// Appends a point.
    pub fn vec2(&mut self, p: Vec2) {
        self.f32(p.x);
        self.f32(p.y);
    }
    /// Appends a length-prefixed UTF-8 string.
    pub fn str(&mut self, s: &str) {
        self.u32(s.len() as u32);
        self.bytes(s.as_bytes());
    }
}

/// Reads fixed-width little-endian values, checking bounds.
#[derive(Debug)]
pub struct Reader<'a> {
    data: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// A reader over `data` from its start.
    pub fn new(data: &'a [u8]) -> Self {
        Self { data, pos: 0 }
    }
    /// Current offset.
    pub fn offset(&self) -> usize {
        self.pos
    }
    /// Reads `n` raw bytes.
    pub fn bytes(&mut self, n: usize) -> Result<&'a [u8], Truncated> {
        let end = self
            .pos
            .checked_add(n)
            .filter(|e| *e <= self.data.len())
            .ok_or(Truncated {
                offset: self.pos,
                needed: n,
            })?;
        let s = &self.data[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn array<const N: usize>(&mut self) -> Result<[u8; N], Truncated> {
        let mut a = [0u8; N];
        a.copy_from_slice(self.bytes(N)?);
        Ok(a)
    }
    /// Reads a `u8`.
    pub fn u8(&mut self) -> Result<u8, Truncated> {
        Ok(self.array::<1>()?[0])
    }
    /// Reads a `u32`.
    pub fn u32(&mut self) -> Result<u32, Truncated> {
        Ok(u32::from_le_bytes(self.array()?))
    }
    /// Reads a `u64`.
    pub fn u64(&mut self) -> Result<u64, Truncated> {
        Ok(u64::from_le_bytes(self.array()?))
    }
    /// Reads an `f32`.
    pub fn f32(&mut self) -> Result<f32, Truncated> {
        Ok(f32::from_le_bytes(self.array()?))
    }
    /// Reads a point.
    pub fn vec2(&mut self) -> Result<Vec2, Truncated> {
        Ok(Vec2::new(self.f32()?, self.f32()?))
    }
    /// Reads a length-prefixed string (invalid UTF-8 is replaced, never a panic).
    pub fn str(&mut self) -> Result<String, Truncated> {
        let n = self.u32()? as usize;
        Ok(String::from_utf8_lossy(self.bytes(n)?).into_owned())
    }
    /// Reads a count that must fit in what is left, each item taking at least `min_item`
    /// bytes (guards against absurd lengths in corrupt files).
    pub fn count(&mut self, min_item: usize) -> Result<usize, Truncated> {
        let at = self.pos;
        let n = self.u32()? as usize;
        let left = self.data.len() - self.pos;
        if n.saturating_mul(min_item.max(1)) > left {
            return Err(Truncated {
                offset: at,
                needed: n.saturating_mul(min_item.max(1)),
            });
        }
        Ok(n)
    }
}
