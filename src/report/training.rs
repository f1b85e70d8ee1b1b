//! Training (thesis chapter 8, section 8.1.6, figures 32-40): the thesis recipe's networks
//! (16 restarts of each hidden size 3-6 on video C, scored on the validation sequences),
//! every one's training and validation MSE and slope similarity, the best network of each
//! hidden size (the selection rule of 7.2.2 applied within the size, as the thesis "took the
//! one with best results" of each size's 16) with its response on C and on the validation
//! sequences, and the network the rule selects over all of them.

use super::data::VideoSets;
use super::doc::{num, sci, Doc};
use super::{Progress, ReportError};
use crate::perception::features::FeatureSettings;
use crate::perception::mlp::PresenceNet;
use crate::perception::model::Model;
use crate::perception::train::{select, train_candidates, Candidate, Dataset, Report, TrainConfig};
use crate::plot::{Color, Dash, Figure, LegendPos, Marker, Panel, Series};
use crate::recipe::{self, RecipeName};
use std::path::Path;

/// The thesis' figures of each hidden size's best network: on the validation set, on the
/// training data.
const THESIS_BEST_FIGURES: [(usize, &str, &str); 4] = [
    (3, "figure 33", "figure 37"),
    (4, "figure 34", "figure 38"),
    (5, "figure 35", "figure 39"),
    (6, "figure 36", "figure 40"),
];

/// A trained network's presence over a dataset.
pub fn response(net: &PresenceNet, data: &Dataset) -> Vec<f64> {
    let mut buffers = net.buffers();
    data.inputs
        .iter()
        .map(|x| net.presence(x, &mut buffers))
        .collect()
}

/// The index of the best candidate of each hidden size in `candidates`, by the selection
/// rule applied to that size's candidates alone; sizes in the order they were trained. A
/// size whose networks all diverged is left out.
pub fn best_per_hidden_size(
    candidates: &[Candidate],
    rule: &crate::perception::train::SelectionRule,
) -> Vec<(usize, usize)> {
    let mut sizes: Vec<usize> = Vec::new();
    for c in candidates {
        if !sizes.contains(&c.hidden_neurons) {
            sizes.push(c.hidden_neurons);
        }
    }
    sizes
        .into_iter()
        .filter_map(|h| {
            let idx: Vec<usize> = (0..candidates.len())
                .filter(|&i| candidates[i].hidden_neurons == h)
                .collect();
            let mut subset: Vec<Candidate> = idx.iter().map(|&i| candidates[i].clone()).collect();
            select(&mut subset, rule).map(|k| (h, idx[k]))
        })
        .collect()
}

/// The training study's results.
pub struct TrainingStudy {
    pub model: Model,
    pub report: Report,
    pub nets: Vec<Option<PresenceNet>>,
    /// (hidden size, candidate index) of each size's best network.
    pub best: Vec<(usize, usize)>,
    /// Whether the model is byte for byte `config/model.json` (the run reproduced it).
    pub reproduces_shipped: bool,
}

/// The thesis recipe's training config for the report: `quick` trains 2 restarts of each size
/// with at most 1500 epochs (a test-sized run), otherwise exactly `odbot train`'s.
pub fn config(settings: FeatureSettings, seed: u64, quick: bool, threads: usize) -> TrainConfig {
    let descriptors = recipe::descriptor_settings(
        settings,
        recipe::THESIS_TRAIN_NAME,
        recipe::THESIS_VALIDATION_NAME,
        RecipeName::Thesis,
    );
    let r = recipe::Recipe::new(RecipeName::Thesis);
    let mut c = TrainConfig::thesis(seed, descriptors);
    c.stream = r.stream;
    c.hidden_sizes = r.hidden_sizes;
    c.restarts = if quick { 2 } else { r.restarts };
    c.max_epochs = if quick { 1500 } else { r.max_epochs };
    c.threads = threads;
    c
}

/// Trains and selects on `sets` (C and r1-r3) with `config`.
pub fn train(
    sets: &VideoSets,
    config: &TrainConfig,
    what: &str,
    progress: Progress,
) -> Result<TrainingStudy, ReportError> {
    let (train, validation) = (sets.training(), sets.validation());
    let trained = train_candidates(train, &validation, config, |p| {
        progress(&format!(
            "{what}: [{:>2}/{}] hidden {} restart {:>2}: {:>4} epochs, training MSE {:.2e}",
            p.network_index + 1,
            p.network_count,
            p.hidden_neurons,
            p.restart,
            p.epochs,
            p.train_mse
        ))
    })?;
    let nets = trained.nets.clone();
    let (model, report) =
        crate::perception::train::model_from(trained, train, &validation, config)?;
    let best = best_per_hidden_size(&report.candidates, &config.selection);
    let shipped = crate::perception::model::builtin_by_name("thesis")
        .and_then(Result::ok)
        .and_then(|m| m.to_json().ok());
    let reproduces_shipped = shipped.is_some() && model.to_json().ok() == shipped;
    Ok(TrainingStudy {
        model,
        report,
        nets,
        best,
        reproduces_shipped,
    })
}

