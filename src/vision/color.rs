//! Per-pixel colour conversions exactly as the MPEG-7 XM computes them: the XM's private
//! RGB to L*u*v* (DCD), the integer HSV of `RGB_To_HSV` (SCD), the truncated channel mean
//! (EHD) and the 15-bit fixed-point BT.601 luma this project uses for HTD. Each is the single
//! definition the descriptor modules, their fast paths and their naive references share.

/// XM linearisation of one 8-bit component (not the sRGB curve).
#[inline]
fn linearise(c: u8) -> f64 {
    let c = c as f64;
    if c <= 20.0 {
        8.715e-4 * c
    } else {
        ((c + 25.245) / 280.245).powf(2.22)
    }
}

/// The XM white point, written as the reference writes it.
const X0: f64 = 0.607 + 0.174 + 0.201;
const Y0: f64 = 0.299 + 0.587 + 0.114;
const Z0: f64 = 0.066 + 1.117;

fn white_uv() -> (f64, f64) {
    let d = X0 + 15.0 * Y0 + 3.0 * Z0;
    (4.0 * X0 / d, 9.0 * Y0 / d)
}

/// Per-component linearisation table, built once: the DCD converts every pixel of a frame,
/// and `powf` per component per pixel is the single most expensive step otherwise.
fn lin_table() -> &'static [f64; 256] {
    static TABLE: std::sync::OnceLock<[f64; 256]> = std::sync::OnceLock::new();
    TABLE.get_or_init(|| std::array::from_fn(|c| linearise(c as u8)))
}

/// XM `rgb2luv`: 8-bit RGB to L*u*v*, stored as f32 as the reference does.
///
/// Written operation for operation as `rgb2luv2` in MPEG7FEX `imgutil.cpp` (and `RGB2LUV` in
/// XM-2015) so that every f64 intermediate rounds the same way: `pow(Y, 1/3)` rather than
/// `cbrt`, and u and v are computed from the f32-rounded L, as the reference reads L back
/// from its float output array.
#[inline]
pub fn rgb_to_luv(rgb: [u8; 3]) -> [f32; 3] {
    let t = lin_table();
    let (r, g, b) = (t[rgb[0] as usize], t[rgb[1] as usize], t[rgb[2] as usize]);
    let x_ = 0.412453 * r + 0.357580 * g + 0.180423 * b;
    let y_ = 0.212671 * r + 0.715160 * g + 0.072169 * b;
    let z_ = 0.019334 * r + 0.119193 * g + 0.950227 * b;
    let (x, y) = if x_ == 0.0 && y_ == 0.0 && z_ == 0.0 {
        (1.0 / 3.0, 1.0 / 3.0)
    } else {
        let sum = x_ + y_ + z_;
        (x_ / sum, y_ / sum)
    };
    let den = -2.0 * x + 12.0 * y + 3.0;
    let (up, vp) = (4.0 * x / den, 9.0 * y / den);
    let l32 = if y_ > 0.008856 {
        (116.0 * y_.powf(1.0 / 3.0) - 16.0) as f32
    } else {
        (903.3 * y_) as f32
    };
    let l = l32 as f64;
    let (u0, v0) = white_uv();
    [
        l32,
        (13.0 * l * (up - u0)) as f32,
        (13.0 * l * (vp - v0)) as f32,
    ]
}

/// XM `luv2rgb` (MPEG7FEX `imgutil.cpp`): the inverse of [`rgb_to_luv`] followed by a
/// Rec.709-style encoding, clamped to 0..255 and rounded with `lroundf` on the f32 value
/// (half away from zero), operation for operation as the reference (including its matrix
/// coefficient -0.498536 and the `den = 6 + 3u' - 8v'` form of the chromaticity inverse).
pub fn luv_to_rgb(luv: [f32; 3]) -> [u8; 3] {
    let (big_x, big_y, big_z) = if luv[0] > 0.0 {
        let (l, u, v) = (luv[0] as f64, luv[1] as f64, luv[2] as f64);
        let (u0, v0) = white_uv();
        let y = if luv[0] < 8.0 {
            l / 903.3
        } else {
            ((l + 16.0) / 116.0).powf(3.0)
        };
        let up = u / 13.0 / l + u0;
        let vp = v / 13.0 / l + v0;
        let den = 6.0 + 3.0 * up - 8.0 * vp;
        let cx = 4.5 * up / den;
        let cy = 2.0 * vp / den;
        (cx / cy * y, y, (1.0 - cx - cy) / cy * y)
    } else {
        (0.0, 0.0, 0.0)
    };
    let r = 3.240479 * big_x - 1.537150 * big_y - 0.498536 * big_z;
    let g = -0.969256 * big_x + 1.875992 * big_y + 0.041556 * big_z;
    let b = 0.055648 * big_x - 0.204043 * big_y + 1.057311 * big_z;
    let enc = |t: f64| {
        let mut e = if t <= 0.018 {
            255.0 * 4.5 * t
        } else {
            255.0 * (1.099 * t.powf(0.45) - 0.099)
        };
        // The XM's `if (e > 255) e = 255; else if (e < 0) e = 0;`, which also keeps a NaN.
        e = e.clamp(0.0, 255.0);
        // `lroundf((float)e)`; a NaN (degenerate chromaticity) maps to 0 instead of the C UB.
        let f = e as f32;
        if f.is_nan() {
            0
        } else {
            f.round() as u8
        }
    };
    [enc(r), enc(g), enc(b)]
}

