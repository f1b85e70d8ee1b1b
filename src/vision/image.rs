//! In-memory frames: packed 8-bit RGB and grey images, and borrowed rectangular views of them.
//!
//! Every descriptor works on an [`RgbView`] so that the six regions of a frame are described
//! without copying pixels. Decoders (PNG files, video) produce [`RgbImage`]s; grey sources are
//! expanded to R = G = B at decode time so the rest of the pipeline sees one pixel format.

use super::regions::Rect;
use thiserror::Error;

/// Smallest frame side the descriptors accept (the region rule of mpeg7.md section 0, see `docs/mpeg7.md`
/// needs a quarter of each side to be at least 8 pixels).
pub const MIN_SIDE_PX: usize = 32;

/// Largest image side accepted from a file, 4096 px: larger declared sizes are refused from
/// the header, before decoding (`crate::video` applies the same cap to every frame source).
pub const MAX_FILE_SIDE_PX: u32 = 4096;

/// Why an image could not be built or read.
#[derive(Debug, Error)]
pub enum ImageError {
    #[error(
        "image is {width}x{height}; the smallest accepted size is {MIN_SIDE_PX}x{MIN_SIDE_PX}"
    )]
    TooSmall { width: usize, height: usize },
    #[error("pixel buffer holds {got} bytes but {width}x{height} RGB needs {expected}")]
    BufferSize {
        width: usize,
        height: usize,
        expected: usize,
        got: usize,
    },
    #[error("cannot read image {path}: {reason}")]
    Read { path: String, reason: String },
}

/// A packed RGB8 image, row-major, without row padding.
#[derive(Clone, PartialEq, Eq)]
pub struct RgbImage {
    width: usize,
    height: usize,
    data: Vec<u8>,
}

impl std::fmt::Debug for RgbImage {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "RgbImage({}x{})", self.width, self.height)
    }
}

impl RgbImage {
    /// Wraps a packed RGB buffer; refuses a buffer whose length does not fit the size.
    /// Any size is accepted here (textures, crops); inputs that become camera frames are
    /// checked with [`RgbImage::check_frame_size`].
    pub fn new(width: usize, height: usize, data: Vec<u8>) -> Result<Self, ImageError> {
        let expected = width * height * 3;
        if data.len() != expected {
            return Err(ImageError::BufferSize {
                width,
                height,
                expected,
                got: data.len(),
            });
        }
        Ok(Self {
            width,
            height,
            data,
        })
    }

    /// Builds an image from a per-pixel function of (x, y).
    pub fn from_fn(
        width: usize,
        height: usize,
        mut f: impl FnMut(usize, usize) -> [u8; 3],
    ) -> Self {
        let mut data = Vec::with_capacity(width * height * 3);
        for y in 0..height {
            for x in 0..width {
                data.extend_from_slice(&f(x, y));
            }
        }
        Self {
            width,
            height,
            data,
        }
    }

    /// Refuses frames under 32x32, the smallest size the region rule is defined for.
    pub fn check_frame_size(&self) -> Result<(), ImageError> {
        if self.width < MIN_SIDE_PX || self.height < MIN_SIDE_PX {
            return Err(ImageError::TooSmall {
                width: self.width,
                height: self.height,
            });
        }
        Ok(())
    }

    /// Expands a grey buffer (one byte per pixel) to R = G = B.
    pub fn from_gray(width: usize, height: usize, gray: &[u8]) -> Result<Self, ImageError> {
        if gray.len() != width * height {
            return Err(ImageError::BufferSize {
                width,
                height,
                expected: width * height,
                got: gray.len(),
            });
        }
        let data = gray.iter().flat_map(|&g| [g, g, g]).collect();
        Self::new(width, height, data)
    }

    /// Reads a camera frame (PNG, JPEG, PNM) from disk; refuses frames under 32x32.
    pub fn open(path: &std::path::Path) -> Result<Self, ImageError> {
        let img = Self::open_any(path)?;
        img.check_frame_size()?;
        Ok(img)
    }

    /// Reads an image of any size (textures, obstacle pictures) from disk.
    pub fn open_any(path: &std::path::Path) -> Result<Self, ImageError> {
        let read_err = |reason: String| ImageError::Read {
            path: path.display().to_string(),
            reason,
        };
        let mut reader = image::ImageReader::open(path)
            .map_err(|e| read_err(e.to_string()))?
            .with_guessed_format()
            .map_err(|e| read_err(e.to_string()))?;
        // The same cap as every video frame (4096x4096): a forged header is refused before
        // decoding instead of asking for gigabytes.
        let side = MAX_FILE_SIDE_PX;
        let mut limits = image::Limits::default();
        limits.max_image_width = Some(side);
        limits.max_image_height = Some(side);
        limits.max_alloc = Some(u64::from(side) * u64::from(side) * 8);
        reader.limits(limits);
        let decoded = reader.decode().map_err(|e| read_err(e.to_string()))?;
        let rgb = decoded.to_rgb8();
        let (w, h) = (rgb.width() as usize, rgb.height() as usize);
        Self::new(w, h, rgb.into_raw())
    }

    /// Writes the image as PNG (lossless).
    pub fn save_png(&self, path: &std::path::Path) -> Result<(), ImageError> {
        image::save_buffer(
            path,
            &self.data,
            self.width as u32,
            self.height as u32,
            image::ExtendedColorType::Rgb8,
        )
        .map_err(|e| ImageError::Read {
            path: path.display().to_string(),
            reason: e.to_string(),
        })
    }

    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// The packed RGB bytes, row after row.
    pub fn data(&self) -> &[u8] {
        &self.data
    }

