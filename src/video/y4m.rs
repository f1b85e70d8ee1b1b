//! YUV4MPEG2 (Y4M): the stream header, the frame reader, the YCbCr to RGB conversion and the
//! writer of 4:4:4 / mono videos.
//!
//! [`super::open`] uses [`Y4mReader`] for `*.y4m` files and for `-` (stdin, so
//! `ffmpeg -i in.mp4 -f yuv4mpegpipe - | odbot presence -` works); `odbot synth --out x.y4m`
//! uses [`Y4mWriter`]. The parsing is sans-IO friendly: [`Y4mHeader::parse`] takes the
//! header line and [`YuvToRgb::decode`] one frame's planes as byte slices; the reader only
//! adds the `Read` loop around them.
//!
//! Decisions (also in the user docs):
//! - Chroma layouts `420jpeg` (the default when `C` is absent, as the format says), `420`,
//!   `420mpeg2`, `420paldv`, `422`, `444` and `mono`, 8 bits per sample; anything else is a
//!   clear header error. The interlacing tag `I` and aspect tag `A` are ignored.
//! - Range: BT.601 limited range (Y 16..235, Cb/Cr 16..240) unless an `X` tag says
//!   `XCOLORRANGE=FULL`; coefficients are BT.601's (Kr = 0.299, Kb = 0.114).
//! - Chroma upsampling is nearest (each chroma sample is replicated over the 2x2 or 2x1
//!   block it covers). The three 4:2:0 variants differ only in where the chroma sample sits
//!   within that block (centred, left co-sited, PAL-DV's alternating lines); replicating
//!   treats them alike, which moves colour edges by at most half a chroma sample, far below
//!   what the region descriptors resolve, and keeps the decoder simple and fast.
//! - Odd sizes: chroma planes are `ceil(w / 2)` by `ceil(h / 2)`, as ffmpeg writes them.
//!
//! Speed: the conversion is integer fixed point through 256-entry tables built once per
//! stream, the plane buffer is reused between frames, and the only allocation per
//! frame is the output image (see `benches/video.rs`).

use super::{Frame, FrameProblem, FrameRate, VideoError, VideoWriteError};
use crate::vision::image::MIN_SIDE_PX;
use crate::vision::RgbImage;
use std::io::{Read, Write};

/// The stream signature that starts every Y4M file.
pub const MAGIC: &[u8] = b"YUV4MPEG2";

/// Longest stream header accepted; real ones are well under 100 bytes, and the cap keeps
/// garbage without a newline from being read forever.
const MAX_HEADER_LEN: usize = 4096;
/// Longest `FRAME` line accepted (frame parameters are rare and short).
const MAX_FRAME_HEADER_LEN: usize = 1024;
/// Largest accepted frame side ([`super::SizeCap::FILE`]), checked on the stream header
/// before any frame buffer is allocated.
const MAX_SIDE: usize = super::MAX_FILE_SIDE_PX as usize;

/// Chroma layout of a Y4M stream (the `C` tag).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Chroma {
    /// 4:2:0, chroma centred between luma samples (JPEG/MPEG-1 siting); the Y4M default.
    C420Jpeg,
    /// 4:2:0 as written by `C420` (MPEG-2 siting in practice).
    C420,
    /// 4:2:0, chroma co-sited with the left luma sample (MPEG-2).
    C420Mpeg2,
    /// 4:2:0, PAL-DV siting.
    C420Paldv,
    /// 4:2:2, horizontal subsampling only.
    C422,
    C444,
    /// Luma only.
    Mono,
}

impl Chroma {
    fn from_tag(tag: &str) -> Option<Self> {
        Some(match tag {
            "420jpeg" => Chroma::C420Jpeg,
            "420" => Chroma::C420,
            "420mpeg2" => Chroma::C420Mpeg2,
            "420paldv" => Chroma::C420Paldv,
            "422" => Chroma::C422,
            "444" => Chroma::C444,
            "mono" => Chroma::Mono,
            _ => return None,
        })
    }

    /// The tag as written after `C`.
    pub fn tag(self) -> &'static str {
        match self {
            Chroma::C420Jpeg => "420jpeg",
            Chroma::C420 => "420",
            Chroma::C420Mpeg2 => "420mpeg2",
            Chroma::C420Paldv => "420paldv",
            Chroma::C422 => "422",
            Chroma::C444 => "444",
            Chroma::Mono => "mono",
        }
    }

    /// log2 of the horizontal and vertical chroma subsampling; `None` without chroma.
    fn shifts(self) -> Option<(u32, u32)> {
        match self {
            Chroma::C420Jpeg | Chroma::C420 | Chroma::C420Mpeg2 | Chroma::C420Paldv => Some((1, 1)),
            Chroma::C422 => Some((1, 0)),
            Chroma::C444 => Some((0, 0)),
            Chroma::Mono => None,
        }
    }
}

/// Luma/chroma code range of the stream.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColorRange {
    /// BT.601 studio range: Y 16..235, Cb/Cr 16..240 (the default).
    Limited,
    /// Y, Cb, Cr use 0..255 (`XCOLORRANGE=FULL`).
    Full,
}

/// The parsed stream header.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Y4mHeader {
    pub width: usize,
    pub height: usize,
    pub chroma: Chroma,
    pub range: ColorRange,
    /// `None` when the `F` tag is absent or `0:0`.
    pub frame_rate: Option<FrameRate>,
}

