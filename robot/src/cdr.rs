//! CDR primitives: the encapsulation header, a bounds-checked [`Reader`], an appending
//! [`Writer`], the typed [`DecodeError`], and the [`CdrStruct`] / [`Message`] traits the Unitree
//! types implement.
//!
//! Only what the Unitree messages need: XCDR1 (plain CDR) for `@final` structs, no DHEADERs, no
//! member headers. Every primitive of size N is aligned to N bytes counted from the first byte
//! after the 4-byte encapsulation header; structs add no padding of their own; fixed arrays have
//! no length; a `sequence<T>` is a `u32` count and the elements; a `string` is a `u32` length that
//! includes the NUL, the bytes and the NUL. Reading takes either byte order (header `00 01` is
//! little-endian, `00 00` big-endian); writing is always little-endian, as the robot sends.

use std::fmt;

/// Length of the encapsulation header that starts every serialised sample.
pub const HEADER_LEN: usize = 4;

/// The header this codec writes: XCDR1 (`CDR_LE`), options zero.
pub const HEADER_LE: [u8; HEADER_LEN] = [0x00, 0x01, 0x00, 0x00];

/// Byte order of a payload, from byte 1 of its encapsulation header.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endian {
    /// `00 01`: CDR_LE, what the robot and Cyclone DDS on x86/ARM send.
    Little,
    /// `00 00`: CDR_BE.
    Big,
}

/// Why a payload could not be decoded. Offsets count bytes from the start of the payload, the
/// 4-byte encapsulation header included (so they match a hex dump of the file or Zenoh sample).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[non_exhaustive]
pub enum DecodeError {
    /// Shorter than the encapsulation header.
    #[error("{msg}: payload is {len} bytes, too short for the 4-byte encapsulation header")]
    NoHeader {
        /// The message type being decoded, e.g. `LowState_`.
        msg: &'static str,
        /// The payload length.
        len: usize,
    },

    /// The header names an encoding other than XCDR1.
    #[error(
        "{msg}: unsupported encapsulation {:02x} {:02x} ({}): expected 00 01 (XCDR1 little-endian) or 00 00 \
         (XCDR1 big-endian)",
        found[0], found[1], encapsulation_name(*found)
    )]
    Encapsulation {
        /// The message type being decoded.
        msg: &'static str,
        /// The first two header bytes.
        found: [u8; 2],
    },

    /// The payload ends inside a field.
    #[error("{msg}: truncated at {field}: need {need} bytes at offset {offset}, have {have}")]
    Truncated {
        /// The message type being decoded.
        msg: &'static str,
        /// The field path, e.g. `motor_state[12].q`.
        field: String,
        /// Bytes the field needs.
        need: usize,
        /// Where the field starts (after alignment).
        offset: usize,
        /// Bytes left from there.
        have: usize,
    },

    /// A sequence count larger than the rest of the payload could hold.
    #[error(
        "{msg}: sequence {field} claims {count} elements of at least {elem_min} bytes each (count at offset \
         {offset}), but only {have} bytes remain"
    )]
    SequenceLength {
        /// The message type being decoded.
        msg: &'static str,
        /// The sequence's field path.
        field: String,
        /// The count found.
        count: u32,
        /// The smallest encoded size of one element.
        elem_min: usize,
        /// Where the count starts.
        offset: usize,
        /// Bytes left after the count.
        have: usize,
    },

    /// A string that is not a NUL-terminated UTF-8 string.
    #[error("{msg}: string {field} at offset {offset}: {reason}")]
    BadString {
        /// The message type being decoded.
        msg: &'static str,
        /// The string's field path.
        field: String,
        /// Where its length starts.
        offset: usize,
        /// What is wrong with it.
        reason: &'static str,
    },

    /// A boolean byte other than 0 or 1.
    #[error("{msg}: {field} at offset {offset}: expected a bool (0 or 1), found {found}")]
    BadBool {
        /// The message type being decoded.
        msg: &'static str,
        /// The field path.
        field: String,
        /// Where the byte is.
        offset: usize,
        /// The byte found.
        found: u8,
    },

    /// Bytes after the last field beyond padding to a multiple of 4.
    #[error(
        "{msg}: {extra} unexpected bytes after the last field at offset {offset}, expected at most 3 bytes of \
         padding (is it another message type?)"
    )]
    TrailingBytes {
        /// The message type being decoded.
        msg: &'static str,
        /// Where the last field ended.
        offset: usize,
        /// How many bytes follow it.
        extra: usize,
    },

    /// The CRC field does not match the CRC of the other fields (LowCmd_ and LowState_).
    #[error("{msg}: crc mismatch: the message carries {found:#010x}, its fields give {computed:#010x}")]
    Crc {
        /// The message type being decoded.
        msg: &'static str,
        /// The `crc` field as received.
        found: u32,
        /// The CRC computed over the C struct layout of the other fields.
        computed: u32,
    },
}

