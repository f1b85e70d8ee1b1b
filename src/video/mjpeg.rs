//! MJPEG: a stream of concatenated JPEG frames, as V4L2 MJPG cameras deliver them and as
//! `*.mjpeg` / `*.mjpg` files store them.
//!
//! [`super::open`] uses [`MjpegReader`] for those files (the file camera and replay use the
//! same reader on recorded camera output). The work is split in two:
//! - [`JpegSplitter`] (sans-IO) finds where each frame starts and ends in a byte buffer. It
//!   walks the marker segments by their lengths, because the bytes `FF D9` (EOI) may appear
//!   inside an APP or COM segment; inside entropy-coded data they cannot (a data `FF` is
//!   always followed by a stuffed `00`), so there it scans for the next real marker. Garbage
//!   between frames is skipped up to the next `FF D8 FF` (SOI followed by a marker).
//! - Each frame is decoded by the `image` crate's JPEG decoder. Webcams usually omit the
//!   Huffman tables (DHT) from MJPEG frames and rely on the standard ones (the AVI1 MJPEG
//!   convention); a frame without DHT before its first SOS gets the tables of ITU-T T.81
//!   Annex K.3 inserted before that SOS.
//!
//! After a bad frame (undecodable, broken marker structure, a new SOI before EOI) the
//! reader reports it with its index and resumes at the next SOI; an I/O error ends the
//! stream.

use super::{Frame, FrameProblem, VideoError};
use crate::vision::RgbImage;
use std::io::Read;

const SOI: u8 = 0xD8;
const EOI: u8 = 0xD9;
const SOS: u8 = 0xDA;
const DHT: u8 = 0xC4;
const DAC: u8 = 0xCC;
const DQT: u8 = 0xDB;
const DNL: u8 = 0xDC;
const DRI: u8 = 0xDD;
const COM: u8 = 0xFE;

/// A frame that grows past this without an EOI is reported broken, so a stream of garbage
/// after an SOI cannot make the reader buffer without bound.
pub const MAX_FRAME_BYTES: usize = 64 << 20;

/// Bytes asked of the reader at a time.
const READ_CHUNK: usize = 64 << 10;

/// Where a frame found by [`JpegSplitter`] lies: the first `len` bytes of the buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct JpegSpan {
    pub len: usize,
    /// Offset of the first SOS marker when no DHT segment precedes it: the standard
    /// tables must be inserted there.
    pub dht_insert_at: Option<usize>,
}

/// What the splitter found at the front of the buffer.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Split {
    /// Drop this many bytes of garbage from the front, then call again.
    Skip(usize),
    /// A complete frame starts the buffer; drop `span.len` bytes after using them.
    Frame(JpegSpan),
    /// The frame starting the buffer is broken; drop `resume` bytes and call again.
    Broken { resume: usize, reason: String },
    /// Append more input and call again (the splitter keeps its place).
    NeedMore,
    /// End of input, nothing left.
    End,
}

#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
enum State {
    #[default]
    SeekSoi,
    /// At `pos` a marker is expected.
    Markers,
    /// Inside entropy-coded data after an SOS, scanning from `pos`.
    Entropy,
}

/// Finds JPEG frames in a growing byte buffer. The caller owns the buffer: it calls
/// [`JpegSplitter::split`] with what it has, removes bytes from the front as told, appends
/// input on [`Split::NeedMore`]. Once inside a frame, the frame starts at offset 0; the
/// splitter remembers how far it got, so appending input never rescans a frame.
///
/// # Linear time on hostile input
///
/// After a broken frame the search resumes just after its SOI, so every `FF D8 FF` inside
/// the broken span is tried as a frame start. The walk from a start is deterministic: from
/// a given byte in a given state (expecting a marker, or scanning entropy-coded data) it
/// always goes the same way. So the splitter remembers, by absolute stream offset, every
/// byte a walk has stood on; a later walk that steps on one of them would follow the
/// earlier, broken walk and is reported broken at once instead of walking it again. Each
/// byte is thus examined by at most one walk per state, and a stream of false starts
/// costs time linear in its length (without the memory, a span of nested false starts
/// costs time quadratic in its length). The memory is two bits per buffered byte.
#[derive(Clone, Debug, Default)]
pub struct JpegSplitter {
    walk: Walk,
    /// Stream offset of the caller's `buf[0]`: the bytes dropped so far.
    consumed: u64,
    /// Offsets where a walk stood while expecting a marker.
    seen_markers: PosSet,
    /// Offsets a walk scanned as entropy-coded data.
    seen_entropy: PosSet,
}

