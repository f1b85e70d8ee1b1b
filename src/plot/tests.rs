//! Tests of the whole plotting path (model -> layout -> SVG/PNG), plus the `#[ignore]`d
//! example renderings used to eyeball the design (`cargo test --lib plot::tests::examples
//! -- --ignored` writes them under `out/plot-examples/`, which git ignores).

use super::*;

/// A rough XML check: tags balance, attributes are quoted, no raw `<` or `&` in text.
/// Returns the element names in document order and the text contents.
fn parse_xml(doc: &str) -> Result<(Vec<String>, Vec<String>), String> {
    let mut stack: Vec<String> = Vec::new();
    let mut names = Vec::new();
    let mut texts = Vec::new();
    let mut rest = doc;
    while let Some(lt) = rest.find('<') {
        let text = &rest[..lt];
        check_text(text)?;
        if !text.trim().is_empty() {
            texts.push(text.to_string());
        }
        let gt = rest[lt..].find('>').ok_or("unterminated tag")? + lt;
        let tag = &rest[lt + 1..gt];
        rest = &rest[gt + 1..];
        if tag.starts_with('?') {
            continue;
        }
        if let Some(name) = tag.strip_prefix('/') {
            let open = stack.pop().ok_or(format!("stray </{name}>"))?;
            if open != name.trim() {
                return Err(format!("<{open}> closed by </{name}>"));
            }
            continue;
        }
        let self_closing = tag.ends_with('/');
        let body = tag.trim_end_matches('/');
        let name = body
            .split_whitespace()
            .next()
            .ok_or("empty tag")?
            .to_string();
        check_attrs(&body[name.len()..])?;
        names.push(name.clone());
        if !self_closing {
            stack.push(name);
        }
    }
    check_text(rest)?;
    if !stack.is_empty() {
        return Err(format!("unclosed {stack:?}"));
    }
    Ok((names, texts))
}

fn check_text(text: &str) -> Result<(), String> {
    let mut rest = text;
    while let Some(amp) = rest.find('&') {
        let semi = rest[amp..].find(';').ok_or("bare &")? + amp;
        let entity = &rest[amp + 1..semi];
        if !["amp", "lt", "gt", "quot", "apos"].contains(&entity) {
            return Err(format!("unknown entity &{entity};"));
        }
        rest = &rest[semi + 1..];
    }
    Ok(())
}

fn check_attrs(mut s: &str) -> Result<(), String> {
    loop {
        s = s.trim_start();
        if s.is_empty() {
            return Ok(());
        }
        let eq = s.find('=').ok_or(format!("attribute without value: {s}"))?;
        let name = &s[..eq];
        if name.is_empty() || name.contains(char::is_whitespace) {
            return Err(format!("bad attribute name {name:?}"));
        }
        let after = &s[eq + 1..];
        if !after.starts_with('"') {
            return Err(format!("unquoted attribute {name}"));
        }
        let close = after[1..].find('"').ok_or("unterminated attribute")? + 1;
        let value = &after[1..close];
        if value.contains('<') {
            return Err(format!("raw < in attribute {name}"));
        }
        check_text(value)?;
        s = &after[close + 1..];
    }
}

fn unit_panel() -> Panel {
    Panel::new().x_range(0.0, 1.0).y_range(0.0, 1.0)
}

fn decode(png: &[u8]) -> image::RgbImage {
    match image::load_from_memory(png) {
        Ok(img) => img.to_rgb8(),
        Err(e) => panic!("PNG does not decode: {e}"),
    }
}

fn is_red(p: [u8; 3]) -> bool {
    p[0] > 200 && p[1] < 80 && p[2] < 80
}