impl Y4mHeader {
    /// Parses a stream header line (with or without its final `\n`). The error says what
    /// is wrong in words for the user.
    pub fn parse(line: &[u8]) -> Result<Self, String> {
        let line = line.strip_suffix(b"\n").unwrap_or(line);
        let rest = match line.strip_prefix(MAGIC) {
            Some(rest) if rest.is_empty() || rest[0] == b' ' => rest,
            _ => return Err(not_y4m(line)),
        };
        let text =
            std::str::from_utf8(rest).map_err(|_| "the header is not ASCII text".to_owned())?;
        let (mut width, mut height) = (None, None);
        let mut chroma = Chroma::C420Jpeg;
        let mut range = ColorRange::Limited;
        let mut frame_rate = None;
        // Tags are separated by single spaces; tolerating runs of spaces costs nothing.
        for tag in text.split(' ').filter(|t| !t.is_empty()) {
            let mut chars = tag.chars();
            let key = chars.next();
            let value = chars.as_str();
            match key {
                Some('W') => width = Some(parse_side(value, "width", tag)?),
                Some('H') => height = Some(parse_side(value, "height", tag)?),
                Some('C') => {
                    chroma = Chroma::from_tag(value).ok_or_else(|| {
                        format!(
                            "unsupported chroma layout `{tag}` (supported: 420jpeg, 420, \
                             420mpeg2, 420paldv, 422, 444, mono, at 8 bits)"
                        )
                    })?
                }
                Some('F') => {
                    let (num, den) = value
                        .split_once(':')
                        .and_then(|(n, d)| Some((n.parse().ok()?, d.parse().ok()?)))
                        .ok_or_else(|| {
                            format!("bad frame rate tag `{tag}` (expected F<num>:<den>)")
                        })?;
                    frame_rate = FrameRate::new(num, den);
                }
                Some('X') => match value {
                    "COLORRANGE=FULL" => range = ColorRange::Full,
                    "COLORRANGE=LIMITED" => range = ColorRange::Limited,
                    // Other extensions (ffmpeg's XYSCSS=...) are informative only.
                    _ => {}
                },
                // I (interlacing), A (aspect) and unknown tags do not change the pixels we
                // produce; the format says readers ignore what they do not understand.
                _ => {}
            }
        }
        let width = width.ok_or("missing width (W tag)")?;
        let height = height.ok_or("missing height (H tag)")?;
        if width < MIN_SIDE_PX || height < MIN_SIDE_PX {
            return Err(format!(
                "frame size {width}x{height} is under the smallest accepted \
                 {MIN_SIDE_PX}x{MIN_SIDE_PX}"
            ));
        }
        Ok(Self {
            width,
            height,
            chroma,
            range,
            frame_rate,
        })
    }

    /// Width and height of each chroma plane (0x0 for mono).
    pub fn chroma_size(&self) -> (usize, usize) {
        match self.chroma.shifts() {
            None => (0, 0),
            Some((sx, sy)) => (
                (self.width + (1 << sx) - 1) >> sx,
                (self.height + (1 << sy) - 1) >> sy,
            ),
        }
    }

    /// Bytes of picture data in one frame (after the `FRAME` line).
    pub fn frame_len(&self) -> usize {
        let (cw, ch) = self.chroma_size();
        self.width * self.height + 2 * cw * ch
    }

    /// The header line as written, with its `\n`.
    pub fn to_line(&self) -> String {
        let rate = self.frame_rate.map_or((0, 0), |r| (r.num, r.den));
        let range = match self.range {
            ColorRange::Limited => "LIMITED",
            ColorRange::Full => "FULL",
        };
        format!(
            "YUV4MPEG2 W{} H{} F{}:{} Ip A1:1 C{} XCOLORRANGE={range}\n",
            self.width,
            self.height,
            rate.0,
            rate.1,
            self.chroma.tag()
        )
    }
}

fn not_y4m(start: &[u8]) -> String {
    let shown: String = start
        .iter()
        .take(16)
        .flat_map(|b| b.escape_ascii())
        .map(char::from)
        .collect();
    format!("not a YUV4MPEG2 stream (it starts with \"{shown}\")")
}

fn parse_side(value: &str, what: &str, tag: &str) -> Result<usize, String> {
    match value.parse::<usize>() {
        Ok(v) if (1..=MAX_SIDE).contains(&v) => Ok(v),
        Ok(_) => Err(format!("{what} `{tag}` is outside 1..{MAX_SIDE}")),
        Err(_) => Err(format!("bad {what} tag `{tag}`")),
    }
}

/// Fixed-point fraction bits of the conversion tables.
const FRAC_BITS: u32 = 16;

/// YCbCr to RGB (BT.601) as lookup tables of fixed-point contributions, built once per
/// stream, so a pixel costs a few table reads, adds and clamps. (Measured faster here than
/// the same sums computed with multiplies: the stride-3 RGB stores keep the compiler from
/// vectorising either form.)
#[derive(Clone)]
pub struct YuvToRgb {
    /// Luma term, with the range offset and the rounding half-unit folded in.
    y: [i32; 256],
    cr_r: [i32; 256],
    cr_g: [i32; 256],
    cb_g: [i32; 256],
    cb_b: [i32; 256],
}

/// BT.601 luma weights.
const KR: f64 = 0.299;
const KB: f64 = 0.114;
const KG: f64 = 1.0 - KR - KB;