/// Where the walk through the current frame is.
#[derive(Clone, Copy, Debug, Default)]
struct Walk {
    state: State,
    pos: usize,
    /// Whether a DHT segment has been seen in this frame so far.
    dht_seen: bool,
    /// Offset of the first SOS and whether a DHT came before it.
    first_sos: Option<(usize, bool)>,
}

/// A set of stream offsets at or above a moving floor, as a bitmap (one bit per byte).
#[derive(Clone, Debug, Default)]
struct PosSet {
    /// Offset of bit 0 of `words[0]`; a multiple of 64.
    base: u64,
    words: std::collections::VecDeque<u64>,
}

impl PosSet {
    fn slot(&self, at: u64) -> Option<(usize, u64)> {
        let rel = at.checked_sub(self.base)?;
        Some((usize::try_from(rel / 64).ok()?, 1u64 << (rel % 64)))
    }

    fn contains(&self, at: u64) -> bool {
        self.slot(at)
            .and_then(|(word, bit)| self.words.get(word).map(|w| w & bit != 0))
            .unwrap_or(false)
    }

    /// Adds `at`; offsets under the floor are ignored (they are gone from the buffer).
    fn insert(&mut self, at: u64) {
        if let Some((word, bit)) = self.slot(at) {
            if word >= self.words.len() {
                self.words.resize(word + 1, 0);
            }
            self.words[word] |= bit;
        }
    }

    /// Forgets everything under `floor` (whole words only).
    fn forget_below(&mut self, floor: u64) {
        while self.base + 64 <= floor {
            if self.words.pop_front().is_none() {
                self.base = floor - floor % 64;
                return;
            }
            self.base += 64;
        }
    }
}

/// Why a walk that ran into an earlier broken walk stops.
const JOINS_BROKEN: &str =
    "its marker segments run into those of an earlier broken frame (no end of frame there)";

impl JpegSplitter {
    pub fn new() -> Self {
        Self::default()
    }

    /// Looks at `buf` (the unconsumed input; `eof` = no more will come) and says what is
    /// at its front. Never panics, whatever the bytes. The caller must drop from the front
    /// exactly what the answer says (the splitter counts it to know stream offsets).
    pub fn split(&mut self, buf: &[u8], eof: bool) -> Split {
        let answer = self.split_walk(buf, eof);
        let dropped = match &answer {
            Split::Skip(n) => *n,
            Split::Frame(span) => span.len,
            Split::Broken { resume, .. } => *resume,
            Split::NeedMore | Split::End => 0,
        };
        self.consumed += dropped.min(buf.len()) as u64;
        self.seen_markers.forget_below(self.consumed);
        self.seen_entropy.forget_below(self.consumed);
        answer
    }

    /// Moves the walk to `pos`, where a marker is expected. False when an earlier walk
    /// already stood there expecting a marker: this walk would go the same, broken way.
    fn goto_marker(&mut self, pos: usize) -> bool {
        let at = self.consumed + pos as u64;
        self.walk.pos = pos;
        if self.seen_markers.contains(at) {
            return false;
        }
        self.seen_markers.insert(at);
        true
    }