#[test]
fn svg_is_well_formed_and_names_every_series() {
    let fig = Figure::new(700, 500)
        .title("Features & <presence>")
        .panel(
            Panel::new()
                .title("five \"features\"")
                .x_label("frame")
                .y_label("value")
                .series(Series::line_y("F1 <mean>", &[0.1, 0.4, 0.3]))
                .series(Series::points(
                    "turns",
                    [(0.0, 0.2), (2.0, 0.5)],
                    Marker::Square,
                ))
                .series(Series::hline("threshold 0.55", 0.55).dash(Dash::Dashed)),
        )
        .panel(Panel::new().series(Series::discs("obstacle", [(1.0, 1.0, 0.3)])));
    let svg = fig.to_svg().unwrap();
    let (names, texts) = parse_xml(&svg).unwrap_or_else(|e| panic!("{e}\n{svg}"));
    assert_eq!(names.first().map(String::as_str), Some("svg"));
    for label in ["F1 &lt;mean&gt;", "turns", "threshold 0.55", "obstacle"] {
        assert!(texts.iter().any(|t| t == label), "label {label} missing");
    }
    assert!(texts.iter().any(|t| t == "Features &amp; &lt;presence&gt;"));
    assert!(names.iter().any(|n| n == "polyline"));
    assert!(names.iter().any(|n| n == "ellipse"));
    assert!(svg.contains("stroke-dasharray"));
}

#[test]
fn png_decodes_at_the_requested_size() {
    let fig = Figure::new(321, 207)
        .panel(unit_panel().series(Series::line("a", [(0.0, 0.0), (1.0, 1.0)])));
    let img = decode(&fig.to_png().unwrap());
    assert_eq!((img.width(), img.height()), (321, 207));
    // The corner is background white.
    assert_eq!(img.get_pixel(0, 0).0, [255, 255, 255]);
}

#[test]
fn horizontal_line_lands_on_the_expected_row() {
    let fig = Figure::new(400, 300).panel(
        unit_panel().legend(LegendPos::Hidden).series(
            Series::line("half", [(0.0, 0.5), (1.0, 0.5)])
                .color(Color::rgb(255, 0, 0))
                .width(2.0),
        ),
    );
    let area = fig.plot_areas().unwrap()[0];
    let (_, py) = area.to_px(0.5, 0.5);
    assert!((py - (area.top + area.height / 2.0)).abs() < 1e-9);
    let img = fig.render().unwrap();
    let x = (area.left + area.width * 0.3) as usize;
    let red_rows: Vec<usize> = (0..img.height())
        .filter(|&y| is_red(img.pixel(x, y)))
        .collect();
    assert!(!red_rows.is_empty(), "line not drawn");
    for &y in &red_rows {
        assert!((y as f64 + 0.5 - py).abs() <= 1.0, "row {y} far from {py}");
    }
    // Nothing red outside a band around the line.
    let far = (py - 10.0) as usize;
    assert!(!is_red(img.pixel(x, far)));
}

#[test]
fn vertical_line_and_disc_in_data_units() {
    let fig = Figure::new(400, 400).panel(
        unit_panel()
            .legend(LegendPos::Hidden)
            .series(
                Series::vline("", 0.25)
                    .color(Color::rgb(255, 0, 0))
                    .width(2.0),
            )
            .series(
                Series::discs("", [(0.75, 0.5, 0.1)])
                    .color(Color::rgb(0, 0, 255))
                    .fill_alpha(1.0),
            ),
    );
    let area = fig.plot_areas().unwrap()[0];
    let img = fig.render().unwrap();
    let (vx, vy) = area.to_px(0.25, 0.6);
    assert!(is_red(img.pixel(vx as usize, vy as usize)));
    let (cx, cy) = area.to_px(0.75, 0.5);
    assert_eq!(img.pixel(cx as usize, cy as usize), [0, 0, 255]);
    let r_px = 0.1 * area.width;
    let outside = img.pixel((cx + r_px + 4.0) as usize, cy as usize);
    assert_ne!(outside, [0, 0, 255]);
}

