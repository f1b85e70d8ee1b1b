//! The descriptor-contribution study (thesis sections 10.3.6 and 10.3.8, figures 85-91 and
//! 100-106): the trained network fed with groups of its inputs zeroed, every combination of
//! the colour, texture and edge groups (the thesis showed edge, colour and texture alone and
//! the three pairs; all and none complete the eight), with MSE and trend measures on every
//! video; and the colour group computed from SCD instead of DCD as a network trained on its
//! own (section 5.4.1.6 and future work item 1), against the DCD network of the same recipe.

use super::data::{Role, VideoSets, VIDEOS};
use super::doc::{num, sci, Doc};
use super::presence::{presence_on, trend_headers, trend_row, two_networks_figure, VideoPresence};
use super::training::TrainingStudy;
use super::trend::Trend;
use super::ReportError;
use crate::perception::mlp::{DescriptorGroup, InputMask, PresenceNet};
use crate::plot::{Color, Figure, LegendPos, Marker, Panel, Series};
use std::path::Path;

/// The three groups in the thesis' order of discussion.
pub const GROUPS: [DescriptorGroup; 3] = [
    DescriptorGroup::Color,
    DescriptorGroup::Texture,
    DescriptorGroup::Edge,
];

/// Every subset of [`GROUPS`] to zero, by bit mask (bit 0 colour, 1 texture, 2 edge): from
/// none zeroed (the full network) to all zeroed, 8 in all.
pub fn combinations() -> Vec<Vec<DescriptorGroup>> {
    (0..1usize << GROUPS.len())
        .map(|bits| {
            GROUPS
                .iter()
                .enumerate()
                .filter(|(i, _)| bits & (1 << i) != 0)
                .map(|(_, g)| *g)
                .collect()
        })
        .collect()
}

/// The groups a combination keeps, as the thesis names its figures ("edge and color").
pub fn kept_label(zeroed: &[DescriptorGroup]) -> String {
    let kept: Vec<&str> = GROUPS
        .iter()
        .filter(|g| !zeroed.contains(g))
        .map(|g| g.name())
        .collect();
    if kept.is_empty() {
        "none (all zeroed)".to_string()
    } else {
        kept.join(" + ")
    }
}

/// The thesis' figures for a combination of kept groups (video N; video V), and its finding.
fn thesis_reference(zeroed: &[DescriptorGroup]) -> (&'static str, &'static str) {
    use DescriptorGroup::*;
    let keeps = |g| !zeroed.contains(&g);
    match (keeps(Color), keeps(Texture), keeps(Edge)) {
        (true, true, true) => ("figures 84, 99", "full vector"),
        (false, false, true) => ("figures 85, 100", "edge alone still close to desired"),
        (true, false, false) => ("figures 86, 101", "colour alone not enough"),
        (false, true, false) => ("figures 87, 102", "texture alone not enough"),
        (true, false, true) => ("figures 88, 104", "edge + colour very near the full output"),
        (false, true, true) => ("figures 89, 105", "rough, close to edge alone"),
        (true, true, false) => ("figures 90, 103", "without edge not enough"),
        (false, false, false) => ("-", "not in the thesis"),
    }
}

/// One combination's results.
pub struct Combination {
    pub zeroed: Vec<DescriptorGroup>,
    pub per_video: Vec<VideoPresence>,
    pub validation: Trend,
}

/// Runs every combination on `net`.
pub fn run(net: &PresenceNet, sets: &VideoSets) -> Vec<Combination> {
    combinations()
        .into_iter()
        .map(|zeroed| {
            let mut masked = net.clone();
            masked.mask = InputMask::from_groups(&zeroed);
            let (per_video, validation) = presence_on(&masked, sets);
            Combination {
                zeroed,
                per_video,
                validation,
            }
        })
        .collect()
}

/// Index of a test video in [`VIDEOS`].
fn video_index(label: &str) -> usize {
    VIDEOS.iter().position(|v| v.label == label).unwrap_or(0)
}