impl TrainingStudy {
    pub fn selected(&self) -> &Candidate {
        &self.report.candidates[self.report.selected]
    }

    /// Writes the section and its figures.
    pub fn write(
        &self,
        doc: &mut Doc,
        dir: &Path,
        sets: &VideoSets,
        quick: bool,
    ) -> Result<(), ReportError> {
        let cands = &self.report.candidates;
        let sel = self.selected();
        doc.h2("Training (thesis chapter 8, section 8.1.6)");
        doc.p(format!(
            "{} networks ({} hidden sizes x {} restarts{}) trained on video C and scored on the \
             validation sequences r1-r3 (the thesis validated on its real video K). Selected by \
             the rule of 7.2.2: 5-{h}-{h}-1, restart {}, training MSE {}, validation MSE {}, \
             slope similarity {} (thesis: 5-4-4-1, figure 32; no MSE printed). The selected \
             model is byte for byte `config/model.json`: {}.",
            cands.len(),
            self.model.provenance.hidden_sizes_tried.len(),
            self.model.provenance.restarts,
            if quick { ", quick run" } else { "" },
            sel.restart,
            sci(sel.train_mse),
            sci(sel.validation_mse),
            num(sel.slope_similarity, 3),
            if self.reproduces_shipped { "yes" } else { "no" },
            h = sel.hidden_neurons,
        ));
        // Best per hidden size.
        doc.h3("Best network per hidden size (figures 33-40)");
        let mut rows = Vec::new();
        for &(h, i) in &self.best {
            let c = &cands[i];
            let (fv, ft) = THESIS_BEST_FIGURES
                .iter()
                .find(|t| t.0 == h)
                .map_or(("-", "-"), |t| (t.1, t.2));
            rows.push(vec![
                format!("5-{h}-{h}-1"),
                c.restart.to_string(),
                c.epochs.to_string(),
                sci(c.train_mse),
                sci(c.validation_mse),
                num(c.slope_similarity, 3),
                if c.selected { "yes" } else { "" }.to_string(),
                format!("{fv} (validation), {ft} (training)"),
            ]);
        }
        doc.table(
            &[
                "network",
                "restart",
                "epochs",
                "training MSE",
                "validation MSE",
                "slope similarity",
                "selected",
                "thesis",
            ],
            rows,
        );
        doc.p(
            "Thesis: the 3-neuron networks did not learn properly (figures 33, 37); of the \
             others the 4-neuron network was best on MSE and slope similarity together.",
        );
        let validation = sets.validation();
        let mut fig_v = Figure::new(900, 220 * self.best.len().max(1) as u32 + 60).title(
            "Best network per hidden size on the validation sequences r1-r3 (thesis figures 33-36)",
        );
        let mut fig_t = Figure::new(900, 220 * self.best.len().max(1) as u32 + 60)
            .title("Best network per hidden size on the training video C (thesis figures 37-40)");
        for &(h, i) in &self.best {
            let Some(net) = self.nets[i].as_ref() else {
                continue;
            };
            let c = &cands[i];
            let label = format!(
                "5-{h}-{h}-1 restart {}: validation MSE {}, slope similarity {}",
                c.restart,
                sci(c.validation_mse),
                num(c.slope_similarity, 3)
            );
            fig_v.push(response_panel(
                &label,
                &response(net, &validation),
                &validation.targets,
            ));
            let label = format!(
                "5-{h}-{h}-1 restart {}: training MSE {}",
                c.restart,
                sci(c.train_mse)
            );
            let train = sets.training();
            fig_t.push(response_panel(
                &label,
                &response(net, train),
                &train.targets,
            ));
        }
        fig_v.save(dir.join("training_best_validation.svg"))?;
        fig_t.save(dir.join("training_best_training.svg"))?;
        doc.figure(
            "training_best_validation.svg",
            "Best network of each hidden size on the validation sequences (thesis figures 33-36)",
        );
        doc.figure(
            "training_best_training.svg",
            "Best network of each hidden size on the training video C (thesis figures 37-40)",
        );
        // All candidates.
        doc.h3("All networks");
        let mut map = Panel::new()
            .title("Every network: log10 training MSE vs log10 validation MSE")
            .x_label("log10 training MSE")
            .y_label("log10 validation MSE")
            .legend(LegendPos::OutsideRight);
        let mut slopes = Panel::new()
            .title("Every network: slope similarity on the validation sequences")
            .x_label("log10 validation MSE")
            .y_label("slope similarity")
            .legend(LegendPos::OutsideRight);
        for (k, &(h, _)) in self.best.iter().enumerate() {
            let of_h: Vec<&Candidate> = cands
                .iter()
                .filter(|c| c.hidden_neurons == h && c.train_mse.is_finite())
                .collect();
            let color = Color::palette(k);
            map = map.series(
                Series::points(
                    &format!("hidden {h}"),
                    of_h.iter()
                        .map(|c| (c.train_mse.log10(), c.validation_mse.log10())),
                    Marker::Circle,
                )
                .color(color),
            );
            slopes = slopes.series(
                Series::points(
                    &format!("hidden {h}"),
                    of_h.iter()
                        .map(|c| (c.validation_mse.log10(), c.slope_similarity)),
                    Marker::Circle,
                )
                .color(color),
            );
        }
        let chosen = [(sel.train_mse.log10(), sel.validation_mse.log10())];
        map = map.series(
            Series::points("selected", chosen, Marker::Cross)
                .color(Color::palette(7))
                .marker_size(14.0),
        );
        slopes = slopes.series(
            Series::points(
                "selected",
                [(sel.validation_mse.log10(), sel.slope_similarity)],
                Marker::Cross,
            )
            .color(Color::palette(7))
            .marker_size(14.0),
        );
        Figure::new(900, 700)
            .title("The candidate networks and the selection (thesis 7.2.2)")
            .panel(map)
            .panel(slopes)
            .save(dir.join("training_candidates.svg"))?;
        doc.figure(
            "training_candidates.svg",
            "Training and validation MSE and slope similarity of every network; the cross is the selected one",
        );
        let rows = cands
            .iter()
            .map(|c| {
                vec![
                    format!("5-{h}-{h}-1", h = c.hidden_neurons),
                    c.restart.to_string(),
                    c.epochs.to_string(),
                    format!("{:?}", c.stop),
                    sci(c.train_mse),
                    sci(c.validation_mse),
                    num(c.slope_similarity, 3),
                    match (c.selected, c.passed_validation, c.passed_train) {
                        (true, _, _) => "selected",
                        (_, true, _) => "passed steps 1-2",
                        (_, _, true) => "passed step 1",
                        _ => "",
                    }
                    .to_string(),
                ]
            })
            .collect();
        doc.table(
            &[
                "network",
                "restart",
                "epochs",
                "stop",
                "training MSE",
                "validation MSE",
                "slope similarity",
                "selection",
            ],
            rows,
        );
        // The selected network.
        let Some(net) = self.nets[self.report.selected].as_ref() else {
            return Err(ReportError::Missing("the selected network".into()));
        };
        let train = sets.training();
        Figure::new(900, 600)
            .title(&format!(
                "Selected network 5-{h}-{h}-1 (thesis figures 32 and 54)",
                h = sel.hidden_neurons
            ))
            .panel(response_panel(
                "Training video C",
                &response(net, train),
                &train.targets,
            ))
            .panel(response_panel(
                "Validation sequences r1, r2, r3",
                &response(net, &validation),
                &validation.targets,
            ))
            .save(dir.join("training_selected.svg"))?;
        doc.figure(
            "training_selected.svg",
            "The selected network on the training and validation sets (thesis figures 32, 54)",
        );
        Ok(())
    }
}