    fn split_walk(&mut self, buf: &[u8], eof: bool) -> Split {
        loop {
            match self.walk.state {
                State::SeekSoi => {
                    // SOI must be followed by another marker: a lone FF D8 in garbage is
                    // not taken for a frame.
                    match buf.windows(3).position(|w| w == [0xFF, SOI, 0xFF]) {
                        Some(0) => {
                            self.walk = Walk {
                                state: State::Markers,
                                ..Walk::default()
                            };
                            if !self.goto_marker(2) {
                                return self.broken(2, JOINS_BROKEN.into());
                            }
                        }
                        Some(at) => return Split::Skip(at),
                        None => {
                            // Keep two bytes that may be the start of an SOI split by a read.
                            let keep = if eof { 0 } else { 2 };
                            let garbage = buf.len().saturating_sub(keep);
                            if garbage > 0 {
                                return Split::Skip(garbage);
                            }
                            return if eof { Split::End } else { Split::NeedMore };
                        }
                    }
                }
                State::Markers => {
                    let pos = self.walk.pos;
                    let Some(&byte) = buf.get(pos) else {
                        return self.more(buf, eof);
                    };
                    if byte != 0xFF {
                        // Resume the search just after this frame's SOI: a corrupt length
                        // may have carried the walk past the start of the next frame.
                        return self.broken(
                            2,
                            format!("expected a marker at byte {pos}, found 0x{byte:02X}"),
                        );
                    }
                    // Any number of FF fill bytes may precede the marker code; each is a
                    // place a walk may arrive at, so each is remembered.
                    let mut m = pos + 1;
                    loop {
                        match buf.get(m) {
                            None => {
                                // Resume at the last fill byte, already remembered.
                                self.walk.pos = m - 1;
                                return self.more(buf, eof);
                            }
                            Some(0xFF) => {
                                if !self.goto_marker(m) {
                                    return self.broken(2, JOINS_BROKEN.into());
                                }
                                m += 1;
                            }
                            Some(_) => break,
                        }
                    }
                    match buf[m] {
                        EOI => {
                            let span = JpegSpan {
                                len: m + 1,
                                dht_insert_at: match self.walk.first_sos {
                                    Some((at, false)) => Some(at),
                                    _ => None,
                                },
                            };
                            self.walk = Walk::default();
                            return Split::Frame(span);
                        }
                        SOI => {
                            return self.broken(
                                m - 1,
                                "a new frame starts (SOI) before this one ended (EOI)".into(),
                            )
                        }
                        // Standalone markers without a length.
                        0xD0..=0xD7 | 0x01 => {
                            if !self.goto_marker(m + 1) {
                                return self.broken(2, JOINS_BROKEN.into());
                            }
                        }
                        0x00 => {
                            return self.broken(
                                2,
                                format!(
                                    "stuffed byte FF00 outside entropy-coded data at byte {}",
                                    m - 1
                                ),
                            )
                        }
                        marker => {
                            let Some(len_bytes) = buf.get(m + 1..m + 3) else {
                                // Wait at the last fill byte (already remembered).
                                self.walk.pos = m - 1;
                                return self.more(buf, eof);
                            };
                            let len = usize::from(u16::from_be_bytes([len_bytes[0], len_bytes[1]]));
                            if len < 2 {
                                return self
                                    .broken(2, format!("marker FF{marker:02X} has length {len}"));
                            }
                            if marker == DHT {
                                self.walk.dht_seen = true;
                            }
                            // May point past the data read so far; the next call resumes there.
                            let next = m + 1 + len;
                            if marker == SOS {
                                if self.walk.first_sos.is_none() {
                                    self.walk.first_sos = Some((m - 1, self.walk.dht_seen));
                                }
                                self.walk.state = State::Entropy;
                                self.walk.pos = next;
                            } else if !self.goto_marker(next) {
                                return self.broken(2, JOINS_BROKEN.into());
                            }
                        }
                    }
                }
                State::Entropy => {
                    // Byte by byte, remembering each: a later walk entering this stretch of
                    // data anywhere would end where this one does.
                    let mut i = self.walk.pos;
                    loop {
                        let Some(&b) = buf.get(i) else {
                            self.walk.pos = i;
                            return self.more(buf, eof);
                        };
                        let at = self.consumed + i as u64;
                        if self.seen_entropy.contains(at) {
                            return self.broken(2, JOINS_BROKEN.into());
                        }
                        if b == 0xFF {
                            break;
                        }
                        self.seen_entropy.insert(at);
                        i += 1;
                    }
                    let Some(&next) = buf.get(i + 1) else {
                        self.walk.pos = i;
                        return self.more(buf, eof);
                    };
                    self.seen_entropy.insert(self.consumed + i as u64);
                    match next {
                        // Stuffed data byte, restart marker: still inside the scan.
                        0x00 | 0xD0..=0xD7 => self.walk.pos = i + 2,
                        // Fill byte: the marker code follows.
                        0xFF => self.walk.pos = i + 1,
                        // The markers that may follow a scan end it.
                        SOI | EOI | SOS | DHT | DAC | DQT | DNL | DRI | COM | 0xE0..=0xEF => {
                            self.walk.state = State::Markers;
                            if !self.goto_marker(i) {
                                return self.broken(2, JOINS_BROKEN.into());
                            }
                        }
                        // Anything else cannot be there: corrupt data, which the decoder
                        // will judge; keep looking for the end of the frame.
                        _ => self.walk.pos = i + 2,
                    }
                }
            }
        }
    }

    fn more(&mut self, buf: &[u8], eof: bool) -> Split {
        if eof {
            return self.broken(
                buf.len(),
                format!(
                    "the input ends inside this frame (after {} bytes, no EOI)",
                    buf.len()
                ),
            );
        }
        if buf.len() > MAX_FRAME_BYTES {
            // Resume just after the SOI: a real frame may start inside what was taken for
            // this one.
            return self.broken(
                2,
                format!("no end of frame (EOI) within {} MiB", MAX_FRAME_BYTES >> 20),
            );
        }
        Split::NeedMore
    }