/// What the OMG/XTypes representation identifiers in an encapsulation header stand for.
fn encapsulation_name(found: [u8; 2]) -> &'static str {
    match found {
        [0x00, 0x02] => "PL_CDR big-endian",
        [0x00, 0x03] => "PL_CDR little-endian",
        [0x00, 0x06] => "XCDR2 big-endian",
        [0x00, 0x07] => "XCDR2 little-endian",
        [0x00, 0x08] => "delimited XCDR2 big-endian",
        [0x00, 0x09] => "delimited XCDR2 little-endian",
        [0x00, 0x0a] => "PL_CDR2 big-endian",
        [0x00, 0x0b] => "PL_CDR2 little-endian",
        _ => "not a CDR encapsulation",
    }
}

/// Deepest field nesting a path keeps (the Unitree types need 2; the rest is margin).
const MAX_DEPTH: usize = 6;

/// [`Seg::index`] of a plain (not indexed) field.
const NO_INDEX: usize = usize::MAX;

/// One step of a field path: `name`, or `name[index]`.
#[derive(Debug, Clone, Copy)]
struct Seg {
    name: &'static str,
    index: usize,
}

impl fmt::Display for Seg {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self.index {
            NO_INDEX => f.write_str(self.name),
            i => write!(f, "{}[{i}]", self.name),
        }
    }
}

/// Reads one serialised sample, field by field, with a bounds check on every read.
///
/// The reader keeps the path of the struct it is in ([`enter`](Self::enter) /
/// [`leave`](Self::leave)) so that an error names the exact field (`motor_state[12].q`). Paths
/// are only rendered when an error is built (on a cold path that takes the names as scalars), so
/// a read costs an alignment, a bounds check and a load.
#[derive(Debug)]
pub struct Reader<'a> {
    msg: &'static str,
    /// The payload after the encapsulation header: CDR alignment counts from its start.
    body: &'a [u8],
    pos: usize,
    big: bool,
    path: [Seg; MAX_DEPTH],
    depth: usize,
}

macro_rules! read_prim {
    ($(#[$doc:meta] $name:ident $at:ident $($array:ident)? : $t:ty;)*) => {$(
        #[$doc]
        #[inline]
        pub fn $name(&mut self, name: &'static str) -> Result<$t, DecodeError> {
            self.$at(name, NO_INDEX)
        }

        #[inline(always)]
        fn $at(&mut self, name: &'static str, index: usize) -> Result<$t, DecodeError> {
            let bytes = self.take::<{ size_of::<$t>() }>(size_of::<$t>(), name, index)?;
            Ok(if self.big { <$t>::from_be_bytes(bytes) } else { <$t>::from_le_bytes(bytes) })
        }

        $(
        #[doc = concat!("Reads a fixed array of `", stringify!($t), "` (no length prefix).")]
        #[inline(always)]
        pub fn $array<const N: usize>(&mut self, name: &'static str) -> Result<[$t; N], DecodeError> {
            let mut out = [<$t>::default(); N];
            for (i, v) in out.iter_mut().enumerate() {
                *v = self.$at(name, i)?;
            }
            Ok(out)
        }
        )?
    )*};
}