/// Writes the ablation section.
pub fn write(doc: &mut Doc, dir: &Path, combos: &[Combination]) -> Result<(), ReportError> {
    doc.h2("Descriptor contributions (thesis sections 10.3.6 and 10.3.8)");
    doc.p(
        "The selected network with the inputs of the zeroed groups set to 0 after scaling \
         (`odbot presence --zero`), as the thesis fed its trained network \"giving the missing \
         vector elements as zeros\". The thesis ran this on its real videos N and V (not \
         available); here on C, D, E and r1-r3. The thesis reports figures, not numbers; its \
         conclusion (sections 10.3.6.2, 10.3.8.2, chapter 11 item 2): edge carries the \
         estimate, colour brings it closer, texture (HTD) adds little either way.",
    );
    let (c, d, e) = (video_index("C"), video_index("D"), video_index("E"));
    let rows = combos
        .iter()
        .map(|k| {
            let (fig, finding) = thesis_reference(&k.zeroed);
            vec![
                kept_label(&k.zeroed),
                num(k.per_video[c].trend.mse, 4),
                num(k.per_video[d].trend.mse, 4),
                num(k.per_video[e].trend.mse, 4),
                num(k.validation.mse, 4),
                num(k.per_video[e].trend.slope_similarity, 3),
                num(k.validation.slope_similarity, 3),
                num(k.validation.correlation, 3),
                format!("{fig}: {finding}"),
            ]
        })
        .collect();
    doc.table(
        &[
            "groups kept",
            "MSE C",
            "MSE D",
            "MSE E",
            "MSE r1-r3",
            "slope sim. E",
            "slope sim. r1-r3",
            "correlation r1-r3",
            "thesis (videos N, V)",
        ],
        rows,
    );
    // MSE by combination, one line per video.
    let mut mse = Panel::new()
        .title("MSE by groups kept (x: 0 = all, then colour, texture, edge zeroed in turn...)")
        .x_label("combination (see table order)")
        .y_label("MSE")
        .legend(LegendPos::OutsideRight);
    for (vi, v) in VIDEOS.iter().enumerate() {
        if v.role == Role::Validation {
            continue;
        }
        mse = mse.series(
            Series::points(
                &format!("video {}", v.label),
                combos
                    .iter()
                    .enumerate()
                    .map(|(i, k)| (i as f64, k.per_video[vi].trend.mse)),
                Marker::Circle,
            )
            .color(Color::palette(vi)),
        );
    }
    mse = mse.series(
        Series::points(
            "r1-r3",
            combos
                .iter()
                .enumerate()
                .map(|(i, k)| (i as f64, k.validation.mse)),
            Marker::Square,
        )
        .color(Color::palette(7)),
    );
    Figure::new(900, 420)
        .title("Ablation: MSE of every combination of zeroed groups")
        .panel(mse)
        .save(dir.join("ablation_mse.png"))?;
    doc.figure(
        "ablation_mse.png",
        "MSE of each combination of kept groups, in the table's order",
    );
    // The comparison of figures 91 and 106: edge, edge + colour, all.
    let pick = |kept: &[DescriptorGroup]| {
        combos.iter().find(|k| {
            GROUPS
                .iter()
                .all(|g| kept.contains(g) != k.zeroed.contains(g))
        })
    };
    let (colour, texture, edge) = (
        DescriptorGroup::Color,
        DescriptorGroup::Texture,
        DescriptorGroup::Edge,
    );
    let shown = [
        (vec![edge], "edge"),
        (vec![edge, colour], "edge + colour"),
        (vec![edge, colour, texture], "edge + colour + texture"),
        (vec![colour, texture], "colour + texture"),
    ];
    let mut fig = Figure::new(1000, 700)
        .title("Edge, edge + colour, all, and without edge (thesis figures 91 and 106)");
    for label in ["E", "r1"] {
        let vi = video_index(label);
        let mut panel = Panel::new()
            .title(&format!("Video {label}"))
            .x_label("frame")
            .y_label("presence")
            .y_range(0.0, 1.05)
            .legend(LegendPos::OutsideRight);
        for (i, (kept, name)) in shown.iter().enumerate() {
            if let Some(k) = pick(kept) {
                panel = panel.series(
                    Series::line_y(name, &k.per_video[vi].presence)
                        .color(Color::palette(i))
                        .width(2.0),
                );
            }
        }
        fig.push(panel);
    }
    fig.save(dir.join("ablation_compare.png"))?;
    doc.figure(
        "ablation_compare.png",
        "Presence from edge alone, edge + colour, all groups and colour + texture, on E and r1 (thesis figures 91, 106)",
    );
    Ok(())
}

/// The SCD variant next to the DCD network of the same recipe and seed.
pub struct ScdStudy {
    pub dcd: TrainingStudy,
    pub scd: TrainingStudy,
    pub dcd_presence: (Vec<VideoPresence>, Trend),
    pub scd_presence: (Vec<VideoPresence>, Trend),
}