    fn broken(&mut self, resume: usize, reason: String) -> Split {
        self.walk = Walk::default();
        Split::Broken {
            resume: resume.max(1),
            reason,
        }
    }
}

/// Huffman tables of ITU-T T.81 Annex K.3 (K.3.3.1 luminance/chrominance DC, K.3.3.2
/// luminance/chrominance AC): the "standard" tables MJPEG cameras assume when they leave
/// DHT out. `BITS` are the counts of codes of length 1..16, `VALUES` the symbols in order.
pub const LUMA_DC_BITS: [u8; 16] = [0, 1, 5, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0, 0, 0];
pub const LUMA_DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
pub const CHROMA_DC_BITS: [u8; 16] = [0, 3, 1, 1, 1, 1, 1, 1, 1, 1, 1, 0, 0, 0, 0, 0];
pub const CHROMA_DC_VALUES: [u8; 12] = [0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11];
pub const LUMA_AC_BITS: [u8; 16] = [0, 2, 1, 3, 3, 2, 4, 3, 5, 5, 4, 4, 0, 0, 1, 0x7d];
#[rustfmt::skip]
pub const LUMA_AC_VALUES: [u8; 162] = [
    0x01, 0x02, 0x03, 0x00, 0x04, 0x11, 0x05, 0x12, 0x21, 0x31, 0x41, 0x06, 0x13, 0x51, 0x61, 0x07,
    0x22, 0x71, 0x14, 0x32, 0x81, 0x91, 0xa1, 0x08, 0x23, 0x42, 0xb1, 0xc1, 0x15, 0x52, 0xd1, 0xf0,
    0x24, 0x33, 0x62, 0x72, 0x82, 0x09, 0x0a, 0x16, 0x17, 0x18, 0x19, 0x1a, 0x25, 0x26, 0x27, 0x28,
    0x29, 0x2a, 0x34, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48, 0x49,
    0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68, 0x69,
    0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x83, 0x84, 0x85, 0x86, 0x87, 0x88, 0x89,
    0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5, 0xa6, 0xa7,
    0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3, 0xc4, 0xc5,
    0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda, 0xe1, 0xe2,
    0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf1, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];
pub const CHROMA_AC_BITS: [u8; 16] = [0, 2, 1, 2, 4, 4, 3, 4, 7, 5, 4, 4, 0, 1, 2, 0x77];
#[rustfmt::skip]
pub const CHROMA_AC_VALUES: [u8; 162] = [
    0x00, 0x01, 0x02, 0x03, 0x11, 0x04, 0x05, 0x21, 0x31, 0x06, 0x12, 0x41, 0x51, 0x07, 0x61, 0x71,
    0x13, 0x22, 0x32, 0x81, 0x08, 0x14, 0x42, 0x91, 0xa1, 0xb1, 0xc1, 0x09, 0x23, 0x33, 0x52, 0xf0,
    0x15, 0x62, 0x72, 0xd1, 0x0a, 0x16, 0x24, 0x34, 0xe1, 0x25, 0xf1, 0x17, 0x18, 0x19, 0x1a, 0x26,
    0x27, 0x28, 0x29, 0x2a, 0x35, 0x36, 0x37, 0x38, 0x39, 0x3a, 0x43, 0x44, 0x45, 0x46, 0x47, 0x48,
    0x49, 0x4a, 0x53, 0x54, 0x55, 0x56, 0x57, 0x58, 0x59, 0x5a, 0x63, 0x64, 0x65, 0x66, 0x67, 0x68,
    0x69, 0x6a, 0x73, 0x74, 0x75, 0x76, 0x77, 0x78, 0x79, 0x7a, 0x82, 0x83, 0x84, 0x85, 0x86, 0x87,
    0x88, 0x89, 0x8a, 0x92, 0x93, 0x94, 0x95, 0x96, 0x97, 0x98, 0x99, 0x9a, 0xa2, 0xa3, 0xa4, 0xa5,
    0xa6, 0xa7, 0xa8, 0xa9, 0xaa, 0xb2, 0xb3, 0xb4, 0xb5, 0xb6, 0xb7, 0xb8, 0xb9, 0xba, 0xc2, 0xc3,
    0xc4, 0xc5, 0xc6, 0xc7, 0xc8, 0xc9, 0xca, 0xd2, 0xd3, 0xd4, 0xd5, 0xd6, 0xd7, 0xd8, 0xd9, 0xda,
    0xe2, 0xe3, 0xe4, 0xe5, 0xe6, 0xe7, 0xe8, 0xe9, 0xea, 0xf2, 0xf3, 0xf4, 0xf5, 0xf6, 0xf7, 0xf8,
    0xf9, 0xfa,
];

