//! Frame directories: a video stored as one image file per frame, and the writer of the
//! lossless numbered PNG frames `odbot synth --out DIR` produces (what training reads).
//!
//! [`super::open`] uses [`FrameDir`] when the input path is a directory. Files are PNG,
//! JPEG, PGM or PPM (by extension, case-insensitive: `png`, `jpg`, `jpeg`, `pgm`, `ppm`,
//! `pnm`); everything else in the directory (a `truth.csv`, a README, sub-directories) is
//! ignored. Frames are ordered by the number in the file name, compared as numbers (the last
//! run of digits, so `frame_2` comes before `frame_10` and `cam1_0007` sorts by 7); ties and
//! files without a number, which come after all numbered ones, are ordered by name.
//!
//! A file that cannot be read or decoded is an error naming that file and its frame index;
//! the iterator then goes on with the next file.

use super::{Frame, FrameProblem, VideoError, VideoWriteError};
use crate::vision::RgbImage;
use std::cmp::Ordering;
use std::path::{Path, PathBuf};

/// Extensions taken as frames, lower case.
const FRAME_EXTENSIONS: [&str; 6] = ["png", "jpg", "jpeg", "pgm", "ppm", "pnm"];

/// The frames of a directory, in frame order.
#[derive(Debug)]
pub struct FrameDir {
    files: Vec<PathBuf>,
    next: usize,
}

impl FrameDir {
    /// Lists and orders the frame files of `dir`. An empty listing is an error: a video
    /// without frames is almost always a wrong path.
    pub fn open(dir: &Path) -> Result<Self, VideoError> {
        let name = dir.display().to_string();
        let open_err = |source| VideoError::Open {
            path: name.clone(),
            source,
        };
        let mut files = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(open_err)? {
            let path = entry.map_err(open_err)?.path();
            if is_frame_file(&path) && path.is_file() {
                files.push(path);
            }
        }
        if files.is_empty() {
            return Err(VideoError::NoFrames { path: name });
        }
        // Names that are not UTF-8 compare by their lossy form; the full paths break the
        // ties that form may create, so the order is total and stable.
        files.sort_by(|a, b| frame_order(&file_name(a), &file_name(b)).then_with(|| a.cmp(b)));
        Ok(Self { files, next: 0 })
    }

    /// The frame files in the order they are delivered.
    pub fn files(&self) -> &[PathBuf] {
        &self.files
    }

    /// The file of frame `index` as error messages name it.
    pub(crate) fn file_name(&self, index: u64) -> String {
        usize::try_from(index)
            .ok()
            .and_then(|i| self.files.get(i))
            .map_or_else(String::new, |p| p.display().to_string())
    }
}

impl Iterator for FrameDir {
    type Item = Result<Frame, VideoError>;

    fn next(&mut self) -> Option<Self::Item> {
        let path = self.files.get(self.next)?;
        let index = self.next as u64;
        self.next += 1;
        Some(match decode_file(path) {
            Ok(image) => Ok(Frame {
                index,
                image,
                pts_ms: None,
                stored: None,
            }),
            Err(problem) => Err(VideoError::frame(
                &path.display().to_string(),
                index,
                problem,
            )),
        })
    }

    fn size_hint(&self) -> (usize, Option<usize>) {
        let left = self.files.len() - self.next;
        (left, Some(left))
    }
}

fn file_name(path: &Path) -> String {
    path.file_name()
        .map(|n| n.to_string_lossy().into_owned())
        .unwrap_or_default()
}

fn is_frame_file(path: &Path) -> bool {
    path.extension()
        .and_then(|e| e.to_str())
        .is_some_and(|e| FRAME_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()))
}

fn decode_file(path: &Path) -> Result<RgbImage, FrameProblem> {
    let bytes = std::fs::read(path).map_err(|e| FrameProblem::Io(e.to_string()))?;
    // The extension is the hint; the content's signature wins when it is recognised (a PNG
    // saved as .jpg still decodes).
    let hint = path
        .extension()
        .and_then(image::ImageFormat::from_extension);
    super::decode_still(&bytes, hint, super::SizeCap::FILE)
}

/// The frame number of a file name: its last run of ASCII digits, without leading zeros
/// (kept as text so a 30-digit number neither overflows nor panics).
///
/// The search runs over bytes: an ASCII digit is one byte and never part of a multibyte
/// UTF-8 character, so both ends of the run are character boundaries whatever surrounds it
/// (`é1.png`, `１２3.png` with full-width digits, which are not frame numbers).
fn frame_number(name: &str) -> Option<&str> {
    let stem = name.rsplit_once('.').map_or(name, |(stem, _)| stem);
    let bytes = stem.as_bytes();
    let end = bytes.iter().rposition(u8::is_ascii_digit)? + 1;
    let start = bytes[..end]
        .iter()
        .rposition(|b| !b.is_ascii_digit())
        .map_or(0, |i| i + 1);
    let digits = stem.get(start..end)?;
    let trimmed = digits.trim_start_matches('0');
    Some(if trimmed.is_empty() { "0" } else { trimmed })
}