/// The EHD grey level: the f32 mean of R, G and B truncated to u8 (not luma).
#[inline]
pub fn ehd_gray(rgb: [u8; 3]) -> u8 {
    ((rgb[0] as f32 + rgb[1] as f32 + rgb[2] as f32) / 3.0) as u8
}

/// BT.601 luma in 15-bit fixed point, `(9798 R + 19235 G + 3735 B + 16384) >> 15`: the grey
/// image the golden HTD values were computed from.
#[inline]
pub fn luma_bt601(rgb: [u8; 3]) -> u8 {
    ((9798 * rgb[0] as u32 + 19235 * rgb[1] as u32 + 3735 * rgb[2] as u32 + 16384) >> 15) as u8
}

/// XM `RGB_To_HSV`, integer version: (H, S, V) each 0..255. The branch order is the
/// reference's, including its quirk that R > G = B gives H = 255 (last hue bin).
#[inline]
pub fn hsv_xm(rgb: [u8; 3]) -> (u8, u8, u8) {
    let (r, g, b) = (rgb[0] as i32, rgb[1] as i32, rgb[2] as i32);
    let max = r.max(g).max(b);
    let min = r.min(g).min(b);
    if max == 0 {
        return (0, 0, 0);
    }
    let s = (max - min) * 255 / max;
    if max == min {
        return (0, s as u8, max as u8);
    }
    let f = |a: i32, b: i32| a as f64 / b as f64;
    let h6 = if g > b {
        if r > g {
            f(g - b, r - b)
        } else if b > r {
            2.0 + f(b - r, g - r)
        } else {
            2.0 - f(r - b, g - b)
        }
    } else if r > b {
        6.0 - f(b - g, r - g)
    } else if g > r {
        4.0 - f(g - r, b - r)
    } else {
        4.0 + f(r - g, b - g)
    };
    let h = (h6 / 6.0 * 255.0) as i32;
    (h.clamp(0, 255) as u8, s as u8, max as u8)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn luv_of_black_and_white() {
        assert_eq!(rgb_to_luv([0, 0, 0]), [0.0, 0.0, 0.0]);
        let w = rgb_to_luv([255, 255, 255]);
        assert!((w[0] - 100.0).abs() < 0.5, "{w:?}");
    }

    #[test]
    fn luv_round_trip_lands_in_the_same_5_bit_bin_mostly() {
        // luv2rgb is the XM's approximate inverse; the DCD only ever uses it through `>> 3`.
        let mut same = 0;
        let mut total = 0;
        for r in (0..=255).step_by(17) {
            for g in (0..=255).step_by(17) {
                for b in (0..=255).step_by(17) {
                    let back = luv_to_rgb(rgb_to_luv([r as u8, g as u8, b as u8]));
                    total += 1;
                    let d = (back[0] as i32 - r).abs()
                        + (back[1] as i32 - g).abs()
                        + (back[2] as i32 - b).abs();
                    if d <= 12 {
                        same += 1;
                    }
                }
            }
        }
        assert!(same * 10 >= total * 9, "{same}/{total}");
    }

    #[test]
    fn hsv_hue_quirk_is_reproduced() {
        assert_eq!(hsv_xm([200, 10, 10]).0, 255);
        assert_eq!(hsv_xm([10, 200, 10]).0, 85);
        assert_eq!(hsv_xm([0, 0, 0]), (0, 0, 0));
        assert_eq!(hsv_xm([90, 90, 90]), (0, 0, 90));
    }

    #[test]
    fn grey_conversions() {
        assert_eq!(ehd_gray([1, 1, 2]), 1);
        assert_eq!(ehd_gray([255, 255, 255]), 255);
        assert_eq!(luma_bt601([255, 255, 255]), 255);
        assert_eq!(luma_bt601([0, 255, 0]), 150);
    }
}