/// A presence-vs-desired panel.
pub fn response_panel(title: &str, out: &[f64], desired: &[f64]) -> Panel {
    Panel::new()
        .title(title)
        .x_label("frame")
        .y_label("presence")
        .y_range(0.0, 1.05)
        .legend(LegendPos::OutsideRight)
        .series(Series::line_y("network", out).width(2.0))
        .series(Series::line_y("desired", desired).dash(Dash::Dashed))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::perception::train::tests::candidate as cand;
    use crate::perception::train::SelectionRule;

    #[test]
    fn each_hidden_size_gets_its_own_best_by_the_selection_rule() {
        let cands = vec![
            cand(3, 0, 1e-4, 0.05, 0.9),
            cand(3, 1, 1e-4, 0.01, 0.5),
            cand(4, 0, 1e-4, 0.01, 0.6),
            cand(4, 1, 1e-4, 0.011, 0.7),
            // Diverged: never a best.
            cand(5, 0, f64::NAN, f64::NAN, f64::NAN),
        ];
        let best = best_per_hidden_size(&cands, &SelectionRule::default());
        // Size 3: restart 0's validation MSE is over 2x the best, so restart 1 wins on step 2
        // although its slope similarity is lower. Size 4: both pass, the higher slope wins.
        assert_eq!(best, vec![(3, 1), (4, 3)]);
    }
}