/// The four standard tables as (class << 4 | id, BITS, VALUES): DC 0 / AC 1, luma 0 /
/// chroma 1, the numbering MJPEG frames' scans refer to.
const STANDARD_TABLES: [(u8, &[u8; 16], &[u8]); 4] = [
    (0x00, &LUMA_DC_BITS, &LUMA_DC_VALUES),
    (0x10, &LUMA_AC_BITS, &LUMA_AC_VALUES),
    (0x01, &CHROMA_DC_BITS, &CHROMA_DC_VALUES),
    (0x11, &CHROMA_AC_BITS, &CHROMA_AC_VALUES),
];

/// Appends one DHT segment (marker included) defining the four standard tables.
pub fn push_standard_dht(out: &mut Vec<u8>) {
    let payload: usize = STANDARD_TABLES
        .iter()
        .map(|(_, bits, values)| 1 + bits.len() + values.len())
        .sum();
    // 418 bytes: fits the 16-bit length field with room to spare.
    let len = (payload + 2) as u16;
    out.extend_from_slice(&[0xFF, DHT]);
    out.extend_from_slice(&len.to_be_bytes());
    for (class_id, bits, values) in STANDARD_TABLES {
        out.push(class_id);
        out.extend_from_slice(bits);
        out.extend_from_slice(values);
    }
}

/// Decodes one complete JPEG frame, inserting the standard Huffman tables first when the
/// splitter found none. `scratch` is reused for the patched copy. A frame whose SOF header
/// declares a size beyond `cap` is refused before it is decoded.
pub fn decode_frame(
    frame: &[u8],
    dht_insert_at: Option<usize>,
    scratch: &mut Vec<u8>,
    cap: super::SizeCap,
) -> Result<RgbImage, FrameProblem> {
    let bytes = match dht_insert_at.and_then(|at| Some((frame.get(..at)?, frame.get(at..)?))) {
        Some((head, tail)) => {
            scratch.clear();
            scratch.extend_from_slice(head);
            push_standard_dht(scratch);
            scratch.extend_from_slice(tail);
            &scratch[..]
        }
        None => frame,
    };
    super::decode_still(bytes, Some(image::ImageFormat::Jpeg), cap)
}

/// Reads and decodes the frames of a concatenated-JPEG stream; see the module doc for the
/// behaviour after errors.
pub struct MjpegReader<R> {
    reader: R,
    name: String,
    /// Input read; `buf[start..]` is the unconsumed part, where the current frame (if
    /// any) starts. Consuming only moves `start` (dropping bytes from the front of a large
    /// buffer a few at a time would copy it each time); the consumed front is dropped once
    /// it is at least half the buffer.
    buf: Vec<u8>,
    start: usize,
    splitter: JpegSplitter,
    eof: bool,
    next_index: u64,
    done: bool,
    scratch: Vec<u8>,
    /// Copy each frame's stored bytes into [`Frame::stored`].
    pub(crate) keep_jpeg: bool,
}

impl<R: Read> MjpegReader<R> {
    /// `name` is what error messages call the input.
    pub fn new(reader: R, name: &str) -> Self {
        Self {
            reader,
            name: name.to_owned(),
            buf: Vec::with_capacity(READ_CHUNK),
            start: 0,
            splitter: JpegSplitter::new(),
            eof: false,
            next_index: 0,
            done: false,
            scratch: Vec::new(),
            keep_jpeg: false,
        }
    }

    fn fill(&mut self) -> std::io::Result<()> {
        let old = self.buf.len();
        self.buf.resize(old + READ_CHUNK, 0);
        loop {
            match self.reader.read(&mut self.buf[old..]) {
                Ok(n) => {
                    self.buf.truncate(old + n);
                    self.eof = n == 0;
                    return Ok(());
                }
                Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
                Err(e) => {
                    self.buf.truncate(old);
                    return Err(e);
                }
            }
        }
    }

    /// Drops `n` unconsumed bytes from the front.
    fn consume(&mut self, n: usize) {
        self.start = (self.start + n).min(self.buf.len());
        if self.start == self.buf.len() {
            self.buf.clear();
            self.start = 0;
        } else if self.start >= READ_CHUNK && self.start * 2 >= self.buf.len() {
            self.buf.drain(..self.start);
            self.start = 0;
        }
    }