#[test]
fn text_renders_ink() {
    let blank = Figure::new(200, 120).panel(Panel::new().legend(LegendPos::Hidden));
    let titled = Figure::new(200, 120)
        .title("Hello")
        .panel(Panel::new().legend(LegendPos::Hidden));
    let (a, b) = (blank.render().unwrap(), titled.render().unwrap());
    let dark = |img: &RgbImage, x: usize, y: usize| img.pixel(x, y)[0] < 128;
    // The title is drawn at scale 2 (font scale 1 + 1), cap top at y = 8, centred.
    let rows = 6..8 + font::text_height(2).ceil() as usize;
    let cols: Vec<usize> = (0..b.width())
        .filter(|&x| rows.clone().any(|y| dark(&b, x, y)))
        .collect();
    assert!(!cols.is_empty(), "title left no ink");
    let (lo, hi) = (cols[0], cols[cols.len() - 1]);
    // The ink fills the five advances but for the side bearings, centred on the canvas.
    let want = font::text_width("Hello", 2);
    let span = (hi - lo + 1) as f64;
    assert!(
        span <= want + 1.0 && span >= want - font::advance(2),
        "ink spans {lo}..={hi}, box {want}"
    );
    assert!(
        (98..=102).contains(&((lo + hi) / 2)),
        "not centred: {lo}..={hi}"
    );
    // Anti-aliased: the glyph edges are shades between paper and ink, not just the two.
    let inked: Vec<u8> = rows
        .flat_map(|y| (lo..=hi).map(move |x| (x, y)))
        .map(|(x, y)| b.pixel(x, y)[0])
        .filter(|&v| v < 250)
        .collect();
    let shades = inked.iter().filter(|&&v| (70..230).contains(&v)).count();
    assert!(
        shades * 5 >= inked.len(),
        "{shades} of {} inked pixels are edge shades",
        inked.len()
    );
    // Above the title, and in the blank figure's same rows, nothing is drawn.
    let ink_rows = |img: &RgbImage, rows: std::ops::Range<usize>| {
        rows.flat_map(|y| (0..img.width()).map(move |x| (x, y)))
            .filter(|&(x, y)| dark(img, x, y))
            .count()
    };
    assert_eq!(ink_rows(&b, 0..8), 0);
    assert_eq!(ink_rows(&a, 0..8), 0);
}

#[test]
fn non_finite_points_are_gaps_not_panics() {
    let ys = [
        0.1,
        0.2,
        f64::NAN,
        0.4,
        f64::INFINITY,
        0.6,
        f64::NEG_INFINITY,
        0.8,
    ];
    let fig =
        Figure::new(300, 200).panel(Panel::new().series(Series::line_y("gappy", &ys)).series(
            Series::points(
                "p",
                [(f64::NAN, 1.0), (1.0, f64::INFINITY), (2.0, 0.5)],
                Marker::Cross,
            ),
        ));
    let area = fig.plot_areas().unwrap()[0];
    // Auto range covers the finite values only.
    assert!(area.y_range.0 <= 0.1 && area.y_range.1 >= 0.8 && area.y_range.1 < 10.0);
    let svg = fig.to_svg().unwrap();
    assert!(!svg.contains("NaN") && !svg.contains("inf"));
    parse_xml(&svg).unwrap();
    fig.to_png().unwrap();
    // Far-out finite values against a fixed range are clipped, not drawn at huge coordinates.
    let far = Figure::new(300, 200)
        .panel(unit_panel().series(Series::line("far", [(0.0, -1e300), (1.0, 1e300)])));
    far.to_png().unwrap();
    assert!(!far.to_svg().unwrap().contains("e+"));
}

#[test]
fn empty_series_and_panels_say_no_data() {
    let fig = Figure::new(300, 400)
        .panel(Panel::new().title("empty"))
        .panel(Panel::new().series(Series::line("nothing", Vec::new())))
        .panel(Panel::new().series(Series::line_y("all nan", &[f64::NAN, f64::NAN])));
    let svg = fig.to_svg().unwrap();
    assert_eq!(svg.matches(">no data<").count(), 3);
    fig.to_png().unwrap();
    // A figure without panels still draws one empty frame.
    let none = Figure::new(200, 150);
    assert!(none.to_svg().unwrap().contains(">no data<"));
    let img = none.render().unwrap();
    assert_eq!((img.width(), img.height()), (200, 150));
}

