//! Test support shared by the descriptor modules' conformance tests: where the golden
//! reference data lives (`tests/fixtures/mpeg7-golden/`, copied from the project's shared
//! reference set) and how to load an image with its reference JSON.

use super::RgbImage;

/// Directory of the golden images, JSON and `distances.csv` (with a trailing slash).
pub const DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/tests/fixtures/mpeg7-golden/");

/// The golden images, without extension.
pub const IMAGES: [&str; 5] = [
    "corridor_320x240",
    "flat_green_320x240",
    "pinknoise_320x240",
    "texture_320x240",
    "two_colors_320x240",
];

/// The second reference set (`sizes/`): a 324 x 244 frame (regions whose sides are not
/// multiples of 4, 61 px high top and bottom regions that the EHD upsamples) and a noisy
/// 320 x 240 frame (DCD percentages near a quantisation step). Same JSON layout.
pub const SIZES: [&str; 2] = [
    "sizes/gravel_cardboard_box_216_324x244",
    "sizes/cmos_noise_green_notebook_162",
];

/// A golden image and its reference descriptors.
pub fn load(image: &str) -> (RgbImage, serde_json::Value) {
    let img =
        RgbImage::open(std::path::Path::new(&format!("{DIR}{image}.png"))).expect("golden image");
    let json = std::fs::read_to_string(format!("{DIR}{image}.json")).expect("golden json");
    (
        img,
        serde_json::from_str(&json).expect("golden json parses"),
    )
}

/// A file of the golden directory as text (`distances.csv`, `tables/...`).
pub fn read(rel: &str) -> String {
    std::fs::read_to_string(format!("{DIR}{rel}")).expect("golden file")
}
