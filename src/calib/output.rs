//! The calibrated profile: estimates in the nominal's keys, their 1σ under `sigma:`, and the
//! `calibration:` provenance section.

use super::params::Layout;
use super::solver::Solution;
use crate::profile::{CalibrationRecord, EstimatedSigma, NoiseRecord, Profile, StageResiduals};

/// Where the samples came from, for the provenance record.
pub struct Provenance {
    pub samples: String,
    pub samples_sha256: String,
}

/// SHA-256 of a file's bytes, as lowercase hex.
pub fn sha256_hex(bytes: &[u8]) -> String {
    use sha2::Digest;
    sha2::Sha256::digest(bytes)
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

pub fn calibrated_profile(
    nominal: &Profile,
    layout: &Layout,
    cal: &Solution,
    provenance: &Provenance,
    label: &str,
) -> Profile {
    let mut out = nominal.clone();
    out.label = label.to_owned();
    out.robot.wires = cal.estimate.robot.wires.clone();
    out.estimated = (0..out.robot.wire_count())
        .map(|w| wire_sigma(layout, w, &cal.sigma))
        .collect();
    out.calibration = Some(CalibrationRecord {
        stages: cal
            .summary
            .stages
            .iter()
            .map(|s| s.stage.name().to_owned())
            .collect(),
        free: layout.spec.clone(),
        gauge: cal.summary.gauge.to_string(),
        loss: cal.summary.loss.clone(),
        samples: provenance.samples.clone(),
        samples_sha256: provenance.samples_sha256.clone(),
        samples_used: cal.used.len(),
        excluded: cal
            .summary
            .excluded
            .iter()
            .chain(&cal.summary.outliers)
            .map(|e| format!("{}: {}", e.id, e.reason))
            .collect(),
        wirecal_version: env!("CARGO_PKG_VERSION").to_owned(),
        residuals: cal
            .summary
            .stages
            .iter()
            .filter_map(|s| {
                s.last().map(|it| StageResiduals {
                    stage: s.stage.name().to_owned(),
                    iterations: s.iterations.len(),
                    cost: it.cost,
                    rms: it.wire_rms.clone(),
                    max: it.wire_max.clone(),
                })
            })
            .collect(),
        noise: cal.summary.noise.as_ref().map(|n| NoiseRecord {
            mode: n.mode.name().to_owned(),
            length_sigma: n.length_sigma.clone(),
            position_sigma: n.estimated("external positions"),
            orientation_sigma: n.estimated("external orientations"),
        }),
    });
    out
}

/// The `sigma:` map of wire `w`: a key only where every component has a 1σ.
fn wire_sigma(layout: &Layout, w: usize, sigma: &[Option<f64>]) -> EstimatedSigma {
    let mut local = [None; super::params::LOCAL];
    for (j, &l) in layout.free[w].iter().enumerate() {
        local[l] = sigma[layout.start[w] + j];
    }
    let triple = |a: usize| match (local[a], local[a + 1], local[a + 2]) {
        (Some(x), Some(y), Some(z)) => Some(nalgebra::Vector3::new(x, y, z)),
        _ => None,
    };
    EstimatedSigma {
        anchor: triple(0),
        attachment: triple(3),
        axis: match (local[6], local[7]) {
            (Some(a), Some(b)) => Some([a, b]),
            _ => None,
        },
        radius: local[8],
        offset: local[9],
    }
}