impl<'a> Reader<'a> {
    /// Checks the encapsulation header of `payload` and positions the reader on the first field.
    /// `msg` is the message type's IDL name, used in every error.
    pub fn new(msg: &'static str, payload: &'a [u8]) -> Result<Self, DecodeError> {
        let Some((header, body)) = payload.split_first_chunk::<HEADER_LEN>() else {
            return Err(DecodeError::NoHeader { msg, len: payload.len() });
        };
        // Bytes 2-3 are options (XTypes may count trailing padding there); they are ignored.
        let big = match [header[0], header[1]] {
            [0x00, 0x01] => false,
            [0x00, 0x00] => true,
            found => return Err(DecodeError::Encapsulation { msg, found }),
        };
        Ok(Reader { msg, body, pos: 0, big, path: [Seg { name: "", index: NO_INDEX }; MAX_DEPTH], depth: 0 })
    }

    /// The payload's byte order.
    pub fn endian(&self) -> Endian {
        if self.big { Endian::Big } else { Endian::Little }
    }

    /// The current offset from the start of the payload (header included).
    pub fn offset(&self) -> usize {
        HEADER_LEN + self.pos
    }

    /// Enters the struct field `name`; later errors are reported under `name.`.
    #[inline]
    pub fn enter(&mut self, name: &'static str) {
        self.push(Seg { name, index: NO_INDEX });
    }

    /// Enters element `index` of the array or sequence field `name` (`name[index].`).
    #[inline]
    pub fn enter_index(&mut self, name: &'static str, index: usize) {
        self.push(Seg { name, index });
    }

    /// Leaves the innermost field entered with [`enter`](Self::enter) or
    /// [`enter_index`](Self::enter_index).
    #[inline]
    pub fn leave(&mut self) {
        self.depth = self.depth.saturating_sub(1);
    }

    #[inline]
    fn push(&mut self, seg: Seg) {
        if let Some(slot) = self.path.get_mut(self.depth) {
            *slot = seg;
        }
        self.depth += 1;
    }

    /// Reads the nested struct field `name`.
    #[inline]
    pub fn read_struct<T: CdrStruct>(&mut self, name: &'static str) -> Result<T, DecodeError> {
        self.enter(name);
        let v = T::read_cdr(self)?;
        self.leave();
        Ok(v)
    }

    /// Reads a fixed array of structs (no length prefix).
    #[inline]
    pub fn read_struct_array<T: CdrStruct + Copy + Default, const N: usize>(
        &mut self,
        name: &'static str,
    ) -> Result<[T; N], DecodeError> {
        let mut out = [T::default(); N];
        for (i, v) in out.iter_mut().enumerate() {
            self.enter_index(name, i);
            *v = T::read_cdr(self)?;
            self.leave();
        }
        Ok(out)
    }

    /// Reads a `sequence<T>` of structs: a `u32` count, then the elements.
    pub fn read_struct_seq<T: CdrStruct>(&mut self, name: &'static str) -> Result<Vec<T>, DecodeError> {
        let n = self.seq_len(name, T::MIN_CDR_SIZE)?;
        let mut out = Vec::with_capacity(n);
        for i in 0..n {
            self.enter_index(name, i);
            out.push(T::read_cdr(self)?);
            self.leave();
        }
        Ok(out)
    }

    read_prim! {
        /// Reads a `uint8`.
        u8 u8_at: u8;
        /// Reads an `int16`.
        i16 i16_at i16_array: i16;
        /// Reads a `uint16`.
        u16 u16_at u16_array: u16;
        /// Reads an `int32`.
        i32 i32_at i32_array: i32;
        /// Reads a `uint32`.
        u32 u32_at u32_array: u32;
        /// Reads an `int64` (aligned to 8, as XCDR1 wants).
        i64 i64_at i64_array: i64;
        /// Reads a `float32`.
        f32 f32_at f32_array: f32;
    }

    /// Reads a fixed array of `uint8` (no length prefix) in one piece.
    #[inline]
    pub fn u8_array<const N: usize>(&mut self, name: &'static str) -> Result<[u8; N], DecodeError> {
        self.take::<N>(1, name, NO_INDEX)
    }

    /// Reads a `boolean`: one byte that must be 0 or 1.
    pub fn bool(&mut self, name: &'static str) -> Result<bool, DecodeError> {
        let offset = self.offset();
        match self.u8(name)? {
            0 => Ok(false),
            1 => Ok(true),
            found => Err(DecodeError::BadBool { msg: self.msg, field: self.field(name, NO_INDEX), offset, found }),
        }
    }

