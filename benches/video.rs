//! Criterion benchmarks of video decoding at the robot's frame size (320x240): one Y4M frame
//! converted from 4:2:0 and 4:4:4 planes (the presence pipeline's budget is 2.5 ms per frame
//! for everything, so decoding should stay well under 0.3 ms), and one MJPEG frame decoded.

use criterion::{criterion_group, criterion_main, Criterion};
use odbot::video::mjpeg;
use odbot::video::y4m::{ColorRange, Y4mHeader, YuvToRgb};
use std::hint::black_box;

fn planes(header: &Y4mHeader) -> Vec<u8> {
    (0..header.frame_len())
        .map(|i| (i * 7 % 219 + 16) as u8)
        .collect()
}

fn bench_y4m(c: &mut Criterion) {
    let convert = YuvToRgb::new(ColorRange::Limited);
    for chroma in ["420jpeg", "444"] {
        let line = format!("YUV4MPEG2 W320 H240 F30:1 C{chroma}");
        let header = Y4mHeader::parse(line.as_bytes()).expect("valid header");
        let data = planes(&header);
        c.bench_function(&format!("y4m_{chroma}_320x240"), |b| {
            b.iter(|| convert.decode(&header, black_box(&data)).expect("frame"))
        });
    }
}

fn bench_mjpeg(c: &mut Criterion) {
    let img = odbot::vision::RgbImage::from_fn(320, 240, |x, y| {
        [(x % 256) as u8, (y % 256) as u8, ((x * y) % 256) as u8]
    });
    let mut jpeg = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, 85)
        .encode(img.data(), 320, 240, image::ExtendedColorType::Rgb8)
        .expect("encode");
    let mut scratch = Vec::new();
    c.bench_function("mjpeg_320x240", |b| {
        b.iter(|| {
            mjpeg::decode_frame(
                black_box(&jpeg),
                None,
                &mut scratch,
                odbot::video::SizeCap::FILE,
            )
            .expect("frame")
        })
    });
}

criterion_group!(benches, bench_y4m, bench_mjpeg);
criterion_main!(benches);
