//! The byte layout of a saved model: versioned, little-endian, checksummed, no pickle.
//!
//! ```text
//! magic     8 bytes  b"SPDFMODL"
//! version   u32      FORMAT_VERSION
//! length    u64      payload byte count
//! checksum  u64      FNV-1a of the payload
//! payload   …        a sequence of tagged fields written by `Writer`
//! ```
//! Every field starts with a 4-byte ASCII tag so a reader that drifts out of step fails
//! with a message naming the field, instead of decoding garbage. Floats are stored as
//! their IEEE-754 bits, so a save/load round trip is bit-exact. The core does no file I/O:
//! callers (Python, the viewer) move the bytes to and from disk.

use crate::{Error, Result};

pub const MAGIC: &[u8; 8] = b"SPDFMODL";
/// Bumped whenever the payload layout changes; older readers refuse newer files.
pub const FORMAT_VERSION: u32 = 1;
const HEADER_LEN: usize = 8 + 4 + 8 + 8;

/// FNV-1a, 64-bit: cheap corruption detection (not a cryptographic check).
pub fn checksum(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf29ce484222325;
    for &b in bytes {
        h ^= b as u64;
        h = h.wrapping_mul(0x100000001b3);
    }
    h
}

/// Appends tagged fields to a payload.
#[derive(Default)]
pub struct Writer {
    buf: Vec<u8>,
}

impl Writer {
    pub fn new() -> Self {
        Self::default()
    }

    fn tag(&mut self, tag: &[u8; 4]) {
        self.buf.extend_from_slice(tag);
    }

    pub fn u64(&mut self, tag: &[u8; 4], x: u64) {
        self.tag(tag);
        self.buf.extend_from_slice(&x.to_le_bytes());
    }

    pub fn f64(&mut self, tag: &[u8; 4], x: f64) {
        self.tag(tag);
        self.buf.extend_from_slice(&x.to_le_bytes());
    }

    pub fn str(&mut self, tag: &[u8; 4], s: &str) {
        self.tag(tag);
        self.buf.extend_from_slice(&(s.len() as u64).to_le_bytes());
        self.buf.extend_from_slice(s.as_bytes());
    }

    pub fn f64s(&mut self, tag: &[u8; 4], xs: &[f64]) {
        self.tag(tag);
        self.buf.extend_from_slice(&(xs.len() as u64).to_le_bytes());
        for x in xs {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }

    pub fn usizes(&mut self, tag: &[u8; 4], xs: &[usize]) {
        self.tag(tag);
        self.buf.extend_from_slice(&(xs.len() as u64).to_le_bytes());
        for &x in xs {
            self.buf.extend_from_slice(&(x as u64).to_le_bytes());
        }
    }

    /// `f32` values (the fine-scale layer's compact per-vertex data).
    pub fn f32s(&mut self, tag: &[u8; 4], xs: &[f32]) {
        self.tag(tag);
        self.buf.extend_from_slice(&(xs.len() as u64).to_le_bytes());
        for x in xs {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }

    /// `i16` values (quantised per-vertex data).
    pub fn i16s(&mut self, tag: &[u8; 4], xs: &[i16]) {
        self.tag(tag);
        self.buf.extend_from_slice(&(xs.len() as u64).to_le_bytes());
        for x in xs {
            self.buf.extend_from_slice(&x.to_le_bytes());
        }
    }

    /// The complete file: header plus payload.
    pub fn finish(self) -> Vec<u8> {
        let mut out = Vec::with_capacity(HEADER_LEN + self.buf.len());
        out.extend_from_slice(MAGIC);
        out.extend_from_slice(&FORMAT_VERSION.to_le_bytes());
        out.extend_from_slice(&(self.buf.len() as u64).to_le_bytes());
        out.extend_from_slice(&checksum(&self.buf).to_le_bytes());
        out.extend_from_slice(&self.buf);
        out
    }
}

/// Reads tagged fields back, every read bounds- and tag-checked.
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
}

impl<'a> Reader<'a> {
    /// Checks the header (magic, version, length, checksum) and positions at the payload.
    pub fn new(bytes: &'a [u8]) -> Result<Self> {
        if bytes.is_empty() {
            return Err(Error::Format("the model file is empty (0 bytes)".into()));
        }
        if !MAGIC.starts_with(&bytes[..bytes.len().min(8)]) {
            return Err(Error::Format("not a sparsedeform model file (bad magic bytes)".into()));
        }
        if bytes.len() < HEADER_LEN {
            return Err(Error::Format(format!("the model file is truncated: {} bytes, shorter than its {HEADER_LEN}-byte header", bytes.len())));
        }
        let version = u32::from_le_bytes(bytes[8..12].try_into().expect("4 bytes"));
        if version != FORMAT_VERSION {
            return Err(Error::Format(format!(
                "model format version {version} is not supported (this build reads version {FORMAT_VERSION})"
            )));
        }
        let len = u64::from_le_bytes(bytes[12..20].try_into().expect("8 bytes"));
        let sum = u64::from_le_bytes(bytes[20..28].try_into().expect("8 bytes"));
        let payload = &bytes[HEADER_LEN..];
        if payload.len() as u64 != len {
            return Err(Error::Format(format!(
                "model file is truncated or padded: payload of {} bytes, header says {len}",
                payload.len()
            )));
        }
        if checksum(payload) != sum {
            return Err(Error::Format("model file is corrupt (checksum mismatch)".into()));
        }
        Ok(Self { buf: payload, pos: 0 })
    }