    /// Reads the count of a `sequence` field and checks that `count` elements of at least
    /// `elem_min` bytes each fit in the rest of the payload, so an absurd count is an error
    /// rather than a huge allocation.
    pub fn seq_len(&mut self, name: &'static str, elem_min: usize) -> Result<usize, DecodeError> {
        let offset = HEADER_LEN + align_up(self.pos, 4);
        let count = self.u32(name)?;
        let have = self.remaining();
        let fits = usize::try_from(count).ok().filter(|n| n.checked_mul(elem_min).is_some_and(|need| need <= have));
        let Some(n) = fits else {
            let field = self.field(name, NO_INDEX);
            return Err(DecodeError::SequenceLength { msg: self.msg, field, count, elem_min, offset, have });
        };
        Ok(n)
    }

    /// Reads a `sequence<uint8>`.
    pub fn byte_seq(&mut self, name: &'static str) -> Result<Vec<u8>, DecodeError> {
        let n = self.seq_len(name, 1)?;
        Ok(self.take_slice(n, name)?.to_vec())
    }

    /// Reads a `string`: a `u32` length including the NUL, the UTF-8 bytes, the NUL.
    pub fn string(&mut self, name: &'static str) -> Result<String, DecodeError> {
        let offset = HEADER_LEN + align_up(self.pos, 4);
        let len = usize::try_from(self.u32(name)?).unwrap_or(usize::MAX);
        let bad =
            |r: &Self, reason| DecodeError::BadString { msg: r.msg, field: r.field(name, NO_INDEX), offset, reason };
        if len == 0 {
            return Err(bad(self, "length 0, expected at least 1 (the terminating NUL)"));
        }
        let bytes = self.take_slice(len, name)?;
        let Some((&0, text)) = bytes.split_last() else {
            return Err(bad(self, "missing the terminating NUL"));
        };
        match std::str::from_utf8(text) {
            Ok(s) => Ok(s.to_owned()),
            Err(_) => Err(bad(self, "not valid UTF-8")),
        }
    }

    /// Ends decoding: what follows the last field may only be padding to a multiple of 4.
    pub fn finish(self) -> Result<(), DecodeError> {
        let extra = self.remaining();
        if extra == 0 || (extra < 4 && self.body.len().is_multiple_of(4)) {
            Ok(())
        } else {
            Err(DecodeError::TrailingBytes { msg: self.msg, offset: self.offset(), extra })
        }
    }

    fn remaining(&self) -> usize {
        self.body.len().saturating_sub(self.pos)
    }

    #[inline(always)]
    fn take<const S: usize>(&mut self, align: usize, name: &'static str, index: usize) -> Result<[u8; S], DecodeError> {
        let start = align_up(self.pos, align);
        // `pos` never exceeds the body length, so the sum cannot wrap; were it to, `get` would
        // see `end < start` and refuse.
        let end = start.wrapping_add(S);
        match self.body.get(start..end).and_then(|b| <[u8; S]>::try_from(b).ok()) {
            Some(bytes) => {
                self.pos = end;
                Ok(bytes)
            }
            None => Err(self.truncated(name, index, S, start)),
        }
    }

    fn take_slice(&mut self, n: usize, name: &'static str) -> Result<&'a [u8], DecodeError> {
        let start = self.pos;
        let body = self.body;
        let Some(bytes) = start.checked_add(n).and_then(|end| body.get(start..end)) else {
            return Err(self.truncated(name, NO_INDEX, n, start));
        };
        self.pos = start + n;
        Ok(bytes)
    }

    #[cold]
    #[inline(never)]
    fn truncated(&self, name: &'static str, index: usize, need: usize, start: usize) -> DecodeError {
        DecodeError::Truncated {
            msg: self.msg,
            field: self.field(name, index),
            need,
            offset: HEADER_LEN + start,
            have: self.body.len().saturating_sub(start),
        }
    }

    /// Renders the current path plus the leaf, e.g. `motor_state[12].q`.
    #[cold]
    fn field(&self, name: &'static str, index: usize) -> String {
        let mut s = String::new();
        for seg in self.path.iter().take(self.depth) {
            s.push_str(&seg.to_string());
            s.push('.');
        }
        s.push_str(&Seg { name, index }.to_string());
        s
    }
}

/// `pos` rounded up to a multiple of `n` (a power of two).
#[inline(always)]
fn align_up(pos: usize, n: usize) -> usize {
    (pos + (n - 1)) & !(n - 1)
}

/// Appends one serialised sample (header + little-endian CDR) to a caller's buffer.
///
/// It never allocates when the buffer's spare capacity holds the sample: the control path keeps
/// one `Vec<u8>` per topic, calls `clear()`, and encodes into it every tick.
#[derive(Debug)]
pub struct Writer<'a> {
    out: &'a mut Vec<u8>,
    base: usize,
}