impl YuvToRgb {
    pub fn new(range: ColorRange) -> Self {
        let (y_offset, y_scale, c_scale) = match range {
            ColorRange::Limited => (16.0, 255.0 / 219.0, 255.0 / 224.0),
            ColorRange::Full => (0.0, 1.0, 1.0),
        };
        let one = f64::from(1u32 << FRAC_BITS);
        let fixed = |v: f64| (v * one).round() as i32;
        let mut t = Self {
            y: [0; 256],
            cr_r: [0; 256],
            cr_g: [0; 256],
            cb_g: [0; 256],
            cb_b: [0; 256],
        };
        for i in 0..256 {
            let v = i as f64;
            t.y[i] = fixed((v - y_offset) * y_scale) + (1 << (FRAC_BITS - 1));
            let c = (v - 128.0) * c_scale;
            t.cr_r[i] = fixed(2.0 * (1.0 - KR) * c);
            t.cr_g[i] = fixed(-2.0 * KR * (1.0 - KR) / KG * c);
            t.cb_g[i] = fixed(-2.0 * KB * (1.0 - KB) / KG * c);
            t.cb_b[i] = fixed(2.0 * (1.0 - KB) * c);
        }
        t
    }

    /// One pixel, for tests and callers outside the frame loop.
    pub fn pixel(&self, y: u8, cb: u8, cr: u8) -> [u8; 3] {
        let mut out = [0; 3];
        self.put(y, self.chroma_terms(cb, cr), &mut out);
        out
    }

    #[inline(always)]
    fn chroma_terms(&self, cb: u8, cr: u8) -> [i32; 3] {
        [
            self.cr_r[cr as usize],
            self.cb_g[cb as usize] + self.cr_g[cr as usize],
            self.cb_b[cb as usize],
        ]
    }

    #[inline(always)]
    fn put(&self, y: u8, [r, g, b]: [i32; 3], out: &mut [u8]) {
        let yy = self.y[y as usize];
        if let [o0, o1, o2] = out {
            *o0 = clamp8(yy + r);
            *o1 = clamp8(yy + g);
            *o2 = clamp8(yy + b);
        }
    }

    /// Converts one frame's planes (Y, then Cb, then Cr, as the header lays them out) to a
    /// packed RGB image. A buffer of the wrong length is reported as truncated.
    pub fn decode(&self, header: &Y4mHeader, planes: &[u8]) -> Result<RgbImage, FrameProblem> {
        let expected = header.frame_len();
        if planes.len() != expected {
            return Err(FrameProblem::Truncated {
                got: planes.len(),
                expected,
            });
        }
        let mut rgb = vec![0u8; header.width * header.height * 3];
        self.convert(header, planes, &mut rgb);
        RgbImage::new(header.width, header.height, rgb)
            .map_err(|e| FrameProblem::Decode(e.to_string()))
    }

    /// The frame loop; `planes` and `out` have the lengths the header implies (checked by
    /// the caller), and iterators over exact chunks keep bounds checks out of the loop.
    fn convert(&self, header: &Y4mHeader, planes: &[u8], out: &mut [u8]) {
        let (w, h) = (header.width, header.height);
        let (luma, chroma) = planes.split_at(w * h);
        let rows = out.chunks_exact_mut(w * 3).zip(luma.chunks_exact(w));
        let Some((sx, sy)) = header.chroma.shifts() else {
            for (orow, yrow) in rows {
                for (o, &y) in orow.chunks_exact_mut(3).zip(yrow) {
                    let v = clamp8(self.y[y as usize]);
                    o.copy_from_slice(&[v, v, v]);
                }
            }
            return;
        };
        let (cw, ch) = header.chroma_size();
        let (cb_plane, cr_plane) = chroma.split_at(cw * ch);
        for (row, (orow, yrow)) in rows.enumerate() {
            let c0 = (row >> sy) * cw;
            let (Some(cb_row), Some(cr_row)) =
                (cb_plane.get(c0..c0 + cw), cr_plane.get(c0..c0 + cw))
            else {
                return;
            };
            if sx == 0 {
                for (((o, &y), &cb), &cr) in
                    orow.chunks_exact_mut(3).zip(yrow).zip(cb_row).zip(cr_row)
                {
                    self.put(y, self.chroma_terms(cb, cr), o);
                }
                continue;
            }
            // Horizontal 2:1: one chroma sample (and one set of chroma terms) per pixel pair.
            let mut pairs = orow.chunks_exact_mut(6);
            let mut ypairs = yrow.chunks_exact(2);
            for (((o, yy), &cb), &cr) in (&mut pairs).zip(&mut ypairs).zip(cb_row).zip(cr_row) {
                let terms = self.chroma_terms(cb, cr);
                let (left, right) = o.split_at_mut(3);
                self.put(yy[0], terms, left);
                self.put(yy[1], terms, right);
            }
            // An odd width leaves one pixel, covered by the last chroma sample.
            if let ([y], Some(&cb), Some(&cr)) = (ypairs.remainder(), cb_row.last(), cr_row.last())
            {
                self.put(*y, self.chroma_terms(cb, cr), pairs.into_remainder());
            }
        }
    }
}

#[inline(always)]
fn clamp8(v: i32) -> u8 {
    (v >> FRAC_BITS).clamp(0, 255) as u8
}

/// The samples of one 4:2:2 frame (planes Y, Cb, Cr) packed as YUYV (Y0 Cb Y1 Cr per pixel
/// pair, `2 * width` bytes a row). The width of a 4:2:2 frame a camera delivers is even; an
/// odd one's last pixel takes the last chroma sample of its row, as the decoder does.
pub fn planes_to_yuyv(header: &Y4mHeader, planes: &[u8]) -> Vec<u8> {
    let (w, h) = (header.width, header.height);
    let (cw, _) = header.chroma_size();
    let (luma, chroma) = planes.split_at((w * h).min(planes.len()));
    let (cb, cr) = chroma.split_at((cw * h).min(chroma.len()));
    let mut out = Vec::with_capacity(w.div_ceil(2) * 4 * h);
    for y in 0..h {
        for x in (0..w).step_by(2) {
            let c = y * cw + x / 2;
            let at = |p: &[u8], i: usize| p.get(i).copied().unwrap_or(0);
            out.extend_from_slice(&[
                at(luma, y * w + x),
                at(cb, c),
                at(luma, y * w + (x + 1).min(w - 1)),
                at(cr, c),
            ]);
        }
    }
    out
}