    fn take(&mut self, n: usize, what: &[u8; 4]) -> Result<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len()).ok_or_else(|| {
            Error::Format(format!("model file ends inside field '{}'", String::from_utf8_lossy(what)))
        })?;
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn expect_tag(&mut self, tag: &[u8; 4]) -> Result<()> {
        let got = self.take(4, tag)?;
        if got != tag {
            return Err(Error::Format(format!(
                "model file is inconsistent: expected field '{}', found '{}'",
                String::from_utf8_lossy(tag),
                String::from_utf8_lossy(got)
            )));
        }
        Ok(())
    }

    fn raw_u64(&mut self, tag: &[u8; 4]) -> Result<u64> {
        Ok(u64::from_le_bytes(self.take(8, tag)?.try_into().expect("8 bytes")))
    }

    fn len(&mut self, tag: &[u8; 4], elem: usize) -> Result<usize> {
        let n = self.raw_u64(tag)? as usize;
        // A corrupt length must not make us allocate terabytes before failing.
        if n.checked_mul(elem).is_none_or(|b| b > self.buf.len() - self.pos) {
            return Err(Error::Format(format!("model file field '{}' has an impossible length {n}", String::from_utf8_lossy(tag))));
        }
        Ok(n)
    }

    pub fn u64(&mut self, tag: &[u8; 4]) -> Result<u64> {
        self.expect_tag(tag)?;
        self.raw_u64(tag)
    }

    pub fn usize(&mut self, tag: &[u8; 4]) -> Result<usize> {
        let x = self.u64(tag)?;
        usize::try_from(x).map_err(|_| Error::Format(format!("model file field '{}' holds an impossible count {x}", String::from_utf8_lossy(tag))))
    }

    pub fn f64(&mut self, tag: &[u8; 4]) -> Result<f64> {
        self.expect_tag(tag)?;
        Ok(f64::from_bits(self.raw_u64(tag)?))
    }

    pub fn str(&mut self, tag: &[u8; 4]) -> Result<String> {
        self.expect_tag(tag)?;
        let n = self.len(tag, 1)?;
        String::from_utf8(self.take(n, tag)?.to_vec())
            .map_err(|_| Error::Format(format!("model file field '{}' is not UTF-8", String::from_utf8_lossy(tag))))
    }

    pub fn f64s(&mut self, tag: &[u8; 4]) -> Result<Vec<f64>> {
        self.expect_tag(tag)?;
        let n = self.len(tag, 8)?;
        let raw = self.take(8 * n, tag)?;
        Ok(raw.chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect())
    }