/// Natural frame order: numbered files by number (then name), then unnumbered ones by name.
pub fn frame_order(a: &str, b: &str) -> Ordering {
    match (frame_number(a), frame_number(b)) {
        (Some(x), Some(y)) => x
            .len()
            .cmp(&y.len())
            .then_with(|| x.cmp(y))
            .then_with(|| a.cmp(b)),
        (Some(_), None) => Ordering::Less,
        (None, Some(_)) => Ordering::Greater,
        (None, None) => a.cmp(b),
    }
}

/// Writes frames as `frame_000000.png`, `frame_000001.png`, ... (lossless).
#[derive(Debug)]
pub struct FrameDirWriter {
    dir: PathBuf,
    next: u64,
}

impl FrameDirWriter {
    /// Creates `dir` (and its parents) if needed. Existing files are overwritten frame by
    /// frame, not removed.
    pub fn create(dir: &Path) -> Result<Self, VideoWriteError> {
        std::fs::create_dir_all(dir).map_err(|source| VideoWriteError::Io {
            path: dir.display().to_string(),
            source,
        })?;
        Ok(Self {
            dir: dir.to_path_buf(),
            next: 0,
        })
    }

    /// Path the next frame will be written to.
    pub fn next_path(&self) -> PathBuf {
        self.dir.join(format!("frame_{:06}.png", self.next))
    }

    /// Writes one frame and returns its path.
    pub fn write_frame(&mut self, image: &RgbImage) -> Result<PathBuf, VideoWriteError> {
        let path = self.next_path();
        image.save_png(&path).map_err(|e| VideoWriteError::Encode {
            path: path.display().to_string(),
            reason: e.to_string(),
        })?;
        self.next += 1;
        Ok(path)
    }

