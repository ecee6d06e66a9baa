//! OMG CDR (version 1), the byte layout ROS 2 messages take in a bag.
//!
//! Only what rosbag2 writes: a 4-byte encapsulation header (`00 00` big-,
//! `00 01` little-endian) and then primitives aligned to their own size,
//! counted from the end of that header. Strings and sequences carry a
//! `u32` length first; a string's length counts its NUL.
//!
//! Hand-written rather than a serde format because the reader must borrow
//! a PointCloud2's `data` (megabytes) from the message without a copy, and
//! every message we read is five fixed layouts (see [`super::ros`]).

/// What went wrong inside one message; the caller names the file, topic
/// and message index.
pub type CdrResult<T> = std::result::Result<T, String>;

/// Reads one CDR message front to back.
pub struct CdrReader<'a> {
    buf: &'a [u8],
    pos: usize,
    big_endian: bool,
}

const HEADER: usize = 4;

impl<'a> CdrReader<'a> {
    pub fn new(buf: &'a [u8]) -> CdrResult<CdrReader<'a>> {
        if buf.len() < HEADER {
            return Err(format!(
                "{} bytes: shorter than the 4-byte CDR header",
                buf.len()
            ));
        }
        let big_endian = match (buf[0], buf[1]) {
            (0, 0) => true,
            (0, 1) => false,
            (a, b) => {
                return Err(format!(
                    "CDR encapsulation {a:#04x}{b:02x} is neither plain CDR big- (0x0000) nor little-endian (0x0001)"
                ));
            }
        };
        Ok(CdrReader {
            buf,
            pos: HEADER,
            big_endian,
        })
    }

    fn align(&mut self, n: usize) {
        let rel = self.pos - HEADER;
        self.pos = HEADER + rel.div_ceil(n) * n;
    }

    fn take(&mut self, n: usize, what: &str) -> CdrResult<&'a [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        let Some(end) = end else {
            return Err(format!(
                "{what}: needs {n} bytes at offset {}, the message has {}",
                self.pos,
                self.buf.len()
            ));
        };
        let s = &self.buf[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn array<const N: usize>(&mut self, what: &str) -> CdrResult<[u8; N]> {
        self.align(N);
        let s = self.take(N, what)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        if self.big_endian {
            a.reverse();
        }
        Ok(a)
    }

    pub fn u8(&mut self, what: &str) -> CdrResult<u8> {
        Ok(self.take(1, what)?[0])
    }

    pub fn bool(&mut self, what: &str) -> CdrResult<bool> {
        Ok(self.u8(what)? != 0)
    }

    pub fn u32(&mut self, what: &str) -> CdrResult<u32> {
        Ok(u32::from_le_bytes(self.array(what)?))
    }

    pub fn i32(&mut self, what: &str) -> CdrResult<i32> {
        Ok(i32::from_le_bytes(self.array(what)?))
    }

    pub fn f64(&mut self, what: &str) -> CdrResult<f64> {
        Ok(f64::from_le_bytes(self.array(what)?))
    }

    /// A sequence's element count, checked against the bytes left (each
    /// element is at least `min_size` bytes) so a lying count cannot make
    /// the caller reserve gigabytes.
    pub fn len(&mut self, what: &str, min_size: usize) -> CdrResult<usize> {
        let n = self.u32(what)? as usize;
        let left = self.buf.len() - self.pos;
        if n.saturating_mul(min_size.max(1)) > left {
            return Err(format!(
                "{what}: {n} elements claimed, only {left} bytes left"
            ));
        }
        Ok(n)
    }

    pub fn string(&mut self, what: &str) -> CdrResult<String> {
        let n = self.len(what, 1)?;
        let s = self.take(n, what)?;
        // the length counts a trailing NUL; be lenient when a writer left it out
        let s = s.strip_suffix(&[0]).unwrap_or(s);
        String::from_utf8(s.to_vec()).map_err(|_| format!("{what}: not UTF-8"))
    }

    /// A `uint8[]`, borrowed from the message.
    pub fn bytes(&mut self, what: &str) -> CdrResult<&'a [u8]> {
        let n = self.len(what, 1)?;
        self.take(n, what)
    }
}

/// Writes one CDR message, little-endian (as every ROS 2 host does), or
/// big-endian for tests of readers.
pub struct CdrWriter {
    buf: Vec<u8>,
    big_endian: bool,
}

impl CdrWriter {
    pub fn new(big_endian: bool) -> CdrWriter {
        CdrWriter {
            buf: vec![0, u8::from(!big_endian), 0, 0],
            big_endian,
        }
    }

    fn align(&mut self, n: usize) {
        let rel = self.buf.len() - HEADER;
        self.buf.resize(HEADER + rel.div_ceil(n) * n, 0);
    }

    fn put<const N: usize>(&mut self, mut le: [u8; N]) {
        self.align(N);
        if self.big_endian {
            le.reverse();
        }
        self.buf.extend_from_slice(&le);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }

    pub fn u32(&mut self, v: u32) {
        self.put(v.to_le_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.put(v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.put(v.to_le_bytes());
    }

    pub fn string(&mut self, s: &str) {
        self.u32(s.len() as u32 + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    pub fn bytes(&mut self, b: &[u8]) {
        self.u32(b.len() as u32);
        self.buf.extend_from_slice(b);
    }

    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn alignment_counts_from_the_end_of_the_header_in_both_byte_orders() {
        for big in [false, true] {
            let mut w = CdrWriter::new(big);
            w.u8(7);
            w.f64(1.5);
            w.string("map");
            w.u32(9);
            let b = w.finish();
            // 4 header + 1 + 7 padding + 8 + 4 + 4 ("map\0") + 4
            assert_eq!(b.len(), 32);
            let mut r = CdrReader::new(&b).unwrap();
            assert_eq!(r.u8("a").unwrap(), 7);
            assert_eq!(r.f64("b").unwrap(), 1.5);
            assert_eq!(r.string("c").unwrap(), "map");
            assert_eq!(r.u32("d").unwrap(), 9);
            assert!(r.u32("e").unwrap_err().contains("needs 4 bytes"));
        }
    }

    #[test]
    fn a_lying_length_is_an_error_not_an_allocation() {
        let mut w = CdrWriter::new(false);
        w.u32(u32::MAX);
        let b = w.finish();
        let e = CdrReader::new(&b).unwrap().bytes("data").unwrap_err();
        assert!(e.contains("elements claimed"), "{e}");
    }
}