/// Writes the SCD section.
pub fn write_scd(doc: &mut Doc, dir: &Path, s: &ScdStudy) -> Result<(), ReportError> {
    doc.h2("SCD in place of DCD (thesis section 5.4.1.6, future work item 1)");
    let (ds, ss) = (s.dcd.selected(), s.scd.selected());
    doc.p(format!(
        "Features 0 and 1 (the colour group) computed from the 256-coefficient Scalable Colour \
         Descriptor (XM L1 matching), centre vs reference centre and centre vs whole frame \
         (feature set `{}`), and a network trained and selected by the same recipe and seed. \
         The thesis chose DCD (5.4.1.6) and left SCD as future work: no thesis number. \
         DCD network 5-{h}-{h}-1 (validation MSE {}, slope similarity {}); SCD network \
         5-{k}-{k}-1 (validation MSE {}, slope similarity {}).",
        s.scd.model.descriptors.feature_set,
        sci(ds.validation_mse),
        num(ds.slope_similarity, 3),
        sci(ss.validation_mse),
        num(ss.slope_similarity, 3),
        h = ds.hidden_neurons,
        k = ss.hidden_neurons,
    ));
    let mut rows = Vec::new();
    for (vi, v) in VIDEOS.iter().enumerate() {
        rows.push(trend_row(
            &format!("{} DCD", v.label),
            s.dcd_presence.0[vi].presence.len(),
            &s.dcd_presence.0[vi].trend,
            "-",
        ));
        rows.push(trend_row(
            &format!("{} SCD", v.label),
            s.scd_presence.0[vi].presence.len(),
            &s.scd_presence.0[vi].trend,
            "-",
        ));
    }
    rows.push(trend_row(
        "r1-r3 DCD",
        s.dcd_presence
            .0
            .iter()
            .zip(VIDEOS)
            .filter(|(_, v)| v.role == Role::Validation)
            .map(|(p, _)| p.presence.len())
            .sum(),
        &s.dcd_presence.1,
        "-",
    ));
    rows.push(trend_row(
        "r1-r3 SCD",
        s.scd_presence
            .0
            .iter()
            .zip(VIDEOS)
            .filter(|(_, v)| v.role == Role::Validation)
            .map(|(p, _)| p.presence.len())
            .sum(),
        &s.scd_presence.1,
        "-",
    ));
    doc.table(&trend_headers("video, colour"), rows);
    two_networks_figure(
        "DCD vs SCD colour features: presence",
        ("DCD network", &s.dcd_presence.0),
        ("SCD network", &s.scd_presence.0),
    )
    .save(dir.join("scd_compare.svg"))?;
    doc.figure(
        "scd_compare.svg",
        "The DCD and SCD networks on video E and r1",
    );
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_combination_of_the_three_groups_comes_once_full_network_first() {
        let combos = combinations();
        assert_eq!(combos.len(), 8);
        assert!(combos[0].is_empty(), "the full network leads the table");
        assert_eq!(combos[7].len(), 3, "all zeroed closes it");
        for (i, a) in combos.iter().enumerate() {
            for b in &combos[i + 1..] {
                let same = a.len() == b.len() && a.iter().all(|g| b.contains(g));
                assert!(!same, "{a:?} twice");
            }
        }
    }

    #[test]
    fn combinations_are_named_by_the_groups_they_keep_as_the_thesis_does() {
        use DescriptorGroup::*;
        assert_eq!(kept_label(&[]), "color + texture + edge");
        assert_eq!(kept_label(&[Texture]), "color + edge");
        assert_eq!(kept_label(&[Color, Texture]), "edge");
        assert_eq!(kept_label(&[Color, Texture, Edge]), "none (all zeroed)");
        // Edge alone is the thesis' figures 85 (video N) and 100 (video V).
        assert_eq!(thesis_reference(&[Color, Texture]).0, "figures 85, 100");
    }

    #[test]
    fn zeroing_a_group_zeroes_exactly_its_inputs() {
        for zeroed in combinations() {
            let mask = InputMask::from_groups(&zeroed);
            for g in GROUPS {
                for &i in g.inputs() {
                    assert_eq!(mask.zeroed[i], zeroed.contains(&g), "{zeroed:?} input {i}");
                }
            }
        }
    }
}