    pub fn data_mut(&mut self) -> &mut [u8] {
        &mut self.data
    }

    pub fn into_raw(self) -> Vec<u8> {
        self.data
    }

    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let i = (y * self.width + x) * 3;
        [self.data[i], self.data[i + 1], self.data[i + 2]]
    }

    pub fn put_pixel(&mut self, x: usize, y: usize, rgb: [u8; 3]) {
        let i = (y * self.width + x) * 3;
        self.data[i..i + 3].copy_from_slice(&rgb);
    }

    /// The whole image as a view.
    pub fn view(&self) -> RgbView<'_> {
        RgbView {
            data: &self.data,
            stride_px: self.width,
            width: self.width,
            height: self.height,
        }
    }

    /// A rectangle of the image as a view. The rectangle is clipped to the image, so a view
    /// never reads outside the buffer.
    pub fn crop(&self, rect: Rect) -> RgbView<'_> {
        self.view().crop(rect)
    }
}

/// A borrowed rectangle of an RGB image.
#[derive(Clone, Copy)]
pub struct RgbView<'a> {
    data: &'a [u8],
    stride_px: usize,
    width: usize,
    height: usize,
}

impl<'a> RgbView<'a> {
    pub fn width(&self) -> usize {
        self.width
    }

    pub fn height(&self) -> usize {
        self.height
    }

    /// Number of pixels in the view.
    pub fn len(&self) -> usize {
        self.width * self.height
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Row `y` of the view as packed RGB bytes (`3 * width` of them).
    pub fn row(&self, y: usize) -> &'a [u8] {
        let start = y * self.stride_px * 3;
        &self.data[start..start + self.width * 3]
    }

    pub fn pixel(&self, x: usize, y: usize) -> [u8; 3] {
        let r = self.row(y);
        [r[3 * x], r[3 * x + 1], r[3 * x + 2]]
    }

    /// Pixels in raster order.
    pub fn pixels(&self) -> impl Iterator<Item = [u8; 3]> + 'a {
        let this = *self;
        (0..this.height).flat_map(move |y| this.row(y).chunks_exact(3).map(|p| [p[0], p[1], p[2]]))
    }

    /// A sub-rectangle of this view, clipped to it.
    pub fn crop(&self, rect: Rect) -> RgbView<'a> {
        let x0 = rect.x.min(self.width);
        let y0 = rect.y.min(self.height);
        let w = rect.w.min(self.width - x0);
        let h = rect.h.min(self.height - y0);
        let offset = (y0 * self.stride_px + x0) * 3;
        RgbView {
            data: if h == 0 { &[] } else { &self.data[offset..] },
            stride_px: self.stride_px,
            width: if h == 0 { 0 } else { w },
            height: h,
        }
    }

    /// Copies the view into an owned image.
    pub fn to_image(&self) -> Result<RgbImage, ImageError> {
        let mut data = Vec::with_capacity(self.len() * 3);
        for y in 0..self.height {
            data.extend_from_slice(self.row(y));
        }
        RgbImage::new(self.width, self.height, data)
    }

    /// Applies a per-pixel grey conversion, producing a packed grey image of the view.
    pub fn to_gray(&self, f: impl Fn([u8; 3]) -> u8) -> GrayImage {
        let mut data = Vec::with_capacity(self.len());
        for y in 0..self.height {
            data.extend(self.row(y).chunks_exact(3).map(|p| f([p[0], p[1], p[2]])));
        }
        GrayImage {
            width: self.width,
            height: self.height,
            data,
        }
    }
}

/// A packed 8-bit grey image (the input of EHD and HTD).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct GrayImage {
    pub width: usize,
    pub height: usize,
    /// Row-major, `width * height` bytes.
    pub data: Vec<u8>,
}

impl GrayImage {
    pub fn get(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.width + x]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn gradient() -> RgbImage {
        RgbImage::from_fn(40, 36, |x, y| [x as u8, y as u8, (x + y) as u8])
    }

    #[test]
    fn crop_reads_the_pixels_of_the_rectangle() {
        let img = gradient();
        let v = img.crop(Rect::new(10, 5, 8, 4));
        assert_eq!((v.width(), v.height()), (8, 4));
        assert_eq!(v.pixel(0, 0), [10, 5, 15]);
        assert_eq!(v.pixel(7, 3), [17, 8, 25]);
        assert_eq!(v.pixels().count(), 32);
    }

    #[test]
    fn crop_is_clipped_to_the_image() {
        let img = gradient();
        let v = img.crop(Rect::new(35, 30, 100, 100));
        assert_eq!((v.width(), v.height()), (5, 6));
        let empty = img.crop(Rect::new(100, 100, 5, 5));
        assert!(empty.is_empty());
        assert_eq!(empty.pixels().count(), 0);
    }

    #[test]
    fn wrong_buffer_and_tiny_frames_are_errors() {
        assert!(matches!(
            RgbImage::new(32, 32, vec![0; 10]),
            Err(ImageError::BufferSize { .. })
        ));
        let small = RgbImage::new(31, 40, vec![0; 31 * 40 * 3]).unwrap();
        assert!(matches!(
            small.check_frame_size(),
            Err(ImageError::TooSmall { .. })
        ));
    }

    #[test]
    fn grey_input_is_expanded_to_equal_channels() {
        let img = RgbImage::from_gray(32, 32, &[7; 32 * 32]).unwrap();
        assert_eq!(img.pixel(3, 4), [7, 7, 7]);
    }
}