    fn take_index(&mut self) -> u64 {
        let index = self.next_index;
        self.next_index += 1;
        index
    }
}

impl<R: Read> Iterator for MjpegReader<R> {
    type Item = Result<Frame, VideoError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        loop {
            match self.splitter.split(&self.buf[self.start..], self.eof) {
                Split::Skip(n) => {
                    tracing::debug!(input = %self.name, bytes = n, "skipping bytes between JPEG frames");
                    self.consume(n);
                }
                Split::NeedMore => {
                    if let Err(e) = self.fill() {
                        self.done = true;
                        let index = self.take_index();
                        return Some(Err(VideoError::frame(
                            &self.name,
                            index,
                            FrameProblem::Io(e.to_string()),
                        )));
                    }
                }
                Split::End => {
                    self.done = true;
                    return None;
                }
                Split::Frame(span) => {
                    let index = self.take_index();
                    let frame = &self.buf[self.start..];
                    let frame = &frame[..span.len.min(frame.len())];
                    let len = frame.len();
                    let decoded = decode_frame(
                        frame,
                        span.dht_insert_at,
                        &mut self.scratch,
                        super::SizeCap::FILE,
                    );
                    let stored = self.keep_jpeg.then(|| super::Stored::Jpeg(frame.to_vec()));
                    self.consume(len);
                    return Some(match decoded {
                        Ok(image) => Ok(Frame {
                            index,
                            image,
                            pts_ms: None,
                            stored,
                        }),
                        Err(problem) => Err(VideoError::frame(&self.name, index, problem)),
                    });
                }
                Split::Broken { resume, reason } => {
                    let index = self.take_index();
                    self.consume(resume);
                    return Some(Err(VideoError::frame(
                        &self.name,
                        index,
                        FrameProblem::BrokenJpeg(reason),
                    )));
                }
            }
        }
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use std::io::Cursor;