    pub fn usizes(&mut self, tag: &[u8; 4]) -> Result<Vec<usize>> {
        self.expect_tag(tag)?;
        let n = self.len(tag, 8)?;
        let raw = self.take(8 * n, tag)?;
        Ok(raw.chunks_exact(8).map(|c| u64::from_le_bytes(c.try_into().expect("8 bytes")) as usize).collect())
    }

    pub fn f32s(&mut self, tag: &[u8; 4]) -> Result<Vec<f32>> {
        self.expect_tag(tag)?;
        let n = self.len(tag, 4)?;
        let raw = self.take(4 * n, tag)?;
        Ok(raw.chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect())
    }

    pub fn i16s(&mut self, tag: &[u8; 4]) -> Result<Vec<i16>> {
        self.expect_tag(tag)?;
        let n = self.len(tag, 2)?;
        let raw = self.take(2 * n, tag)?;
        Ok(raw.chunks_exact(2).map(|c| i16::from_le_bytes(c.try_into().expect("2 bytes"))).collect())
    }

    /// Whether the next field has tag `tag` (for optional trailing sections, such as the
    /// fine-scale layer: files without it end before it).
    pub fn next_is(&self, tag: &[u8; 4]) -> bool {
        self.buf.get(self.pos..self.pos + 4) == Some(&tag[..])
    }

    /// Errors unless the whole payload was consumed.
    pub fn finish(self) -> Result<()> {
        if self.pos != self.buf.len() {
            return Err(Error::Format(format!("model file has {} unread bytes at the end", self.buf.len() - self.pos)));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> Vec<u8> {
        let mut w = Writer::new();
        w.u64(b"NVTX", 42);
        w.f64(b"BETA", -0.1);
        w.str(b"METH", "local");
        w.f64s(b"VERT", &[1.0, f64::MIN_POSITIVE, -0.0, 1e300]);
        w.usizes(b"FACE", &[0, 1, 2, usize::MAX >> 1]);
        w.finish()
    }

    #[test]
    fn round_trip_is_bit_exact() {
        let bytes = sample();
        let mut r = Reader::new(&bytes).unwrap();
        assert_eq!(r.u64(b"NVTX").unwrap(), 42);
        assert_eq!(r.f64(b"BETA").unwrap().to_bits(), (-0.1f64).to_bits());
        assert_eq!(r.str(b"METH").unwrap(), "local");
        let v = r.f64s(b"VERT").unwrap();
        assert_eq!(v[2].to_bits(), (-0.0f64).to_bits());
        assert_eq!(r.usizes(b"FACE").unwrap()[3], usize::MAX >> 1);
        r.finish().unwrap();
    }

    #[test]
    fn corruption_is_detected() {
        let bytes = sample();
        let mut flipped = bytes.clone();
        let k = flipped.len() - 3;
        flipped[k] ^= 1;
        assert!(Reader::new(&flipped).err().unwrap().to_string().contains("checksum"));
        assert!(Reader::new(&bytes[..bytes.len() - 1]).err().unwrap().to_string().contains("truncated"));
        assert!(Reader::new(b"hello").err().unwrap().to_string().contains("magic"));
        let mut v2 = bytes.clone();
        v2[8] = 99;
        assert!(Reader::new(&v2).err().unwrap().to_string().contains("version 99"));
        let mut r = Reader::new(&bytes).unwrap();
        assert!(r.f64(b"XXXX").unwrap_err().to_string().contains("expected field 'XXXX'"));
    }
    #[test]
    fn compact_arrays_and_optional_sections() {
        let mut w = Writer::new();
        w.f32s(b"F32S", &[1.5, -0.0, f32::MAX]);
        w.i16s(b"I16S", &[i16::MIN, 0, i16::MAX]);
        let bytes = w.finish();
        let mut r = Reader::new(&bytes).unwrap();
        assert!(r.next_is(b"F32S") && !r.next_is(b"I16S"));
        assert_eq!(r.f32s(b"F32S").unwrap(), vec![1.5, -0.0, f32::MAX]);
        assert_eq!(r.i16s(b"I16S").unwrap(), vec![i16::MIN, 0, i16::MAX]);
        assert!(!r.next_is(b"I16S"));
        r.finish().unwrap();
    }
}
