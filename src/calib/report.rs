//! What a calibration reports: plain data that the CLI prints as tables (or JSON) and the
//! wizard renders live. The solver fills these; it never prints.

use std::fmt::Write as _;

use serde::Serialize;

use super::identify::Identifiability;
use super::stage::Stage;
use super::variance::{Noise, NoiseReport};
use crate::model::Excluded;
use crate::profile::schema::MAX_NAME_CHARS;
use crate::text::column_width;

/// Residual statistics after one iteration of a stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct IterationReport {
    pub iteration: usize,
    /// The stage's objective (whitened, so about the number of residuals at a good fit).
    pub cost: f64,
    /// Per wire: RMS and largest absolute reading residual, m.
    pub wire_rms: Vec<f64>,
    pub wire_max: Vec<f64>,
    /// Per sample: largest absolute reading residual, m.
    pub pose_max: Vec<f64>,
    /// Norm of the parameter step (m and rad mixed, as the parameters are).
    pub step_norm: f64,
}

/// One free parameter at the end of a stage.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct ParameterEstimate {
    /// e.g. `w3.anchor.z`
    pub name: String,
    pub nominal: f64,
    pub estimate: f64,
    /// 1σ under the full measurement model at this estimate; `None` where the data and the
    /// priors do not determine it.
    pub sigma: Option<f64>,
}

/// Why a stage stopped.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Termination {
    /// The cost change or the step fell below its tolerance.
    Converged,
    /// No step lowered the cost any further: the minimum, to within rounding.
    NoImprovement,
    /// The iteration limit came first.
    MaxIterations,
    /// Nothing for the stage to work on (explicit: no external pose to hold).
    Skipped,
}

impl Termination {
    pub fn converged(self) -> bool {
        matches!(self, Termination::Converged | Termination::NoImprovement)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct StageReport {
    pub stage: Stage,
    pub iterations: Vec<IterationReport>,
    pub termination: Termination,
    pub parameters: Vec<ParameterEstimate>,
    /// Samples the stage used.
    pub samples_used: usize,
    pub notes: Vec<String>,
}

impl StageReport {
    pub fn last(&self) -> Option<&IterationReport> {
        self.iterations.last()
    }

    pub fn converged(&self) -> bool {
        self.termination.converged()
    }
}

/// How the world frame (the gauge) of the estimate is fixed.
#[derive(Debug, Clone, PartialEq, Serialize)]
#[serde(rename_all = "snake_case", tag = "by")]
pub enum Gauge {
    ExternalPoses { samples: usize },
    AnchorPriors,
    FixedAnchors { wires: usize },
}

impl std::fmt::Display for Gauge {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        match self {
            Gauge::ExternalPoses { samples } => {
                write!(f, "external pose measurements ({samples} samples)")
            }
            Gauge::AnchorPriors => write!(f, "anchor survey priors (anchor_sigma)"),
            Gauge::FixedAnchors { wires } => write!(f, "anchors held at nominal ({wires} wires)"),
        }
    }
}

/// What a solve did: per stage its iterations, termination and parameters; the gauge, the
/// samples left out, the identifiability and the fit. Plain data for tables and JSON.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Summary {
    pub wires: Vec<String>,
    pub free: String,
    pub loss: String,
    pub gauge: Gauge,
    pub stages: Vec<StageReport>,
    pub identifiability: Identifiability,
    pub excluded: Vec<Excluded>,
    /// Samples whose external pose was a gross error and was set aside (their readings were
    /// used).
    pub outliers: Vec<Excluded>,
    /// How the final residuals compare with the noise assumed (after a joint stage).
    pub fit: Option<Fit>,
    /// Per group of observations the assumed and the estimated σ, and which the result used
    /// (after a joint stage).
    pub noise: Option<NoiseReport>,
}

/// Goodness of fit: the whitened residuals' sum of squares (readings, external poses,
/// priors) against its degrees of freedom. About 1 when the assumed 1σ (`length_sigma`, the
/// pose sensor's σ) is right and the model complete; the reported ±1σ are only as honest as
/// that.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Fit {
    pub chi2: f64,
    pub dof: usize,
    /// Whether the ±1σ use the noise as given or as estimated from these residuals.
    pub noise: Noise,
}

impl Fit {
    /// The residuals' size against the assumed noise: `√(χ²/dof)`.
    pub fn ratio(&self) -> f64 {
        (self.chi2 / self.dof.max(1) as f64).sqrt()
    }

    /// What the fit says about the reported uncertainties, in words.
    pub fn verdict(&self) -> String {
        let r = self.ratio();
        let estimated = self.noise == Noise::Estimated;
        if r < 0.5 {
            if estimated {
                format!(
                    "residuals {r:.2}× the assumed noise: the readings are better than length_sigma says; the ±1σ use the estimated noise"
                )
            } else {
                format!(
                    "residuals {r:.2}× the assumed noise: the readings are better than length_sigma says, so the ±1σ are conservative (up to {:.0}× too large)",
                    1.0 / r.max(1e-12)
                )
            }
        } else if r <= 2.0 {
            format!("residuals {r:.2}× the assumed noise: consistent, the ±1σ hold")
        } else if estimated {
            format!(
                "residuals {r:.1}× the assumed noise: the model misses something (or length_sigma is too small); the ±1σ use the estimated noise"
            )
        } else {
            format!(
                "residuals {r:.1}× the assumed noise: the model misses something (or length_sigma is too small), so the ±1σ are optimistic"
            )
        }
    }
}