/// YUYV rows (`stride` bytes apart, 0 = packed) of a `width` x `height` frame as the planes
/// of a Y4M 4:2:2 frame: the inverse of [`planes_to_yuyv`] for even widths. `None` when the
/// width is odd or the bytes are short of the last row.
pub fn yuyv_to_planes(bytes: &[u8], width: usize, height: usize, stride: usize) -> Option<Vec<u8>> {
    let row = width * 2;
    let stride = if stride == 0 { row } else { stride };
    if width % 2 == 1 || stride < row || height == 0 {
        return None;
    }
    if bytes.len() < stride * (height - 1) + row {
        return None;
    }
    let mut luma = Vec::with_capacity(width * height);
    let mut cb = Vec::with_capacity(width * height / 2);
    let mut cr = Vec::with_capacity(width * height / 2);
    for y in 0..height {
        let r = &bytes[y * stride..y * stride + row];
        for q in r.chunks_exact(4) {
            luma.extend_from_slice(&[q[0], q[2]]);
            cb.push(q[1]);
            cr.push(q[3]);
        }
    }
    luma.extend_from_slice(&cb);
    luma.extend_from_slice(&cr);
    Some(luma)
}

/// RGB to BT.601 limited-range YCbCr, rounded to nearest: the inverse of the limited-range
/// decoder, used by the writer.
pub fn rgb_to_ycbcr_limited(rgb: [u8; 3]) -> [u8; 3] {
    let [r, g, b] = rgb.map(f64::from);
    let luma = KR * r + KG * g + KB * b;
    let y = 16.0 + luma * 219.0 / 255.0;
    let cb = 128.0 + (b - luma) / (2.0 * (1.0 - KB)) * 224.0 / 255.0;
    let cr = 128.0 + (r - luma) / (2.0 * (1.0 - KR)) * 224.0 / 255.0;
    [y, cb, cr].map(|v| v.round().clamp(0.0, 255.0) as u8)
}

/// Reads `FRAME`s from a Y4M stream. Errors end the stream (Y4M has no marker to resume
/// at): the error is the last item. Give it a buffered reader; the header lines are read a
/// byte at a time.
pub struct Y4mReader<R> {
    reader: R,
    name: String,
    header: Y4mHeader,
    convert: YuvToRgb,
    /// Picture bytes of the current frame, reused between frames.
    planes: Vec<u8>,
    next_index: u64,
    done: bool,
    /// Keep 4:2:2 frames' samples, as YUYV, in [`Frame::stored`].
    pub(crate) keep_yuyv: bool,
}

impl<R: Read> Y4mReader<R> {
    /// Reads and checks the stream header; `name` is what error messages call the input.
    pub fn new(mut reader: R, name: &str) -> Result<Self, VideoError> {
        let header_err = |reason: String| VideoError::Header {
            path: name.to_owned(),
            reason,
        };
        let line = match read_line(&mut reader, MAX_HEADER_LEN, Some(MAGIC)) {
            Ok(Line::Complete(line)) => line,
            Ok(Line::Eof(partial)) if partial.is_empty() => {
                return Err(header_err("empty input (no YUV4MPEG2 header)".into()))
            }
            Ok(Line::Eof(partial)) | Ok(Line::TooLong(partial)) if !partial.starts_with(MAGIC) => {
                return Err(header_err(not_y4m(&partial)))
            }
            Ok(Line::Eof(_)) => return Err(header_err("input ends inside the header".into())),
            Ok(Line::TooLong(_)) => {
                return Err(header_err(format!(
                    "no end of line within the first {MAX_HEADER_LEN} bytes"
                )))
            }
            Err(e) => {
                return Err(VideoError::Open {
                    path: name.to_owned(),
                    source: e,
                })
            }
        };
        let header = Y4mHeader::parse(&line).map_err(header_err)?;
        Ok(Self {
            reader,
            name: name.to_owned(),
            convert: YuvToRgb::new(header.range),
            header,
            planes: Vec::new(),
            next_index: 0,
            done: false,
            keep_yuyv: false,
        })
    }

    pub fn header(&self) -> &Y4mHeader {
        &self.header
    }

    /// Reads one frame's picture bytes into `self.planes`. `Ok(false)` is a clean end of
    /// stream (end of input exactly between frames).
    fn read_planes(&mut self) -> Result<bool, FrameProblem> {
        let line = match read_line(&mut self.reader, MAX_FRAME_HEADER_LEN, None) {
            Ok(Line::Complete(line)) => line,
            Ok(Line::Eof(partial)) if partial.is_empty() => return Ok(false),
            Ok(Line::Eof(_)) => {
                return Err(FrameProblem::BadFrameHeader(
                    "input ends inside the FRAME line".into(),
                ))
            }
            Ok(Line::TooLong(_)) => {
                return Err(FrameProblem::BadFrameHeader(format!(
                    "no FRAME line end within {MAX_FRAME_HEADER_LEN} bytes"
                )))
            }
            Err(e) => return Err(FrameProblem::Io(e.to_string())),
        };
        // `FRAME`, optionally followed by parameters we do not need.
        if !(line == b"FRAME" || line.starts_with(b"FRAME ")) {
            return Err(FrameProblem::BadFrameHeader(format!(
                "expected FRAME, found \"{}\"",
                line.iter()
                    .take(16)
                    .flat_map(|b| b.escape_ascii())
                    .map(char::from)
                    .collect::<String>()
            )));
        }
        let expected = self.header.frame_len();
        self.planes.clear();
        // `take` + `read_to_end` grows the buffer only as bytes arrive, so a forged header
        // announcing a huge frame over a short input allocates no more than the input.
        let got = (&mut self.reader)
            .take(expected as u64)
            .read_to_end(&mut self.planes)
            .map_err(|e| FrameProblem::Io(e.to_string()))?;
        if got < expected {
            return Err(FrameProblem::Truncated { got, expected });
        }
        Ok(true)
    }
}