macro_rules! write_prim {
    ($(#[$doc:meta] $name:ident $($array:ident)? : $t:ty;)*) => {$(
        #[$doc]
        #[inline]
        pub fn $name(&mut self, v: $t) {
            self.align(size_of::<$t>());
            self.out.extend_from_slice(&v.to_le_bytes());
        }

        $(
        #[doc = concat!("Writes a fixed array of `", stringify!($t), "` (no length prefix).")]
        #[inline]
        pub fn $array(&mut self, vs: &[$t]) {
            for &v in vs {
                self.$name(v);
            }
        }
        )?
    )*};
}

impl<'a> Writer<'a> {
    /// Reserves `size_hint` bytes (a no-op when the capacity is already there) and appends the
    /// little-endian XCDR1 header. Alignment counts from the end of that header.
    pub fn new(out: &'a mut Vec<u8>, size_hint: usize) -> Self {
        out.reserve(size_hint);
        out.extend_from_slice(&HEADER_LE);
        let base = out.len();
        Writer { out, base }
    }

    /// Pads with zeros to a multiple of `n` (a power of two) counted from the end of the header.
    #[inline(always)]
    fn align(&mut self, n: usize) {
        let pad = self.base.wrapping_sub(self.out.len()) & (n - 1);
        if pad != 0 {
            self.pad(pad);
        }
    }

    fn pad(&mut self, pad: usize) {
        const ZEROS: [u8; 8] = [0; 8];
        self.out.extend_from_slice(&ZEROS[..pad]);
    }

    write_prim! {
        /// Writes a `uint8`.
        u8: u8;
        /// Writes an `int16`.
        i16 i16_array: i16;
        /// Writes a `uint16`.
        u16 u16_array: u16;
        /// Writes an `int32`.
        i32 i32_array: i32;
        /// Writes a `uint32`.
        u32 u32_array: u32;
        /// Writes an `int64` (aligned to 8).
        i64 i64_array: i64;
        /// Writes a `float32`.
        f32 f32_array: f32;
    }

    /// Writes a fixed array of `uint8` (no length prefix).
    #[inline]
    pub fn u8_array(&mut self, vs: &[u8]) {
        self.out.extend_from_slice(vs);
    }

    /// Writes a `boolean` as one byte.
    pub fn bool(&mut self, v: bool) {
        self.u8(u8::from(v));
    }

    /// Writes a sequence count. Counts above `u32::MAX` cannot be represented and are written
    /// as `u32::MAX` (no Unitree message comes near).
    pub fn seq_len(&mut self, n: usize) {
        self.u32(u32::try_from(n).unwrap_or(u32::MAX));
    }

    /// Writes a `sequence<uint8>`.
    pub fn byte_seq(&mut self, bytes: &[u8]) {
        self.seq_len(bytes.len());
        self.out.extend_from_slice(bytes);
    }

    /// Writes a `sequence<T>` of structs.
    pub fn struct_seq<T: CdrStruct>(&mut self, items: &[T]) {
        self.seq_len(items.len());
        for item in items {
            item.write_cdr(self);
        }
    }

    /// Writes a `string`: length including the NUL, the bytes, the NUL.
    pub fn string(&mut self, s: &str) {
        self.seq_len(s.len() + 1);
        self.out.extend_from_slice(s.as_bytes());
        self.out.push(0);
    }
}

/// A struct with a fixed CDR layout, readable and writable at any position of a sample.
pub trait CdrStruct: Sized {
    /// A lower bound of the bytes one value takes (without alignment padding): the reader refuses
    /// a sequence count that could not fit before it allocates.
    const MIN_CDR_SIZE: usize;

    /// Reads the fields in IDL order.
    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError>;