#[test]
fn bad_inputs_are_typed_errors() {
    let bad_range = Figure::new(300, 200).panel(Panel::new().x_range(1.0, 1.0));
    assert!(matches!(
        bad_range.to_svg(),
        Err(PlotError::InvalidRange {
            panel: 0,
            axis: 'x',
            ..
        })
    ));
    let nan_range = Figure::new(300, 200).panel(Panel::new().y_range(0.0, f64::NAN));
    assert!(matches!(
        nan_range.render(),
        Err(PlotError::InvalidRange { axis: 'y', .. })
    ));
    assert!(matches!(
        Figure::new(10, 10).to_png(),
        Err(PlotError::BadSize { .. })
    ));
    let crowded = (0..40).fold(Figure::new(200, 100), |f, _| f.panel(Panel::new()));
    assert!(matches!(
        crowded.to_svg(),
        Err(PlotError::TooSmall { panels: 40, .. })
    ));
    let err = Figure::new(200, 100).save("plot.jpg").unwrap_err();
    assert!(matches!(&err, PlotError::UnknownFormat { path } if path == "plot.jpg"));
    assert!(err.to_string().contains("plot.jpg"));
    assert!(matches!(
        Format::from_path(Path::new("noext")),
        Err(PlotError::UnknownFormat { .. })
    ));
    assert_eq!(Format::from_path(Path::new("A.SVG")).unwrap(), Format::Svg);
}