/// The live events a calibration emits while it runs.
#[derive(Debug, Clone, PartialEq)]
pub enum Event<'a> {
    StageStarted(Stage),
    Iteration(Stage, &'a IterationReport),
    StageFinished(&'a StageReport),
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|x| x * x).sum::<f64>() / v.len().max(1) as f64).sqrt()
}

impl Summary {
    /// One line: the stages and how each ended, the final RMS residual, the fit.
    pub fn brief_report(&self) -> String {
        let stages: Vec<String> = self
            .stages
            .iter()
            .map(|s| {
                let how = match s.termination {
                    Termination::Converged | Termination::NoImprovement => "converged",
                    Termination::MaxIterations => "not converged",
                    Termination::Skipped => "skipped",
                };
                format!("{} {how} ({} it.)", s.stage.name(), s.iterations.len())
            })
            .collect();
        let mut out = stages.join(", ");
        if let Some(it) = self.stages.last().and_then(StageReport::last) {
            let _ = write!(out, "; rms {:.3e} m", rms(&it.wire_rms));
        }
        if let Some(f) = &self.fit {
            let _ = write!(out, "; fit {:.2}×", f.ratio());
        }
        out
    }

    /// The stage-by-stage residual table and the final parameter table, for a terminal.
    pub fn full_report(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(
            out,
            "free parameters: {}   loss: {}   gauge: {}",
            self.free, self.loss, self.gauge
        );
        for e in &self.excluded {
            let _ = writeln!(out, "excluded sample {}: {}", e.id, e.reason);
        }
        for e in &self.outliers {
            let _ = writeln!(out, "outlier {}: {}", e.id, e.reason);
        }
        if let Some(f) = &self.fit {
            let _ = writeln!(
                out,
                "fit: χ² {:.4e} over {} degrees of freedom; {}",
                f.chi2,
                f.dof,
                f.verdict()
            );
        }
        if let Some(n) = &self.noise {
            let _ = writeln!(
                out,
                "noise: {} (--noise {})",
                match n.mode {
                    Noise::Estimated =>
                        "estimated from the residuals, used for the weights and the ±1σ",
                    Noise::Assumed => "as given, used for the weights and the ±1σ",
                },
                n.mode.name()
            );
            for line in n.lines() {
                let _ = writeln!(out, "  {line}");
            }
        }
        let _ = writeln!(
            out,
            "\n{:<9} {:>4} {:>13} {:>12} {:>12} {:>12} {:>11}",
            "stage", "iter", "cost", "rms m", "max m", "worst pose", "step"
        );
        for s in &self.stages {
            for it in &s.iterations {
                let all_rms = rms(&it.wire_rms);
                let max = it.wire_max.iter().cloned().fold(0.0, f64::max);
                let worst = it.pose_max.iter().cloned().fold(0.0, f64::max);
                let _ = writeln!(
                    out,
                    "{:<9} {:>4} {:>13.6e} {:>12.3e} {:>12.3e} {:>12.3e} {:>11.3e}",
                    s.stage.name(),
                    it.iteration,
                    it.cost,
                    all_rms,
                    max,
                    worst,
                    it.step_norm
                );
            }
            let _ = writeln!(
                out,
                "{:<9} {} after {} iterations, {} samples{}",
                s.stage.name(),
                match s.termination {
                    Termination::Converged | Termination::NoImprovement => "converged",
                    Termination::MaxIterations => "stopped (not converged)",
                    Termination::Skipped => "skipped",
                },
                s.iterations.len(),
                s.samples_used,
                if s.notes.is_empty() {
                    String::new()
                } else {
                    format!(": {}", s.notes.join("; "))
                }
            );
        }
        if let Some(last) = self.stages.last() {
            if let Some(it) = last.last() {
                let width = column_width(self.wires.iter().map(String::as_str), 4, MAX_NAME_CHARS);
                let _ = writeln!(out, "\nresiduals after {} (m)", last.stage.name());
                let _ = writeln!(out, "{:<width$} {:>12} {:>12}", "wire", "rms", "max");
                for (i, w) in self.wires.iter().enumerate() {
                    let _ = writeln!(
                        out,
                        "{:<width$} {:>12.3e} {:>12.3e}",
                        w, it.wire_rms[i], it.wire_max[i]
                    );
                }
            }
            // A parameter name is a wire name and a field, `w1.anchor.x`.
            let width = column_width(
                last.parameters.iter().map(|p| p.name.as_str()),
                9,
                MAX_NAME_CHARS + 16,
            );
            let _ = writeln!(out, "\nparameters after {}", last.stage.name());
            let _ = writeln!(
                out,
                "{:<width$} {:>14} {:>14} {:>12} {:>12}",
                "parameter", "nominal", "estimate", "change", "±1σ"
            );
            for p in &last.parameters {
                let sigma = p
                    .sigma
                    .map(|s| format!("{s:.3e}"))
                    .unwrap_or_else(|| "—".into());
                let _ = writeln!(
                    out,
                    "{:<width$} {:>14.6} {:>14.6} {:>12.3e} {:>12}",
                    p.name,
                    p.nominal,
                    p.estimate,
                    p.estimate - p.nominal,
                    sigma
                );
            }
        }
        let id = &self.identifiability;
        let _ = writeln!(
            out,
            "\nidentifiability: condition number {:.3e} (smallest / largest scaled singular value {:.3e})",
            id.condition_number,
            1.0 / id.condition_number
        );
        for w in &id.weak {
            let _ = writeln!(out, "warning: {}", w.message);
        }
        out
    }
}