    /// Writes the fields in IDL order.
    fn write_cdr(&self, w: &mut Writer<'_>);
}

/// A top-level message: a [`CdrStruct`] that travels as one sample (header + CDR), as on a DDS
/// topic or a Zenoh key bridged from one.
pub trait Message: CdrStruct {
    /// The IDL name used in errors and on the command line, e.g. `LowState_`.
    const NAME: &'static str;
    /// The DDS type name, e.g. `unitree_hg::msg::dds_::LowState_`.
    const TYPE_NAME: &'static str;

    /// Bytes to reserve before encoding this value (the exact payload size for fixed layouts).
    fn size_hint(&self) -> usize;

    /// Decodes one payload (header + CDR). Does not check a CRC: see
    /// [`decode_checked`](Self::decode_checked).
    fn decode(payload: &[u8]) -> Result<Self, DecodeError> {
        let mut r = Reader::new(Self::NAME, payload)?;
        let v = Self::read_cdr(&mut r)?;
        r.finish()?;
        Ok(v)
    }

    /// Checks what the fields can check about themselves: the CRC of `LowCmd_` and `LowState_`;
    /// nothing for the other types.
    fn check(&self) -> Result<(), DecodeError> {
        Ok(())
    }

    /// [`decode`](Self::decode), then [`check`](Self::check): what a receiver should use.
    fn decode_checked(payload: &[u8]) -> Result<Self, DecodeError> {
        let v = Self::decode(payload)?;
        v.check()?;
        Ok(v)
    }

    /// Appends the payload (header + CDR) to `out`, every field as it is.
    fn encode(&self, out: &mut Vec<u8>) {
        let mut w = Writer::new(out, self.size_hint());
        self.write_cdr(&mut w);
    }

    /// Appends the payload with the CRC computed from the other fields (`LowCmd_`, `LowState_`);
    /// for the types without a CRC it is [`encode`](Self::encode). What a sender should use.
    fn encode_with_crc(&self, out: &mut Vec<u8>) {
        self.encode(out);
    }