    pub(crate) fn test_image(w: usize, h: usize) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            [
                (x * 4 % 256) as u8,
                (y * 3 % 256) as u8,
                ((x + 2 * y) % 256) as u8,
            ]
        })
    }

    pub(crate) fn encode_jpeg(img: &RgbImage) -> Vec<u8> {
        let mut out = Vec::new();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode(
                img.data(),
                img.width() as u32,
                img.height() as u32,
                image::ExtendedColorType::Rgb8,
            )
            .unwrap();
        out
    }

    /// The marker segments before the first SOS, as (marker, whole segment range).
    fn segments(jpeg: &[u8]) -> Vec<(u8, std::ops::Range<usize>)> {
        let mut out = Vec::new();
        let mut p = 2;
        loop {
            let marker = jpeg[p + 1];
            let len = usize::from(u16::from_be_bytes([jpeg[p + 2], jpeg[p + 3]]));
            out.push((marker, p..p + 2 + len));
            if marker == SOS {
                return out;
            }
            p += 2 + len;
        }
    }

    fn strip_dht(jpeg: &[u8]) -> Vec<u8> {
        let mut out = jpeg.to_vec();
        for (_, range) in segments(jpeg).into_iter().rev().filter(|(m, _)| *m == DHT) {
            out.drain(range);
        }
        out
    }

    fn decode_all(bytes: Vec<u8>) -> Vec<Result<Frame, VideoError>> {
        MjpegReader::new(Cursor::new(bytes), "t.mjpeg").collect()
    }

    fn reference_decode(jpeg: &[u8]) -> RgbImage {
        decode_frame(jpeg, None, &mut Vec::new(), crate::video::SizeCap::FILE).unwrap()
    }

    #[test]
    fn standard_tables_are_the_ones_the_encoder_writes() {
        let jpeg = encode_jpeg(&test_image(32, 32));
        let mut written = Vec::new();
        for (_, range) in segments(&jpeg).into_iter().filter(|(m, _)| *m == DHT) {
            // Payload after the marker and length: a sequence of tables.
            let mut t = &jpeg[range.start + 4..range.end];
            while !t.is_empty() {
                let n: usize = t[1..17].iter().map(|&b| usize::from(b)).sum();
                written.push((t[0], t[1..17].to_vec(), t[17..17 + n].to_vec()));
                t = &t[17 + n..];
            }
        }
        written.sort();
        let mut ours: Vec<_> = STANDARD_TABLES
            .iter()
            .map(|(c, b, v)| (*c, b.to_vec(), v.to_vec()))
            .collect();
        ours.sort();
        assert_eq!(written, ours);
        let mut seg = Vec::new();
        push_standard_dht(&mut seg);
        assert_eq!(seg.len(), 420);
    }

    #[test]
    fn frames_without_dht_decode_with_the_standard_tables() {
        let jpeg = encode_jpeg(&test_image(64, 48));
        let stripped = strip_dht(&jpeg);
        assert!(stripped.len() < jpeg.len());
        assert!(!segments(&stripped).iter().any(|(m, _)| *m == DHT));
        // Without the fix the decoder refuses the frame.
        assert!(decode_frame(
            &stripped,
            None,
            &mut Vec::new(),
            crate::video::SizeCap::FILE
        )
        .is_err());
        let frames = decode_all([stripped.clone(), stripped].concat());
        assert_eq!(frames.len(), 2);
        for f in frames {
            assert_eq!(f.unwrap().image, reference_decode(&jpeg));
        }
    }

    #[test]
    fn garbage_between_frames_is_skipped() {
        let (a, b) = (
            encode_jpeg(&test_image(40, 32)),
            encode_jpeg(&test_image(32, 40)),
        );
        let stream = [
            b"junk\xFF\xD8 not a frame \xFF\xFF\xD9".to_vec(),
            a.clone(),
            b"\x00\x00\xFF\xD9\xFF\xD8\x00garbage".to_vec(),
            b.clone(),
            b"\xFF\xD8".to_vec(),
        ]
        .concat();
        let frames: Vec<_> = decode_all(stream);
        assert_eq!(frames.len(), 2, "{frames:?}");
        let f0 = frames[0].as_ref().unwrap();
        let f1 = frames[1].as_ref().unwrap();
        assert_eq!((f0.index, f1.index), (0, 1));
        assert_eq!(f0.image, reference_decode(&a));
        assert_eq!(f1.image, reference_decode(&b));
    }

    #[test]
    fn eoi_bytes_inside_an_app_segment_do_not_end_the_frame() {
        let jpeg = encode_jpeg(&test_image(32, 32));
        let app: &[u8] = &[0xFF, 0xE5, 0x00, 0x08, 0xFF, 0xD9, 0xFF, 0xD8, 0xFF, 0xD9];
        let patched = [&jpeg[..2], app, &jpeg[2..]].concat();
        let frames = decode_all([patched.clone(), patched].concat());
        assert_eq!(frames.len(), 2);
        for f in frames {
            assert_eq!(f.unwrap().image, reference_decode(&jpeg));
        }
    }

    #[test]
    fn a_corrupt_frame_is_an_error_and_the_next_one_decodes() {
        let good = encode_jpeg(&test_image(32, 32));
        // Break the frame header: an SOF0 declaring zero components.
        let mut bad = good.clone();
        let (_, sof) = segments(&good)
            .into_iter()
            .find(|(m, _)| *m == 0xC0)
            .unwrap();
        bad[sof.start + 9] = 0;
        let frames = decode_all([good.clone(), bad, good.clone()].concat());
        assert_eq!(frames.len(), 3);
        assert!(frames[0].is_ok());
        let err = frames[1].as_ref().unwrap_err();
        assert_eq!(err.frame_index(), Some(1));
        assert!(
            err.to_string()
                .starts_with("t.mjpeg: frame 1: cannot decode: "),
            "{err}"
        );
        let last = frames[2].as_ref().unwrap();
        assert_eq!((last.index, &last.image), (2, &reference_decode(&good)));
    }

    #[test]
    fn a_frame_cut_short_is_an_error_and_the_next_one_decodes() {
        // Small image: the cut falls in the header segments; large: in the scan data.
        for (w, h) in [(48, 32), (160, 120)] {
            let good = encode_jpeg(&test_image(w, h));
            let cut = &good[..good.len() / 2];
            let frames = decode_all([cut, &good, cut].concat());
            assert_eq!(frames.len(), 3, "{frames:?}");
            let msg = frames[0].as_ref().unwrap_err().to_string();
            assert!(
                msg.starts_with("t.mjpeg: frame 0: broken JPEG stream: "),
                "{msg}"
            );
            assert_eq!(frames[1].as_ref().unwrap().image, reference_decode(&good));
            let msg = frames[2].as_ref().unwrap_err().to_string();
            assert!(
                msg.contains("frame 2: broken JPEG stream: the input ends inside this frame"),
                "{msg}"
            );
        }
        // A cut inside the scan is seen at the next frame's SOI.
        let good = encode_jpeg(&test_image(160, 120));
        let frames = decode_all([&good[..good.len() - 100], &good].concat());
        let msg = frames[0].as_ref().unwrap_err().to_string();
        assert!(
            msg.contains("a new frame starts (SOI) before this one ended (EOI)"),
            "{msg}"
        );
        assert!(frames[1].is_ok());
    }

    /// A reader that hands out a few bytes at a time, as a pipe may.
    struct Trickle(Cursor<Vec<u8>>, usize);
    impl Read for Trickle {
        fn read(&mut self, buf: &mut [u8]) -> std::io::Result<usize> {
            self.1 = self.1 % 7 + 1;
            let n = buf.len().min(self.1);
            self.0.read(&mut buf[..n])
        }
    }

    #[test]
    fn frames_split_across_reads_are_found() {
        let a = encode_jpeg(&test_image(32, 32));
        let b = strip_dht(&encode_jpeg(&test_image(64, 32)));
        let stream = [a.clone(), b"xx\xFF".to_vec(), b.clone()].concat();
        let frames: Vec<_> = MjpegReader::new(Trickle(Cursor::new(stream), 0), "pipe").collect();
        assert_eq!(frames.len(), 2);
        assert_eq!(frames[0].as_ref().unwrap().image, reference_decode(&a));
        assert_eq!(frames[1].as_ref().unwrap().image.width(), 64);
    }

    #[test]
    fn grey_jpeg_comes_out_with_equal_channels() {
        let mut out = Vec::new();
        let grey: Vec<u8> = (0..32 * 32).map(|i| (i % 251) as u8).collect();
        image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90)
            .encode(&grey, 32, 32, image::ExtendedColorType::L8)
            .unwrap();
        let frames = decode_all(out);
        let img = &frames[0].as_ref().unwrap().image;
        assert!(img
            .data()
            .chunks_exact(3)
            .all(|p| p[0] == p[1] && p[1] == p[2]));
    }

    /// Runs the reader over `bytes`: (time taken, items, whether the last item is a frame).
    fn time_reader(bytes: Vec<u8>) -> (std::time::Duration, usize, bool) {
        let t0 = std::time::Instant::now();
        let (items, last_ok) = MjpegReader::new(Cursor::new(bytes), "t.mjpeg")
            .fold((0usize, false), |(n, _), item| (n + 1, item.is_ok()));
        (t0.elapsed(), items, last_ok)
    }

    #[test]
    fn false_start_markers_cost_time_linear_in_their_length() {
        let good = encode_jpeg(&test_image(32, 32));
        // `FF D8` repeated: each one a frame start broken at once by the next.
        let repeated_soi = |len: usize| -> Vec<u8> {
            let mut v: Vec<u8> = [0xFF, SOI].repeat(len / 2);
            v.extend_from_slice(&good);
            v
        };
        // `FF D8 FF E0 00 04` repeated: each SOI is followed by an APP0 segment whose
        // payload holds the next SOI, so the walk from every start runs to the end of the
        // span before it breaks (the bad bytes there); resumed after each SOI without
        // memory, that is quadratic in the span.
        let nested = |len: usize| -> Vec<u8> {
            let mut v: Vec<u8> = [0xFF, SOI, 0xFF, 0xE0, 0x00, 0x04].repeat(len / 6);
            v.extend_from_slice(&[0, 0, 0]);
            v.extend_from_slice(&good);
            v
        };
        for (name, make) in [
            ("repeated FF D8", &repeated_soi as &dyn Fn(usize) -> Vec<u8>),
            ("nested false starts", &nested),
        ] {
            let (t2, n2, ok2) = time_reader(make(2 << 20));
            let (t8, n8, ok8) = time_reader(make(8 << 20));
            eprintln!("{name}: 2 MiB {t2:?} ({n2} items), 8 MiB {t8:?} ({n8} items)");
            // The real frame after the garbage is still found.
            assert!(
                ok2 && ok8,
                "{name}: the frame after the false starts is lost"
            );
            // Linear: 8 MiB takes about 4x the time of 2 MiB; quadratic would be 16x (and
            // far more than 5 s). 8x plus a constant leaves room for a loaded machine.
            let bound = t2 * 8 + std::time::Duration::from_millis(250);
            assert!(t8 < bound, "{name}: 8 MiB took {t8:?}, 2 MiB {t2:?}");
            assert!(t8 < std::time::Duration::from_secs(5), "{name}: {t8:?}");
        }
    }

    #[test]
    fn empty_and_garbage_only_inputs_have_no_frames() {
        assert!(decode_all(Vec::new()).is_empty());
        assert!(decode_all(b"\xFF\xD8\x00 nothing here \xFF".to_vec()).is_empty());
    }
}