impl<R: Read> Iterator for Y4mReader<R> {
    type Item = Result<Frame, VideoError>;

    fn next(&mut self) -> Option<Self::Item> {
        if self.done {
            return None;
        }
        let index = self.next_index;
        self.next_index += 1;
        let result = self.read_planes().and_then(|more| {
            if !more {
                return Ok(None);
            }
            self.convert.decode(&self.header, &self.planes).map(Some)
        });
        match result {
            Ok(Some(image)) => Some(Ok(Frame {
                index,
                image,
                pts_ms: self.header.frame_rate.map(|r| r.pts_ms(index)),
                stored: (self.keep_yuyv && self.header.chroma == Chroma::C422).then(|| {
                    super::Stored::Yuyv {
                        bytes: planes_to_yuyv(&self.header, &self.planes),
                        range: self.header.range,
                    }
                }),
            })),
            Ok(None) => {
                self.done = true;
                None
            }
            Err(problem) => {
                self.done = true;
                Some(Err(VideoError::frame(&self.name, index, problem)))
            }
        }
    }
}

enum Line {
    /// A line ended by `\n` (not included).
    Complete(Vec<u8>),
    /// End of input before `\n`; what was read.
    Eof(Vec<u8>),
    /// No `\n` within the limit (or the start did not match `must_start`).
    TooLong(Vec<u8>),
}

/// Reads up to `\n`, at most `limit` bytes. With `must_start`, gives up as soon as the
/// bytes read cannot start with it, so garbage input fails fast.
fn read_line(
    reader: &mut impl Read,
    limit: usize,
    must_start: Option<&[u8]>,
) -> std::io::Result<Line> {
    let mut line = Vec::new();
    let mut byte = [0u8; 1];
    while line.len() < limit {
        match reader.read(&mut byte) {
            Ok(0) => return Ok(Line::Eof(line)),
            Ok(_) => {}
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(e) => return Err(e),
        }
        if byte[0] == b'\n' {
            return Ok(Line::Complete(line));
        }
        line.push(byte[0]);
        if let Some(start) = must_start {
            let n = line.len().min(start.len());
            if line[..n] != start[..n] {
                return Ok(Line::TooLong(line));
            }
        }
    }
    Ok(Line::TooLong(line))
}

/// Chroma layouts the writer produces.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WriteChroma {
    /// Full-resolution chroma: the least lossy choice for synthetic colour videos.
    C444,
    /// Luma only, for grey videos (a grey RGB pixel becomes exactly its grey level's Y).
    Mono,
}

/// Writes a Y4M stream, BT.601 limited range (`XCOLORRANGE=LIMITED` in the header), rounding
/// to nearest. RGB to YCbCr to RGB round-trips within a couple of levels, not bit-exactly:
/// lossless synthetic videos are PNG frame directories.
pub struct Y4mWriter<W: Write> {
    out: W,
    name: String,
    header: Y4mHeader,
    /// One frame's planes, reused.
    planes: Vec<u8>,
    frames: u64,
}

impl Y4mWriter<std::io::BufWriter<std::fs::File>> {
    /// Creates (or truncates) the file at `path` and writes the stream header.
    pub fn create(
        path: &std::path::Path,
        width: usize,
        height: usize,
        chroma: WriteChroma,
        frame_rate: FrameRate,
    ) -> Result<Self, VideoWriteError> {
        let name = path.display().to_string();
        let file = std::fs::File::create(path).map_err(|source| VideoWriteError::Io {
            path: name.clone(),
            source,
        })?;
        Self::new(
            std::io::BufWriter::new(file),
            &name,
            width,
            height,
            chroma,
            frame_rate,
        )
    }
}

impl<W: Write> Y4mWriter<W> {
    /// Writes the stream header to `out`; `name` is what error messages call the output.
    pub fn new(
        out: W,
        name: &str,
        width: usize,
        height: usize,
        chroma: WriteChroma,
        frame_rate: FrameRate,
    ) -> Result<Self, VideoWriteError> {
        if !(MIN_SIDE_PX..=MAX_SIDE).contains(&width) || !(MIN_SIDE_PX..=MAX_SIDE).contains(&height)
        {
            return Err(VideoWriteError::Encode {
                path: name.to_owned(),
                reason: format!("frame size {width}x{height} is outside {MIN_SIDE_PX}..{MAX_SIDE}"),
            });
        }
        let header = Y4mHeader {
            width,
            height,
            chroma: match chroma {
                WriteChroma::C444 => Chroma::C444,
                WriteChroma::Mono => Chroma::Mono,
            },
            range: ColorRange::Limited,
            frame_rate: Some(frame_rate),
        };
        let mut writer = Self {
            out,
            name: name.to_owned(),
            planes: Vec::with_capacity(header.frame_len()),
            header,
            frames: 0,
        };
        let line = writer.header.to_line();
        writer.write_all(line.as_bytes())?;
        Ok(writer)
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), VideoWriteError> {
        self.out
            .write_all(bytes)
            .map_err(|source| VideoWriteError::Io {
                path: self.name.clone(),
                source,
            })
    }