    /// The payload in a new buffer of the right size.
    fn to_bytes(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(self.size_hint());
        self.encode(&mut out);
        out
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn header_selects_the_byte_order() {
        let le = [0, 1, 0, 0, 0x78, 0x56, 0x34, 0x12];
        let be = [0, 0, 0, 0, 0x12, 0x34, 0x56, 0x78];
        for buf in [&le, &be] {
            let mut r = Reader::new("T_", buf).unwrap();
            assert_eq!(r.u32("x").unwrap(), 0x1234_5678);
            r.finish().unwrap();
        }
        assert_eq!(Reader::new("T_", &be).unwrap().endian(), Endian::Big);
    }

    #[test]
    fn bad_headers_are_named() {
        assert_eq!(
            Reader::new("T_", &[0, 1, 0]).unwrap_err().to_string(),
            "T_: payload is 3 bytes, too short for the 4-byte encapsulation header"
        );
        assert_eq!(
            Reader::new("T_", &[0, 7, 0, 0]).unwrap_err().to_string(),
            "T_: unsupported encapsulation 00 07 (XCDR2 little-endian): expected 00 01 (XCDR1 little-endian) or \
             00 00 (XCDR1 big-endian)"
        );
    }

    #[test]
    fn primitives_align_from_the_end_of_the_header() {
        let mut out = Vec::new();
        let mut w = Writer::new(&mut out, 0);
        w.u8(0xaa);
        w.i16(-2);
        w.u8(0xbb);
        w.u32(7);
        w.i64(-1);
        w.bool(true);
        w.string("hi");
        w.byte_seq(&[9, 8]);
        #[rustfmt::skip]
        let want = [
            0, 1, 0, 0,
            0xaa, 0, 0xfe, 0xff, 0xbb, 0, 0, 0, 7, 0, 0, 0, 0, 0, 0, 0,
            0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff, 0xff,
            1, 0, 0, 0, 3, 0, 0, 0, b'h', b'i', 0, 0, 2, 0, 0, 0, 9, 8,
        ];
        assert_eq!(out, want);
        let mut r = Reader::new("T_", &out).unwrap();
        assert_eq!(r.u8("a").unwrap(), 0xaa);
        assert_eq!(r.i16("b").unwrap(), -2);
        assert_eq!(r.u8("c").unwrap(), 0xbb);
        assert_eq!(r.u32("d").unwrap(), 7);
        assert_eq!(r.i64("e").unwrap(), -1);
        assert!(r.bool("f").unwrap());
        assert_eq!(r.string("g").unwrap(), "hi");
        assert_eq!(r.byte_seq("h").unwrap(), [9, 8]);
        r.finish().unwrap();
    }

    #[test]
    fn truncation_names_the_field_path() {
        let buf = [0, 1, 0, 0, 1, 0, 0, 0, 0, 0, 0x80, 0x3f, 2, 3, 4];
        let mut r = Reader::new("T_", &buf).unwrap();
        r.enter_index("motor_state", 12);
        r.u8("mode").unwrap();
        assert_eq!(r.f32("q").unwrap(), 1.0);
        assert_eq!(
            r.f32("dq").unwrap_err().to_string(),
            "T_: truncated at motor_state[12].dq: need 4 bytes at offset 12, have 3"
        );
        let mut r = Reader::new("T_", &buf[..6]).unwrap();
        r.enter("imu_state");
        r.u8("x").unwrap();
        assert_eq!(
            r.f32_array::<4>("quaternion").unwrap_err().to_string(),
            "T_: truncated at imu_state.quaternion[0]: need 4 bytes at offset 8, have 0"
        );
    }

    #[test]
    fn absurd_sequence_counts_are_refused_before_allocating() {
        let buf = [0, 1, 0, 0, 0xff, 0xff, 0xff, 0xff, 0, 0];
        let err = Reader::new("T_", &buf).unwrap().seq_len("motor_state", 53).unwrap_err();
        assert_eq!(
            err.to_string(),
            "T_: sequence motor_state claims 4294967295 elements of at least 53 bytes each (count at offset 4), \
             but only 2 bytes remain"
        );
        let err = Reader::new("T_", &buf).unwrap().string("parameter").unwrap_err();
        assert!(matches!(err, DecodeError::Truncated { need: 4_294_967_295, .. }), "{err}");
    }

    #[test]
    fn strings_and_bools_are_validated() {
        let no_nul = [0, 1, 0, 0, 2, 0, 0, 0, b'a', b'b'];
        let err = Reader::new("T_", &no_nul).unwrap().string("data").unwrap_err();
        assert_eq!(err.to_string(), "T_: string data at offset 4: missing the terminating NUL");
        let empty = [0, 1, 0, 0, 0, 0, 0, 0];
        let err = Reader::new("T_", &empty).unwrap().string("data").unwrap_err();
        assert!(err.to_string().contains("length 0"), "{err}");
        let latin1 = [0, 1, 0, 0, 2, 0, 0, 0, 0xe9, 0];
        let err = Reader::new("T_", &latin1).unwrap().string("data").unwrap_err();
        assert!(err.to_string().ends_with("not valid UTF-8"), "{err}");
        let err = Reader::new("T_", &[0, 1, 0, 0, 2]).unwrap().bool("noreply").unwrap_err();
        assert_eq!(err.to_string(), "T_: noreply at offset 4: expected a bool (0 or 1), found 2");
    }

    #[test]
    fn only_padding_may_follow_the_last_field() {
        let mut r = Reader::new("T_", &[0, 1, 0, 0, 1, 0, 0, 0]).unwrap();
        r.u8("a").unwrap();
        r.finish().unwrap();
        let mut r = Reader::new("T_", &[0, 1, 0, 0, 1, 0, 0, 0, 0]).unwrap();
        r.u8("a").unwrap();
        assert_eq!(
            r.finish().unwrap_err().to_string(),
            "T_: 4 unexpected bytes after the last field at offset 5, expected at most 3 bytes of padding (is it \
             another message type?)"
        );
    }

    #[test]
    fn writing_into_spare_capacity_does_not_reallocate() {
        let mut out = Vec::with_capacity(64);
        let ptr = out.as_ptr();
        let mut w = Writer::new(&mut out, 64);
        w.u32_array(&[1; 15]);
        assert_eq!((out.as_ptr(), out.capacity(), out.len()), (ptr, 64, 64));
    }
}
