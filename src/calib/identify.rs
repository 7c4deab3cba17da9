//! Identifiability: which combinations of free parameters the poses and priors determine.
//!
//! The whitened parameter Jacobian (poses eliminated) is scaled to unit column norm, so that
//! metres and radians compare; its singular values and condition number say how well the
//! parameters are determined, and the singular vectors of the smallest ones name the weak
//! combinations in domain terms.

use nalgebra::DMatrix;
use serde::Serialize;

use super::problem::{Estimate, Problem, mean_cable_direction};

/// Relative singular value below which a combination is called weak.
pub const WEAK: f64 = 1e-3;
/// Relative singular value below which a combination is not determined at all.
pub const UNOBSERVABLE: f64 = 1e-6;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Identifiability {
    /// Scaled singular values, largest first.
    pub singular_values: Vec<f64>,
    pub condition_number: f64,
    pub weak: Vec<WeakCombination>,
}

impl Identifiability {
    pub fn unobservable(&self) -> impl Iterator<Item = &WeakCombination> {
        self.weak.iter().filter(|w| w.unobservable)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct WeakCombination {
    /// Singular value relative to the largest.
    pub relative: f64,
    pub unobservable: bool,
    /// The parameters that take part, with their share of the combination.
    pub parameters: Vec<(String, f64)>,
    pub message: String,
}

/// Analyse the undamped reduced information matrix `s` (poses eliminated, priors included).
pub fn analyse(problem: &Problem, est: &Estimate, s: &DMatrix<f64>) -> Identifiability {
    let p = s.nrows();
    let scale: Vec<f64> = (0..p)
        .map(|k| {
            let d = s[(k, k)];
            if d > 0.0 { 1.0 / d.sqrt() } else { 0.0 }
        })
        .collect();
    let scaled = DMatrix::from_fn(p, p, |r, c| s[(r, c)] * scale[r] * scale[c]);
    let eig = scaled.symmetric_eigen();
    let mut order: Vec<usize> = (0..p).collect();
    order.sort_by(|&a, &b| eig.eigenvalues[b].total_cmp(&eig.eigenvalues[a]));
    let sv: Vec<f64> = order
        .iter()
        .map(|&k| eig.eigenvalues[k].max(0.0).sqrt())
        .collect();
    let max = sv.first().copied().unwrap_or(0.0);
    let min = sv.last().copied().unwrap_or(0.0);
    let condition_number = if min > 0.0 { max / min } else { f64::INFINITY };
    let names: Vec<String> = (0..p).map(|k| problem.layout.name(&est.robot, k)).collect();
    let entries = problem.layout.entries();
    let mut weak = Vec::new();
    for (rank, &k) in order.iter().enumerate() {
        let relative = if max > 0.0 { sv[rank] / max } else { 0.0 };
        // A parameter with no information at all (zero column) is unobservable too.
        if relative >= WEAK {
            continue;
        }
        let v = eig.eigenvectors.column(k);
        let biggest = v.iter().fold(0.0f64, |m, x| m.max(x.abs()));
        let mut parts: Vec<(usize, f64)> = (0..p)
            .filter(|&i| v[i].abs() >= 0.2 * biggest)
            .map(|i| (i, v[i]))
            .collect();
        parts.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
        let groups = describe(
            problem,
            est,
            &entries,
            &parts,
            &v.iter().copied().collect::<Vec<_>>(),
        );
        let unobservable = relative < UNOBSERVABLE;
        let list = join_groups(&groups);
        let message = if groups.len() == 1 {
            if unobservable {
                format!("{list} cannot be determined with these poses and priors")
            } else {
                format!(
                    "{list} is barely determined by these poses (relative singular value {relative:.1e})"
                )
            }
        } else if unobservable {
            format!("{list} cannot be separated with these poses and priors")
        } else {
            format!(
                "{list} can hardly be separated with these poses (relative singular value {relative:.1e})"
            )
        };
        weak.push(WeakCombination {
            relative,
            unobservable,
            parameters: parts.iter().map(|&(i, w)| (names[i].clone(), w)).collect(),
            message,
        });
    }
    Identifiability {
        singular_values: sv,
        condition_number,
        weak,
    }
}

/// Name the parameter groups of a combination: "w3 offset", "w3 anchor along its cable".
fn describe(
    problem: &Problem,
    est: &Estimate,
    entries: &[(usize, usize)],
    parts: &[(usize, f64)],
    vector: &[f64],
) -> Vec<String> {
    let mut groups: Vec<String> = Vec::new();
    let mut seen: Vec<(usize, usize)> = Vec::new();
    for &(i, _) in parts {
        let (wire, local) = entries[i];
        let class = match local {
            0..3 => 0,
            3..6 => 1,
            6 | 7 => 2,
            8 => 3,
            _ => 4,
        };
        if seen.contains(&(wire, class)) {
            continue;
        }
        seen.push((wire, class));
        let name = &problem.nominal.wires[wire].name;
        let text = match class {
            0 => {
                // The anchor part of the combination, compared with the cable's direction.
                let mut d = nalgebra::Vector3::zeros();
                for (k, &(w, l)) in entries.iter().enumerate() {
                    if w == wire && l < 3 {
                        d[l] = vector[k];
                    }
                }
                let u = mean_cable_direction(est, wire);
                let along = d.try_normalize(0.0).map(|d| d.dot(&u).abs()).unwrap_or(0.0);
                if along > 0.9 {
                    format!("{name} anchor along its cable")
                } else {
                    format!("{name} anchor")
                }
            }
            1 => format!("{name} attachment"),
            2 => format!("{name} axis tilt"),
            3 => format!("{name} radius"),
            _ => format!("{name} offset"),
        };
        groups.push(text);
    }
    groups
}

fn join_groups(groups: &[String]) -> String {
    const SHOWN: usize = 4;
    let shown: Vec<&str> = groups.iter().take(SHOWN).map(String::as_str).collect();
    let rest = groups.len().saturating_sub(SHOWN);
    match (shown.len(), rest) {
        (0, _) => "a combination".into(),
        (1, _) => shown[0].to_owned(),
        (_, 0) => format!(
            "{} and {}",
            shown[..shown.len() - 1].join(", "),
            shown[shown.len() - 1]
        ),
        _ => format!("{} and {rest} more", shown.join(", ")),
    }
}