    /// Appends one frame; it must have the size given at creation.
    pub fn write_frame(&mut self, image: &RgbImage) -> Result<(), VideoWriteError> {
        let (w, h) = (self.header.width, self.header.height);
        if (image.width(), image.height()) != (w, h) {
            return Err(VideoWriteError::SizeMismatch {
                path: self.name.clone(),
                index: self.frames,
                width: image.width(),
                height: image.height(),
                expected_width: w,
                expected_height: h,
            });
        }
        let n = w * h;
        let mut planes = std::mem::take(&mut self.planes);
        let chroma_planes = if self.header.chroma == Chroma::Mono {
            0
        } else {
            2
        };
        planes.clear();
        planes.resize(n * (1 + chroma_planes), 0);
        for (i, px) in image.data().chunks_exact(3).enumerate() {
            let [y, cb, cr] = rgb_to_ycbcr_limited([px[0], px[1], px[2]]);
            planes[i] = y;
            if chroma_planes == 2 {
                planes[n + i] = cb;
                planes[2 * n + i] = cr;
            }
        }
        let result = self
            .write_all(b"FRAME\n")
            .and_then(|()| self.write_all(&planes));
        self.planes = planes;
        result?;
        self.frames += 1;
        Ok(())
    }

    /// Number of frames written so far.
    pub fn frames(&self) -> u64 {
        self.frames
    }

    /// Flushes and returns the underlying writer.
    pub fn finish(mut self) -> Result<W, VideoWriteError> {
        self.out.flush().map_err(|source| VideoWriteError::Io {
            path: self.name.clone(),
            source,
        })?;
        Ok(self.out)
    }
}