    /// Number of frames written so far.
    pub fn frames(&self) -> u64 {
        self.next
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A fresh directory under the target dir's temp area, unique per test.
    fn temp_dir(name: &str) -> PathBuf {
        let dir = std::env::temp_dir().join(format!("odbot-video-{}-{name}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap();
        dir
    }

    #[test]
    fn natural_order_compares_numbers_as_numbers() {
        let mut names = vec![
            "frame_10.png",
            "b.png",
            "frame_2.png",
            "a.png",
            "frame_0002.jpg",
            "x99999999999999999999999999.png",
            "f1_3.png",
            "frame_1.pgm",
        ];
        names.sort_by(|a, b| frame_order(a, b));
        assert_eq!(
            names,
            [
                "frame_1.pgm",
                "frame_0002.jpg",
                "frame_2.png",
                "f1_3.png",
                "frame_10.png",
                "x99999999999999999999999999.png",
                "a.png",
                "b.png"
            ]
        );
        assert_eq!(frame_number("img007.png"), Some("7"));
        assert_eq!(frame_number("000.png"), Some("0"));
        assert_eq!(frame_number("no_number.png"), None);
    }

    #[test]
    fn names_with_multibyte_characters_order_by_their_number_without_panicking() {
        // Multibyte characters before, between and after the digits, and non-ASCII digits
        // (full-width, Arabic-Indic), which are letters here, not frame numbers.
        assert_eq!(frame_number("é1.png"), Some("1"));
        assert_eq!(frame_number("ü12é.png"), Some("12"));
        assert_eq!(frame_number("日本3語04.jpg"), Some("4"));
        assert_eq!(frame_number("é.png"), None);
        assert_eq!(frame_number("１２.png"), None);
        assert_eq!(frame_number("٣é7.png"), Some("7"));
        assert_eq!(frame_number("🦀🦀009🦀.ppm"), Some("9"));
        let mut names = vec![
            "日本10.png",
            "é2.png",
            "ü12é.png",
            "é1.png",
            "１２.png",
            "🦀🦀009🦀.ppm",
            "a.png",
        ];
        names.sort_by(|a, b| frame_order(a, b));
        assert_eq!(
            names,
            [
                "é1.png",
                "é2.png",
                "🦀🦀009🦀.ppm",
                "日本10.png",
                "ü12é.png",
                "a.png",
                "１２.png"
            ]
        );
    }

    #[cfg(unix)]
    #[test]
    fn a_directory_with_unicode_and_non_utf8_names_lists_in_frame_order() {
        use std::os::unix::ffi::OsStrExt;
        let dir = temp_dir("unicode");
        let img = RgbImage::from_fn(32, 32, |x, y| [x as u8, y as u8, 0]);
        let names: [&[u8]; 4] = [
            b"\xC3\xA93.png",
            b"\xFF\xFE2.png",
            "é1.png".as_bytes(),
            b"\xFF0.png",
        ];
        for name in names {
            let path = dir.join(std::ffi::OsStr::from_bytes(name));
            img.save_png(&path).unwrap();
        }
        let listed: Vec<Vec<u8>> = FrameDir::open(&dir)
            .unwrap()
            .files()
            .iter()
            .map(|p| p.file_name().unwrap().as_bytes().to_vec())
            .collect();
        assert_eq!(
            listed,
            [
                b"\xFF0.png".to_vec(),
                "é1.png".into(),
                b"\xFF\xFE2.png".to_vec(),
                "é3.png".into()
            ]
        );
        assert_eq!(
            FrameDir::open(&dir).unwrap().filter(Result::is_ok).count(),
            4
        );
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn written_frames_read_back_exactly_in_order() {
        let dir = temp_dir("roundtrip");
        let mut w = FrameDirWriter::create(&dir).unwrap();
        let frames: Vec<RgbImage> = (0..12)
            .map(|k| RgbImage::from_fn(40, 32, move |x, y| [(x + k) as u8, y as u8, k as u8]))
            .collect();
        for f in &frames {
            w.write_frame(f).unwrap();
        }
        assert!(dir.join("frame_000011.png").is_file());
        std::fs::write(dir.join("truth.csv"), "frame,presence\n").unwrap();
        let read: Vec<_> = FrameDir::open(&dir).unwrap().map(Result::unwrap).collect();
        assert_eq!(read.len(), 12);
        for (k, f) in read.iter().enumerate() {
            assert_eq!(f.index, k as u64);
            assert_eq!(f.image, frames[k]);
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn pgm_ppm_and_jpeg_files_are_frames() {
        let dir = temp_dir("formats");
        let mut pgm = b"P5\n32 32\n255\n".to_vec();
        pgm.extend((0..32 * 32).map(|i| (i % 256) as u8));
        std::fs::write(dir.join("f_1.pgm"), pgm).unwrap();
        let mut ppm = b"P6\n32 32\n255\n".to_vec();
        ppm.extend(std::iter::repeat_n([10u8, 20, 30], 32 * 32).flatten());
        std::fs::write(dir.join("f_2.PPM"), ppm).unwrap();
        let img = super::super::mjpeg::tests::test_image(32, 32);
        std::fs::write(
            dir.join("f_3.jpg"),
            super::super::mjpeg::tests::encode_jpeg(&img),
        )
        .unwrap();
        let frames: Vec<_> = FrameDir::open(&dir).unwrap().map(Result::unwrap).collect();
        assert_eq!(frames.len(), 3);
        assert_eq!(frames[0].image.pixel(5, 0), [5, 5, 5]);
        assert_eq!(frames[1].image.pixel(3, 3), [10, 20, 30]);
        assert_eq!(frames[2].image.width(), 32);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn a_bad_file_is_an_error_naming_it_and_the_next_file_follows() {
        let dir = temp_dir("badfile");
        let img = RgbImage::from_fn(32, 32, |x, _| [x as u8, 0, 0]);
        img.save_png(&dir.join("frame_1.png")).unwrap();
        std::fs::write(dir.join("frame_2.png"), b"not a png at all").unwrap();
        img.save_png(&dir.join("frame_3.png")).unwrap();
        let frames: Vec<_> = FrameDir::open(&dir).unwrap().collect();
        assert_eq!(frames.len(), 3);
        let err = frames[1].as_ref().unwrap_err();
        let msg = err.to_string();
        assert!(msg.contains("frame_2.png: frame 1: cannot decode"), "{msg}");
        assert_eq!(frames[2].as_ref().unwrap().index, 2);
        std::fs::remove_dir_all(&dir).unwrap();
    }

    proptest::proptest! {
        #[test]
        fn random_file_contents_never_panic(
            magic in 0usize..4,
            bytes in proptest::collection::vec(proptest::prelude::any::<u8>(), 0..400),
        ) {
            let magics: [&[u8]; 4] = [b"", b"\x89PNG\r\n\x1a\n", b"P6\n32 32\n255\n", b"P5\n40 "];
            let data = [magics[magic], &bytes].concat();
            use image::ImageFormat::{Jpeg, Png, Pnm};
            for hint in [None, Some(Png), Some(Jpeg), Some(Pnm)] {
                let _ = super::super::decode_still(&data, hint, super::super::SizeCap::FILE);
            }
        }
    }

    #[test]
    fn a_directory_without_frames_is_an_error() {
        let dir = temp_dir("empty");
        std::fs::write(dir.join("notes.txt"), b"hi").unwrap();
        let err = FrameDir::open(&dir).unwrap_err();
        assert!(matches!(err, VideoError::NoFrames { .. }), "{err}");
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