#[test]
fn save_writes_both_formats() {
    let dir = std::env::temp_dir().join(format!("odbot-plot-test-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let fig =
        Figure::new(240, 160).panel(Panel::new().series(Series::line_y("y", &[1.0, 3.0, 2.0])));
    fig.save(dir.join("f.svg")).unwrap();
    fig.save(dir.join("f.png")).unwrap();
    let svg = std::fs::read_to_string(dir.join("f.svg")).unwrap();
    assert!(svg.starts_with("<?xml"));
    let png = std::fs::read(dir.join("f.png")).unwrap();
    assert_eq!(decode(&png).dimensions(), (240, 160));
    let missing = fig.save(dir.join("no/such/dir/f.png"));
    assert!(matches!(missing, Err(PlotError::Io { .. })));
    let _ = std::fs::remove_dir_all(&dir);
}

/// The `(x, y)` pixels of `img` where `pick` holds.
fn pixels_where(img: &RgbImage, pick: impl Fn([u8; 3]) -> bool) -> Vec<(usize, usize)> {
    (0..img.height())
        .flat_map(|y| (0..img.width()).map(move |x| (x, y)))
        .filter(|&(x, y)| pick(img.pixel(x, y)))
        .collect()
}

/// Value of attribute `name` in one SVG element line.
fn svg_attr(line: &str, name: &str) -> Option<String> {
    let key = format!(" {name}=\"");
    let start = line.find(&key)? + key.len();
    Some(line[start..].split('"').next()?.to_string())
}

fn svg_num(line: &str, name: &str) -> f64 {
    svg_attr(line, name)
        .and_then(|v| v.parse().ok())
        .unwrap_or(f64::NAN)
}

/// Sum of the segment lengths of the SVG polylines stroked in `color`, as (along x, along y).
fn svg_polyline_extent(svg: &str, color: Color) -> (f64, f64) {
    let (mut ex, mut ey) = (0.0, 0.0);
    for line in svg.lines().filter(|l| l.starts_with("<polyline")) {
        if svg_attr(line, "stroke").as_deref() != Some(color.hex().as_str()) {
            continue;
        }
        let pts: Vec<(f64, f64)> = svg_attr(line, "points")
            .unwrap_or_default()
            .split_whitespace()
            .filter_map(|p| {
                let (x, y) = p.split_once(',')?;
                Some((x.parse().ok()?, y.parse().ok()?))
            })
            .collect();
        for w in pts.windows(2) {
            ex += (w[1].0 - w[0].0).abs();
            ey += (w[1].1 - w[0].1).abs();
        }
    }
    (ex, ey)
}

#[test]
fn equal_aspect_map_has_square_metres() {
    // Table 6's layout: a wide map over a presence panel, legends outside on the right.
    let (red, blue) = (Color::rgb(255, 0, 0), Color::rgb(0, 0, 255));
    let map = Panel::new()
        .title("Routes (top view, metres; x east, y north)")
        .x_label("x (m)")
        .y_label("y (m)")
        .equal_aspect(true)
        .legend(LegendPos::OutsideRight)
        .height_weight(1.6)
        .series(Series::line("route", [(0.0, 0.0), (7.7, 1.5), (8.0, 1.6)]))
        .series(Series::discs("obstacle", [(5.0, 2.15, 0.3)]))
        // Two metres east and two metres north, drawn in their own colours to be measured.
        .series(
            Series::line("east", [(1.0, -0.5), (3.0, -0.5)])
                .color(red)
                .no_legend(),
        )
        .series(
            Series::line("north", [(6.5, -0.9), (6.5, 1.1)])
                .color(blue)
                .no_legend(),
        );
    let fig = Figure::new(1000, 900)
        .title("odbot simulate: table6")
        .panel(map)
        .panel(
            Panel::new()
                .legend(LegendPos::OutsideRight)
                .series(Series::line_y("presence", &[0.2, 0.6, 0.1])),
        );
    let a = fig.plot_areas().unwrap()[0];
    let sx = a.width / (a.x_range.1 - a.x_range.0);
    let sy = a.height / (a.y_range.1 - a.y_range.0);
    assert!((sx - sy).abs() / sx < 1e-9, "{sx} vs {sy}");
    // The data still fits.
    assert!(a.x_range.0 <= 0.0 && a.x_range.1 >= 8.0);
    assert!(a.y_range.0 < -0.9 && a.y_range.1 > 2.45);

    // In the PNG: the red line's ink is as wide as the blue line's is tall (both 2 m plus
    // the round caps), and that is two metres of the layout's scale.
    let img = fig.render().unwrap();
    let extent = |pick: fn([u8; 3]) -> bool| {
        let px = pixels_where(&img, pick);
        let (xs, ys): (Vec<usize>, Vec<usize>) = px.into_iter().unzip();
        let span = |v: &[usize]| v.iter().max().unwrap_or(&0) - v.iter().min().unwrap_or(&0);
        (span(&xs) as f64, span(&ys) as f64)
    };
    let (east_w, east_h) = extent(|p| p[0] > 200 && p[1] < 100 && p[2] < 100);
    let (north_w, north_h) = extent(|p| p[2] > 200 && p[0] < 100 && p[1] < 100);
    assert!(east_h < 4.0 && north_w < 4.0, "lines are not thin");
    assert!(
        (east_w - north_h).abs() <= 1.0,
        "2 m east is {east_w} px, 2 m north {north_h} px"
    );
    assert!((east_w - 2.0 * sx).abs() <= 2.5, "{east_w} vs {}", 2.0 * sx);

    // In the SVG: the same two lines are equally long in user units.
    let svg = fig.to_svg().unwrap();
    let (ex, ey) = svg_polyline_extent(&svg, red);
    let (nx, ny) = svg_polyline_extent(&svg, blue);
    assert!(ey < 1e-9 && nx < 1e-9, "{ey} {nx}");
    assert!(
        (ex - ny).abs() < 0.02 && (ex - 2.0 * sx).abs() < 0.02,
        "{ex} vs {ny}"
    );
    // A disc is round in pixels: as wide as tall.
    let disc = svg
        .lines()
        .find(|l| l.starts_with("<ellipse"))
        .unwrap_or_default();
    let (rx, ry) = (svg_num(disc, "rx"), svg_num(disc, "ry"));
    assert!(
        (rx - ry).abs() < 0.02 && (rx - 0.3 * sx).abs() < 0.02,
        "{disc}"
    );
}

/// The ink box of each `<text>` of an SVG from its attributes, as (text, x0, y0, x1, y1).
fn svg_text_boxes(svg: &str) -> Vec<(String, f64, f64, f64, f64)> {
    let m = font::metrics();
    svg.lines()
        .filter(|l| l.starts_with("<text"))
        .map(|l| {
            let content =
                l[l.find('>').unwrap_or(0) + 1..l.rfind("</text>").unwrap_or(l.len())].to_string();
            let (x, y, size) = (svg_num(l, "x"), svg_num(l, "y"), svg_num(l, "font-size"));
            let len = content.chars().count() as f64 * m.advance * size;
            let x0 = match svg_attr(l, "text-anchor").as_deref() {
                Some("middle") => x - len / 2.0,
                Some("end") => x - len,
                _ => x,
            };
            let (top, bottom) = (y - (m.cap + m.overshoot) * size, y + m.descent * size);
            if l.contains("rotate(-90") {
                // A quarter turn counter-clockwise about (x, y') where the anchor was.
                let cy = svg_attr(l, "transform")
                    .and_then(|t| {
                        t.split_whitespace()
                            .nth(2)
                            .map(|v| v.trim_end_matches(')').to_string())
                    })
                    .and_then(|v| v.parse::<f64>().ok())
                    .unwrap_or(f64::NAN);
                (
                    content,
                    x + (top - cy),
                    cy - len / 2.0,
                    x + (bottom - cy),
                    cy + len / 2.0,
                )
            } else {
                (content, x0, top, x0 + len, bottom)
            }
        })
        .collect()
}

#[test]
fn long_titles_and_labels_stay_inside_the_canvas() {
    // Table 6's map title, which the 5x7 renderer cut off at the left edge.
    let title = "Routes (top view, metres; x east, y north)";
    let fig = |width: u32, height: u32| {
        Figure::new(width, height)
            .title("A figure title that is long as well")
            .panel(
                Panel::new()
                    .title(title)
                    .x_label("x east of the start in metres (m)")
                    .y_label("y north of the start in metres, measured by GPS (m)")
                    .equal_aspect(true)
                    .legend(LegendPos::OutsideRight)
                    .series(Series::line("route (vision)", [(0.0, 0.0), (8.0, 1.6)]))
                    .series(Series::discs("obstacles", [(5.0, 2.15, 0.3)])),
            )
            .panel(Panel::new().series(Series::line_y("presence", &[0.2, 0.6])))
    };
    // Wide enough for the title at its size; only at the labels' size; not even at that.
    for (w, h) in [(1000, 900), (460, 300), (256, 500)] {
        let fig = fig(w, h);
        let (w, h) = (f64::from(w), f64::from(h));
        let scene = scene::build(&fig).unwrap();
        let mut texts = 0;
        for p in &scene.prims {
            if let Some(b) = scene::text_bounds(p) {
                texts += 1;
                assert!(
                    b.x >= 0.0 && b.y >= 0.0 && b.x + b.w <= w && b.y + b.h <= h,
                    "{w}x{h}: {p:?} at {b:?} is cut off"
                );
            }
        }
        assert!(texts > 10);
        // The panel title is all there (smaller if need be: down to the tick labels' size),
        // or visibly shortened when even that is wider than the canvas.
        let shown = scene.prims.iter().find_map(|p| match p {
            scene::Prim::Text { text, scale, .. } if text.starts_with("Routes") => {
                Some((text.clone(), *scale))
            }
            _ => None,
        });
        let (shown, scale) = shown.unwrap_or_default();
        let (label_scale, title_scale) = (fig.font_scale, fig.font_scale + 1);
        let margin = 4.0 * f64::from(label_scale);
        let room = w - 2.0 * margin;
        if font::text_width(title, title_scale) <= room {
            assert_eq!((shown.as_str(), scale), (title, title_scale));
        } else if font::text_width(title, label_scale) <= room {
            assert_eq!((shown.as_str(), scale), (title, label_scale));
        } else {
            assert!(
                shown.ends_with('\u{2026}') && shown.len() > 10,
                "{w}: {shown:?}"
            );
            assert!(font::text_width(&shown, scale) <= room);
        }

        // The SVG places the same boxes.
        let svg = fig.to_svg().unwrap();
        let boxes = svg_text_boxes(&svg);
        assert_eq!(boxes.len(), texts);
        for (text, x0, y0, x1, y1) in boxes {
            assert!(
                x0 >= -0.01 && y0 >= -0.01 && x1 <= w + 0.01 && y1 <= h + 0.01,
                "{w}x{h}: SVG text {text:?} at ({x0}, {y0})-({x1}, {y1}) is cut off"
            );
        }

        // In the PNG no ink touches the canvas edge.
        let img = fig.render().unwrap();
        let edge = pixels_where(&img, |p| p[0] < 200);
        let touching: Vec<_> = edge
            .iter()
            .filter(|&&(x, y)| x < 2 || y < 2 || x as f64 >= w - 2.0 || y as f64 >= h - 2.0)
            .collect();
        assert!(touching.is_empty(), "{w}x{h}: ink at the edge {touching:?}");
    }
}

#[test]
fn auto_legend_avoids_data() {
    // Data fills the top right; the legend must go elsewhere.
    let pts: Vec<(f64, f64)> = (0..50)
        .map(|i| (0.5 + i as f64 / 100.0, 0.6 + i as f64 / 125.0))
        .collect();
    let fig = Figure::new(500, 400).panel(unit_panel().series(Series::points(
        "cloud",
        pts.clone(),
        Marker::Circle,
    )));
    let scene = scene::build(&fig).unwrap();
    let area = scene.areas[0];
    let legend_box = scene.prims.iter().rev().find_map(|p| match p {
        scene::Prim::Rect {
            rect,
            stroke: Some((c, _)),
            ..
        } if *c == Color::LIGHT_GRAY => Some(*rect),
        _ => None,
    });
    let b = legend_box.unwrap_or_else(|| panic!("no legend"));
    for &(x, y) in &pts {
        let (px, py) = area.to_px(x, y);
        let inside = px >= b.x && px <= b.x + b.w && py >= b.y && py <= b.y + b.h;
        assert!(!inside, "legend covers ({x}, {y})");
    }
}

// ---------------------------------------------------------------------------------------
// Example figures to look at (not committed): the thesis-style feature plot and a map.

fn smooth(xs: &[f64], k: usize) -> Vec<f64> {
    (0..xs.len())
        .map(|i| {
            let lo = i.saturating_sub(k);
            let hi = (i + k + 1).min(xs.len());
            xs[lo..hi].iter().sum::<f64>() / (hi - lo) as f64
        })
        .collect()
}

fn example_features() -> Figure {
    let n = 153;
    let mut rng = crate::rng::Rng::new(7);
    let names = [
        "F1 dominant colour",
        "F2 colour layout",
        "F3 edge histogram",
        "F4 texture",
        "F5 region contrast",
    ];
    let raw: Vec<Vec<f64>> = (0..5)
        .map(|k| {
            (0..n)
                .map(|i| {
                    let t = i as f64 / n as f64;
                    let base = 0.5
                        + 0.3
                            * (std::f64::consts::TAU * t * (1.0 + k as f64 * 0.4) + k as f64).sin();
                    let bump = if (60..100).contains(&i) {
                        0.15 * (k as f64 - 2.0) / 2.0
                    } else {
                        0.0
                    };
                    (base + bump + 0.08 * (rng.next_f64() - 0.5)).clamp(0.0, 1.0)
                })
                .collect()
        })
        .collect();
    let mut p1 = Panel::new()
        .title("Features")
        .x_label("frame")
        .y_label("value");
    let mut p2 = Panel::new()
        .title("Smoothed features")
        .x_label("frame")
        .y_label("value");
    for (k, ys) in raw.iter().enumerate() {
        p1.push(Series::line_y(names[k], ys).width(1.25));
        p2.push(Series::line_y(names[k], &smooth(ys, 5)).width(1.75));
    }
    let desired: Vec<f64> = (0..n)
        .map(|i| if (58..104).contains(&i) { 1.0 } else { 0.0 })
        .collect();
    let presence: Vec<f64> = smooth(
        &(0..n)
            .map(|i| {
                let d = desired[i] * 0.85 + 0.1;
                (d + 0.2 * (rng.next_f64() - 0.5)).clamp(0.0, 1.0)
            })
            .collect::<Vec<_>>(),
        3,
    );
    let mut presence_with_gap = presence.clone();
    presence_with_gap[120] = f64::NAN;
    let p3 = Panel::new()
        .title("Obstacle presence")
        .x_label("frame")
        .y_label("presence")
        .y_range(0.0, 1.05)
        .series(Series::line_y("presence", &presence_with_gap).width(2.0))
        .series(
            Series::line_y("desired", &desired)
                .dash(Dash::Dashed)
                .color(Color::palette(3)),
        )
        .series(Series::hline("threshold 0.55", 0.55).dash(Dash::Dashed));
    Figure::new(1000, 1100)
        .title("Video C: features and obstacle presence")
        .panel(p1)
        .panel(p2)
        .panel(p3)
}

fn example_map() -> Figure {
    // A swerves left of (above) the obstacle, B right of (below) it.
    let route_a = [
        (0.0, 0.0),
        (3.0, 1.2),
        (4.3, 2.3),
        (5.0, 2.85),
        (6.2, 3.1),
        (10.0, 3.0),
    ];
    let route_b = [
        (0.0, 0.0),
        (4.2, 1.4),
        (5.2, 1.55),
        (6.0, 2.2),
        (7.0, 3.0),
        (10.0, 3.0),
    ];
    Figure::new(1000, 560).panel(
        Panel::new()
            .title("Routes around obstacle (top view)")
            .x_label("x (m)")
            .y_label("y (m)")
            .equal_aspect(true)
            .series(
                Series::discs("obstacle r = 0.3 m", [(5.0, 2.15, 0.3)]).color(Color::palette(3)),
            )
            .series(
                Series::line("route A (vision)", route_a)
                    .width(2.0)
                    .color(Color::palette(0)),
            )
            .series(
                Series::line("route B (planned)", route_b)
                    .width(2.0)
                    .dash(Dash::Dashed)
                    .color(Color::palette(1)),
            )
            .series(
                Series::points(
                    "turning points",
                    route_a[1..5].iter().copied(),
                    Marker::Circle,
                )
                .color(Color::palette(0))
                .marker_size(9.0),
            )
            .series(
                Series::points("target", [(10.0, 3.0)], Marker::Cross)
                    .color(Color::BLACK)
                    .marker_size(14.0)
                    .width(2.5),
            ),
    )
}

#[test]
#[ignore = "writes example pictures to out/plot-examples for a person to look at"]
fn examples() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("out/plot-examples");
    std::fs::create_dir_all(&dir).unwrap();
    for (name, fig) in [("features", example_features()), ("map", example_map())] {
        fig.save(dir.join(format!("{name}.png"))).unwrap();
        fig.save(dir.join(format!("{name}.svg"))).unwrap();
        let small = Figure {
            width: 640,
            height: fig.height * 640 / fig.width,
            font_scale: 1,
            ..fig
        };
        small.save(dir.join(format!("{name}-small.png"))).unwrap();
    }
}