/// True when every pixel has R = G = B, i.e. the image can be written as mono losslessly
/// in colour terms.
pub fn is_grey(image: &RgbImage) -> bool {
    image
        .data()
        .chunks_exact(3)
        .all(|p| p[0] == p[1] && p[1] == p[2])
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Cursor;

    /// The textbook float formula, as the reference for the fixed-point tables.
    fn reference(y: u8, cb: u8, cr: u8, range: ColorRange) -> [f64; 3] {
        let (y, cb, cr) = (f64::from(y), f64::from(cb), f64::from(cr));
        let (y, cb, cr) = match range {
            ColorRange::Limited => (
                (y - 16.0) * 255.0 / 219.0,
                (cb - 128.0) * 255.0 / 224.0,
                (cr - 128.0) * 255.0 / 224.0,
            ),
            ColorRange::Full => (y, cb - 128.0, cr - 128.0),
        };
        [
            y + 1.402 * cr,
            y - 0.344136 * cb - 0.714136 * cr,
            y + 1.772 * cb,
        ]
    }

    fn stream(header: &str, frames: &[Vec<u8>]) -> Vec<u8> {
        let mut s = header.as_bytes().to_vec();
        for f in frames {
            s.extend_from_slice(b"FRAME\n");
            s.extend_from_slice(f);
        }
        s
    }

    fn read_all(bytes: Vec<u8>) -> (Y4mHeader, Vec<Result<Frame, VideoError>>) {
        let reader = Y4mReader::new(Cursor::new(bytes), "t.y4m").unwrap();
        let header = reader.header().clone();
        (header, reader.collect())
    }

    fn gradient(w: usize, h: usize) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            [
                (x * 7 % 256) as u8,
                (y * 5 % 256) as u8,
                ((x * y) % 256) as u8,
            ]
        })
    }

    #[test]
    fn fixed_point_matches_the_float_formula() {
        for range in [ColorRange::Limited, ColorRange::Full] {
            let t = YuvToRgb::new(range);
            for y in (0..=255u8).step_by(3) {
                for cb in (0..=255u8).step_by(5) {
                    for cr in (0..=255u8).step_by(7) {
                        let got = t.pixel(y, cb, cr);
                        let want = reference(y, cb, cr, range);
                        for c in 0..3 {
                            let w = want[c].round().clamp(0.0, 255.0);
                            assert!(
                                (f64::from(got[c]) - w).abs() <= 1.0,
                                "{range:?} {y} {cb} {cr}: {got:?} vs {want:?}"
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn known_limited_range_values() {
        let t = YuvToRgb::new(ColorRange::Limited);
        assert_eq!(t.pixel(16, 128, 128), [0, 0, 0]);
        assert_eq!(t.pixel(235, 128, 128), [255, 255, 255]);
        assert_eq!(t.pixel(126, 128, 128), [128, 128, 128]);
        // BT.601 limited-range primaries (the values of colour bars).
        // (the codes are rounded, so the primaries come back within a level; expected
        // values computed with the float formula).
        assert_eq!(t.pixel(81, 90, 240), [254, 0, 0]);
        assert_eq!(t.pixel(145, 54, 34), [0, 255, 1]);
        assert_eq!(t.pixel(41, 240, 110), [0, 0, 255]);
        // Codes beyond the nominal range clip instead of wrapping.
        assert_eq!(t.pixel(0, 128, 128), [0, 0, 0]);
        assert_eq!(t.pixel(255, 128, 128), [255, 255, 255]);
    }

    #[test]
    fn known_full_range_values() {
        let t = YuvToRgb::new(ColorRange::Full);
        assert_eq!(t.pixel(0, 128, 128), [0, 0, 0]);
        assert_eq!(t.pixel(255, 128, 128), [255, 255, 255]);
        assert_eq!(t.pixel(128, 128, 128), [128, 128, 128]);
        assert_eq!(t.pixel(76, 85, 255), [254, 0, 0]);
        assert_eq!(t.pixel(150, 44, 21), [0, 255, 1]);
        assert_eq!(t.pixel(29, 255, 107), [0, 0, 254]);
    }

    #[test]
    fn header_tags_are_parsed() {
        let h = Y4mHeader::parse(
            b"YUV4MPEG2 W320 H240 F30000:1001 It A1:1 C420mpeg2 XYSCSS=420MPEG2\n",
        )
        .unwrap();
        assert_eq!(
            (h.width, h.height, h.chroma, h.range),
            (320, 240, Chroma::C420Mpeg2, ColorRange::Limited)
        );
        assert_eq!(h.frame_rate, FrameRate::new(30000, 1001));
        assert_eq!(h.frame_len(), 320 * 240 * 3 / 2);
        let h = Y4mHeader::parse(b"YUV4MPEG2 W33 H35 F0:0 XCOLORRANGE=FULL").unwrap();
        assert_eq!(
            (h.chroma, h.range, h.frame_rate),
            (Chroma::C420Jpeg, ColorRange::Full, None)
        );
        assert_eq!(h.chroma_size(), (17, 18));
    }

    #[test]
    fn all_chroma_layouts_parse_and_decode() {
        for (tag, chroma, len) in [
            ("420jpeg", Chroma::C420Jpeg, 64 * 32 * 3 / 2),
            ("420", Chroma::C420, 64 * 32 * 3 / 2),
            ("420mpeg2", Chroma::C420Mpeg2, 64 * 32 * 3 / 2),
            ("420paldv", Chroma::C420Paldv, 64 * 32 * 3 / 2),
            ("422", Chroma::C422, 64 * 32 * 2),
            ("444", Chroma::C444, 64 * 32 * 3),
            ("mono", Chroma::Mono, 64 * 32),
        ] {
            let header = format!("YUV4MPEG2 W64 H32 F25:1 Ip C{tag}\n");
            // Mid grey everywhere: every layout must give the same grey picture.
            let mut planes = vec![126; 64 * 32];
            planes.resize(len, 128);
            let (h, frames) = read_all(stream(&header, &[planes.clone(), planes]));
            assert_eq!(h.chroma, chroma, "{tag}");
            assert_eq!(frames.len(), 2, "{tag}");
            for f in frames {
                let f = f.unwrap();
                assert_eq!((f.image.width(), f.image.height()), (64, 32));
                assert!(f.image.data().iter().all(|&v| v == 128), "{tag}");
            }
        }
    }

    #[test]
    fn subsampled_chroma_is_replicated_over_its_block() {
        // 33x33 4:2:0: chroma 17x17; the last column/row use the last chroma sample.
        let (w, h) = (33, 33);
        let mut planes = vec![126u8; w * h];
        let (cw, ch) = (17, 17);
        let mut cb = vec![128u8; cw * ch];
        let cr_plane = vec![128u8; cw * ch];
        cb[0] = 240; // block (0..2, 0..2) blue-ish
        cb[cw * ch - 1] = 16; // bottom-right corner pixel only
        planes.extend(cb);
        planes.extend(cr_plane);
        let header = Y4mHeader::parse(b"YUV4MPEG2 W33 H33 C420").unwrap();
        let img = YuvToRgb::new(ColorRange::Limited)
            .decode(&header, &planes)
            .unwrap();
        let blue = img.pixel(0, 0);
        assert!(blue[2] > 200 && blue[0] == 128, "{blue:?}");
        assert_eq!(img.pixel(1, 1), blue);
        assert_eq!(img.pixel(2, 0), [128, 128, 128]);
        assert_eq!(img.pixel(0, 2), [128, 128, 128]);
        let yellow = img.pixel(32, 32);
        assert!(yellow[2] < 50, "{yellow:?}");
        assert_eq!(img.pixel(31, 32), [128, 128, 128]);
    }

    #[test]
    fn mono_is_grey_with_the_range_applied() {
        let header = "YUV4MPEG2 W32 H32 Cmono\n";
        let mut plane = vec![16u8; 32 * 32];
        plane[1] = 235;
        plane[2] = 126;
        let (_, frames) = read_all(stream(header, &[plane.clone()]));
        let img = &frames[0].as_ref().unwrap().image;
        assert_eq!(img.pixel(0, 0), [0, 0, 0]);
        assert_eq!(img.pixel(1, 0), [255, 255, 255]);
        assert_eq!(img.pixel(2, 0), [128, 128, 128]);
        let (_, frames) = read_all(stream(
            "YUV4MPEG2 W32 H32 Cmono XCOLORRANGE=FULL\n",
            &[plane],
        ));
        assert_eq!(frames[0].as_ref().unwrap().image.pixel(0, 0), [16, 16, 16]);
    }

    #[test]
    fn rgb_444_round_trip_is_within_two_levels() {
        let img = RgbImage::from_fn(64, 48, |x, y| {
            [(x * 4) as u8, (y * 5) as u8, ((x * 3 + y * 2) % 256) as u8]
        });
        // Plus the corners of the RGB cube.
        let mut img = img;
        for (i, c) in [
            [0, 0, 0],
            [255, 255, 255],
            [255, 0, 0],
            [0, 255, 0],
            [0, 0, 255],
            [255, 255, 0],
            [0, 255, 255],
            [255, 0, 255],
        ]
        .into_iter()
        .enumerate()
        {
            img.put_pixel(i, 0, c);
        }
        let mut w = Y4mWriter::new(
            Vec::new(),
            "t.y4m",
            64,
            48,
            WriteChroma::C444,
            FrameRate::new(25, 1).unwrap(),
        )
        .unwrap();
        w.write_frame(&img).unwrap();
        w.write_frame(&img).unwrap();
        let bytes = w.finish().unwrap();
        let (h, frames) = read_all(bytes);
        assert_eq!(h.chroma, Chroma::C444);
        assert_eq!(frames.len(), 2);
        let mut worst = 0;
        for f in frames {
            let f = f.unwrap();
            for (a, b) in f.image.data().iter().zip(img.data()) {
                worst = worst.max((i32::from(*a) - i32::from(*b)).abs());
            }
        }
        assert!(worst <= 2, "worst difference {worst}");
    }

    #[test]
    fn mono_writer_round_trips_grey_within_one_level() {
        let img = RgbImage::from_fn(32, 40, |x, y| {
            let g = ((x + 32 * y) % 256) as u8;
            [g, g, g]
        });
        assert!(is_grey(&img));
        let mut w = Y4mWriter::new(
            Vec::new(),
            "g.y4m",
            32,
            40,
            WriteChroma::Mono,
            FrameRate::new(10, 1).unwrap(),
        )
        .unwrap();
        w.write_frame(&img).unwrap();
        let bytes = w.finish().unwrap();
        assert!(bytes
            .starts_with(b"YUV4MPEG2 W32 H40 F10:1 Ip A1:1 Cmono XCOLORRANGE=LIMITED\nFRAME\n"));
        assert_eq!(bytes.len(), 58 + 6 + 32 * 40);
        let (_, frames) = read_all(bytes);
        let got = frames.into_iter().next().unwrap().unwrap().image;
        for (a, b) in got.data().iter().zip(img.data()) {
            assert!((i32::from(*a) - i32::from(*b)).abs() <= 1);
        }
    }

    #[test]
    fn writer_refuses_a_frame_of_another_size() {
        let mut w = Y4mWriter::new(
            Vec::new(),
            "o.y4m",
            32,
            32,
            WriteChroma::C444,
            FrameRate::new(25, 1).unwrap(),
        )
        .unwrap();
        let err = w.write_frame(&gradient(40, 32)).unwrap_err();
        assert!(err.to_string().contains("frame 0: size 40x32"), "{err}");
    }

    #[test]
    fn truncated_last_frame_names_its_index_after_the_good_ones() {
        let len = 64 * 32 * 3 / 2;
        let mut bytes = stream(
            "YUV4MPEG2 W64 H32 F25:1\n",
            &[vec![100; len], vec![100; len]],
        );
        bytes.extend_from_slice(b"FRAME\n");
        bytes.extend_from_slice(&[100; 1000]);
        let (_, frames) = read_all(bytes);
        assert_eq!(frames.len(), 3);
        assert!(frames[0].is_ok() && frames[1].is_ok());
        assert_eq!(frames[1].as_ref().unwrap().pts_ms, Some(40.0));
        let err = frames[2].as_ref().unwrap_err();
        assert_eq!(
            err.to_string(),
            format!("t.y4m: frame 2: truncated (got 1000 of {len} bytes)")
        );
        assert_eq!(err.frame_index(), Some(2));
    }

    #[test]
    fn bad_frame_marker_is_an_error_and_ends_the_stream() {
        let len = 32 * 32;
        let mut bytes = stream("YUV4MPEG2 W32 H32 Cmono\n", &[vec![100; len]]);
        bytes.extend_from_slice(b"GARBAGE\n");
        bytes.extend_from_slice(&[0; 2000]);
        let (_, frames) = read_all(bytes);
        assert_eq!(frames.len(), 2);
        let msg = frames[1].as_ref().unwrap_err().to_string();
        assert!(
            msg.starts_with("t.y4m: frame 1: bad frame header: expected FRAME"),
            "{msg}"
        );
    }

    #[test]
    fn garbage_and_bad_headers_are_clear_errors() {
        let cases: [(&[u8], &str); 9] = [
            (b"", "empty input"),
            // Over the 4096 cap, refused on the header before any frame buffer exists.
            (
                b"YUV4MPEG2 W16384 H16384\n",
                "width `W16384` is outside 1..4096",
            ),
            (
                b"YUV4MPEG2 W320 H4097\n",
                "height `H4097` is outside 1..4096",
            ),
            (b"\x89PNG\r\n\x1a\n....", "not a YUV4MPEG2 stream"),
            (b"YUV4MPEG2 W320\n", "missing height"),
            (b"YUV4MPEG2 W320 H2x0\n", "bad height tag `H2x0`"),
            (b"YUV4MPEG2 W16 H16\n", "under the smallest accepted 32x32"),
            (
                b"YUV4MPEG2 W320 H240 C420p10\n",
                "unsupported chroma layout `C420p10`",
            ),
            (b"YUV4MPEG2 W320 H240", "input ends inside the header"),
        ];
        for (bytes, want) in cases {
            let err = Y4mReader::new(Cursor::new(bytes.to_vec()), "in.y4m")
                .err()
                .unwrap();
            let msg = err.to_string();
            assert!(msg.starts_with("in.y4m: bad Y4M stream header: "), "{msg}");
            assert!(msg.contains(want), "{msg} should say {want}");
        }
    }

    #[test]
    fn a_header_without_frames_is_an_empty_video() {
        let (_, frames) = read_all(b"YUV4MPEG2 W32 H32\n".to_vec());
        assert!(frames.is_empty());
    }

    #[test]
    fn frame_parameters_are_tolerated() {
        let bytes = stream("YUV4MPEG2 W32 H32 Cmono\n", &[]);
        let mut bytes = bytes;
        bytes.extend_from_slice(b"FRAME Ixyz\n");
        bytes.extend_from_slice(&[16; 32 * 32]);
        let (_, frames) = read_all(bytes);
        assert!(frames[0].is_ok());
    }
}
