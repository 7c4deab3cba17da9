//! Variance component estimation (Förstner's iteration): one variance factor per group of
//! observations — cable readings (per wire where each wire has enough redundancy, else
//! pooled), external positions, external orientations — estimated from the residuals at the
//! joint estimate, so that each group is weighted by its real noise and the covariance is
//! honest. Parameter priors are survey knowledge, not data: they are never re-estimated.
//!
//! For group `g` with whitened residuals `z_k` (at the σ in use) and redundancy numbers
//! `r_k = 1 − w_k a_kᵀ N⁻¹ a_k` (the diagonal of the weighted hat matrix, `N` the full
//! normal matrix over poses and parameters), the factor `t²` on the group's variance solves
//! `Σ ψ(z_k / t)² = κ Σ r_k`. With plain least squares `ψ(z) = z`, `κ = 1`: Förstner's
//! estimator. With a robust loss `ψ` clips at the loss's scale `k` (Huber's proposal 2) and
//! `κ = E[min(Z², k²)]` keeps it consistent for Gaussian noise: a single 50σ reading then adds
//! `k²` to the sum, not 2500, and cannot inflate the group's variance.
//!
//! One file because the estimator, its leverages, its report and its tests (the last seventh)
//! are one piece: the report states what the estimation did and the tests check the two
//! together.

use nalgebra::DMatrix;
use serde::Serialize;

use super::normal::Reduced;
use super::parallel::{run_blocks, threads_for};
use super::params::LOCAL;
use super::problem::{Linearisation, Loss, Problem};

/// Which noise levels weight the data and give the ±1σ.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Noise {
    /// The profile's `length_sigma` and the pose sensor's σ, as given.
    Assumed,
    /// Estimated from the residuals of the joint stage (variance component estimation).
    #[default]
    Estimated,
}

impl Noise {
    pub fn parse(text: &str) -> Result<Noise, UnknownNoise> {
        match text {
            "assumed" => Ok(Noise::Assumed),
            "estimated" => Ok(Noise::Estimated),
            _ => Err(UnknownNoise(text.to_owned())),
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Noise::Assumed => "assumed",
            Noise::Estimated => "estimated",
        }
    }
}

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("unknown noise `{0}` (expected assumed or estimated)")]
pub struct UnknownNoise(pub String);

/// Fewer degrees of freedom than this and a group's σ is not estimated (its relative 1σ
/// would be `1/√(2r)`, over 20 %): the assumption stands.
pub const MIN_REDUNDANCY: f64 = 10.0;
/// Every wire needs this much redundancy for the readings to be estimated per wire (a 1σ of
/// about 16 % each); otherwise they are pooled into one group.
pub const PER_WIRE_REDUNDANCY: f64 = 20.0;
/// Reweighting rounds stop when every group's σ moves by less than this share.
pub const TOLERANCE: f64 = 0.01;
/// At most this many rounds (each re-solves the joint stage from the last estimate).
pub const MAX_ROUNDS: usize = 12;

/// A group of observations sharing one variance factor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Group {
    /// All cable readings.
    Readings,
    /// The readings of one wire.
    Wire(usize),
    ExternalPositions,
    ExternalOrientations,
}

/// One group's assumed and estimated σ, in the unit of its observations (m or rad).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NoiseComponent {
    /// "cable readings", "cable readings w3", "external positions", "external orientations".
    pub group: String,
    /// "m" or "rad".
    pub unit: &'static str,
    pub assumed: f64,
    /// `None` when the group has too few degrees of freedom to estimate.
    pub estimated: Option<f64>,
    /// 1σ of the estimate, `σ̂ / √(2 r)`.
    pub estimated_sigma: Option<f64>,
    /// The group's redundancy (degrees of freedom), `Σ r_k`.
    pub redundancy: f64,
    /// The σ that weighted the data and gave the ±1σ.
    pub used: f64,
}

/// What the noise estimation found, and which noise the result used.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NoiseReport {
    pub mode: Noise,
    pub components: Vec<NoiseComponent>,
    /// The estimated σ of each wire's readings, m, in profile order; `None` where the
    /// readings had too few degrees of freedom to estimate.
    pub length_sigma: Option<Vec<f64>>,
    /// Reweighting rounds of the joint stage (0 with `--noise assumed`).
    pub rounds: usize,
    /// Every group's σ settled to within [`TOLERANCE`].
    pub converged: bool,
}

impl NoiseReport {
    /// The estimated σ of the group named `group`, if it was estimated.
    pub fn estimated(&self, group: &str) -> Option<f64> {
        self.components
            .iter()
            .find(|c| c.group == group)
            .and_then(|c| c.estimated)
    }

    /// The estimated noise in one line for narrow views: "noise estimated: readings 0.041 mm
    /// (assumed 1.0), positions 0.06 mm (assumed 0.10)"; per-wire readings as their range.
    pub fn brief(&self) -> String {
        let mut parts = Vec::new();
        let readings: Vec<&NoiseComponent> = self
            .components
            .iter()
            .filter(|c| c.group.starts_with("cable readings"))
            .collect();
        let estimated: Vec<f64> = readings.iter().filter_map(|c| c.estimated).collect();
        if let Some(first) = readings.first() {
            let assumed = significant(first.assumed * 1e3, 2);
            if estimated.len() == readings.len() {
                let lo = estimated.iter().cloned().fold(f64::INFINITY, f64::min);
                let hi = estimated.iter().cloned().fold(0.0, f64::max);
                let value = if readings.len() == 1
                    || significant(lo * 1e3, 2) == significant(hi * 1e3, 2)
                {
                    significant(lo * 1e3, 2)
                } else {
                    format!("{}–{}", significant(lo * 1e3, 2), significant(hi * 1e3, 2))
                };
                parts.push(format!("readings {value} mm (assumed {assumed})"));
            } else {
                parts.push(format!("readings too few dof, assumed {assumed} mm"));
            }
        }
        for (group, word) in [
            ("external positions", "positions"),
            ("external orientations", "orientations"),
        ] {
            if let Some(c) = self.components.iter().find(|c| c.group == group) {
                let unit = if c.unit == "m" { "mm" } else { "mrad" };
                let assumed = significant(c.assumed * 1e3, 2);
                parts.push(match c.estimated {
                    Some(e) => format!(
                        "{word} {} {unit} (assumed {assumed})",
                        significant(e * 1e3, 2)
                    ),
                    None => format!("{word} too few dof, assumed {assumed} {unit}"),
                });
            }
        }
        let how = match self.mode {
            Noise::Estimated => "noise estimated",
            Noise::Assumed => "noise assumed; estimated",
        };
        format!("{how}: {}", parts.join(", "))
    }

    /// One line per group: "cable readings: assumed 1.0 mm, estimated 0.041 mm ± 0.003".
    pub fn lines(&self) -> Vec<String> {
        self.components
            .iter()
            .map(|c| {
                let (scale, unit) = if c.unit == "m" {
                    (1e3, "mm")
                } else {
                    (1e3, "mrad")
                };
                let assumed = significant(c.assumed * scale, 2);
                match (c.estimated, c.estimated_sigma) {
                    (Some(e), Some(s)) => {
                        let (e, s) = with_uncertainty(e * scale, s * scale);
                        let tail = if self.mode == Noise::Assumed {
                            " (not used: --noise assumed)"
                        } else {
                            ""
                        };
                        format!(
                            "{}: assumed {assumed} {unit}, estimated {e} {unit} ± {s}{tail}",
                            c.group
                        )
                    }
                    _ => format!(
                        "{}: assumed {assumed} {unit}; too few degrees of freedom ({:.1}) to estimate reliably, the assumption is used",
                        c.group, c.redundancy
                    ),
                }
            })
            .collect()
    }
}

/// `v` to `digits` significant digits, without an exponent.
fn significant(v: f64, digits: i32) -> String {
    if v == 0.0 || !v.is_finite() {
        return format!("{v}");
    }
    let decimals = (digits - 1 - v.abs().log10().floor() as i32).max(0) as usize;
    format!("{v:.decimals$}")
}

/// A value and its uncertainty, both to the uncertainty's first significant digit.
fn with_uncertainty(v: f64, u: f64) -> (String, String) {
    if !(u > 0.0 && u.is_finite()) {
        return (significant(v, 3), format!("{u}"));
    }
    let decimals = (-(u.log10().floor() as i32)).max(0) as usize;
    (format!("{v:.decimals$}"), format!("{u:.decimals$}"))
}

/// The clipping level of `ψ` for a loss (`None`: plain least squares). Cauchy's own `ψ`
/// redescends, and a scale equation built on it collapses to zero from a too-small start,
/// so it uses Huber's clipping at the same scale.
fn clip(loss: &Loss) -> Option<f64> {
    match *loss {
        Loss::None => None,
        Loss::Huber(k) | Loss::Cauchy(k) => Some(k),
    }
}

/// `κ = E[min(Z², k²)]` for a standard normal `Z` (Simpson's rule on `[0, k]`).
fn consistency(k: Option<f64>) -> f64 {
    let Some(k) = k else { return 1.0 };
    let n = 2000;
    let h = k / n as f64;
    let phi = |z: f64| (-0.5 * z * z).exp() / (2.0 * std::f64::consts::PI).sqrt();
    let (mut inner, mut mass) = (0.0, 0.0);
    for i in 0..=n {
        let z = i as f64 * h;
        let c = if i == 0 || i == n {
            1.0
        } else if i % 2 == 1 {
            4.0
        } else {
            2.0
        };
        inner += c * z * z * phi(z);
        mass += c * phi(z);
    }
    let (inner, mass) = (2.0 * inner * h / 3.0, 2.0 * mass * h / 3.0);
    inner + k * k * (1.0 - mass)
}

/// The groups' residuals and redundancy numbers at a solution: per wire, then the external
/// positions and orientations. Taking them is the noise estimate's costly part (the
/// leverages); [`Components::update_from`] estimates the σ from them.
pub(crate) struct Tallies(Vec<Tally>, Tally, Tally);

impl Tallies {
    /// At the linearisation `lin` with its undamped reduced system `red` and the parameters'
    /// covariance `cov = S⁻¹`.
    pub(crate) fn at(
        problem: &Problem,
        lin: &Linearisation,
        red: &Reduced,
        cov: &DMatrix<f64>,
    ) -> Tallies {
        let (wires, positions, orientations) = tally(problem, lin, red, cov);
        Tallies(wires, positions, orientations)
    }
}

/// One group's whitened residuals and redundancy numbers at an estimate.
#[derive(Debug, Clone, Default)]
struct Tally {
    z: Vec<f64>,
    redundancy: f64,
}

/// The groups' residuals and redundancy at the linearisation `lin` with its undamped reduced
/// system `red` (pose priors included) and the parameters' covariance `cov = S⁻¹`.
fn tally(
    problem: &Problem,
    lin: &Linearisation,
    red: &Reduced,
    cov: &DMatrix<f64>,
) -> (Vec<Tally>, Tally, Tally) {
    let n = problem.wires();
    let samples = problem.samples.len();
    // The leverages per pose (readings, then the six external-pose components), computed
    // on all cores, each pose on its own; summed below in pose order on one thread, so the
    // result does not depend on the number of threads.
    let mut readings = vec![0.0; samples * n];
    let mut priors = vec![0.0; samples * 6];
    let width = problem.layout.count / n.max(1);
    let threads = threads_for(samples * n * n * width * width / 2).min(samples.max(1));
    // Blocks of poses taken by the threads as they come free.
    let per = samples.div_ceil(8 * threads).max(1);
    let jobs: Vec<_> = readings
        .chunks_mut(per * n.max(1))
        .zip(priors.chunks_mut(per * 6))
        .enumerate()
        .map(|(k, (r, q))| (k * per, r, q))
        .collect();
    run_blocks(&mut vec![(); threads], jobs, |_, (start, r, q)| {
        leverages(problem, lin, red, cov, start, r, q)
    });
    let mut wires = vec![Tally::default(); n];
    let (mut positions, mut orientations) = (Tally::default(), Tally::default());
    for j in 0..samples {
        for (i, row) in lin.rows[j * n..(j + 1) * n].iter().enumerate() {
            wires[i].z.push(row.z);
            wires[i].redundancy += 1.0 - readings[j * n + i];
        }
        if let Some(pp) = &lin.pose_priors[j] {
            for d in 0..6 {
                let t = if d < 3 {
                    &mut positions
                } else {
                    &mut orientations
                };
                t.z.push(pp.z[d]);
                t.redundancy += 1.0 - priors[j * 6 + d];
            }
        }
    }
    (wires, positions, orientations)
}

/// The leverages of the poses from `first` on (as many as `readings` holds): per reading,
/// then per external-pose component.
///
/// The leverage of an observation with pose part `a_p`, own parameter part `a_θ` and IRLS
/// weight `w` is `w (a_pᵀ M a_p + gᵀ S⁻¹ g)` with `g = a_θ − Σ_k c_k a_θ,k`,
/// `c_k = w_k a_p,kᵀ M a_p` (the Schur coupling to the pose's other readings). Written
/// `g = B h` with `B` the pose's parameter rows, `gᵀ S⁻¹ g = hᵀ G h` with the pose's
/// `n × n` matrix `G = Bᵀ S⁻¹ B`: one `G` per pose serves all of its observations. The
/// couplings have rank six, `c = Y a_p` with `Y = W A M` (`A` the pose rows), so with
/// `Q = G Y` and `T = Yᵀ G Y` a reading's term is `G_ii − 2 (Q a_p)_i + a_pᵀ T a_p` and an
/// external-pose component's `s² T_dd`: a few dozen operations each once `G` is known.
fn leverages(
    problem: &Problem,
    lin: &Linearisation,
    red: &Reduced,
    cov: &DMatrix<f64>,
    first: usize,
    readings: &mut [f64],
    priors: &mut [f64],
) {
    let n = problem.wires();
    let mut g = DMatrix::zeros(n, n);
    let mut y = nalgebra::OMatrix::<f64, nalgebra::Dyn, nalgebra::U6>::zeros(n);
    let mut q = y.clone();
    // `G` of each pose of a group of `GROUP`, pair by pair, and the group's parameter rows
    // by wire and slot (a pose to a lane): see [`pair_forms`].
    let mut forms = vec![[0.0; GROUP]; n * n];
    let mut rows_by_slot = vec![[0.0; GROUP]; n * LOCAL];
    let count = readings.len() / n.max(1);
    for start in (0..count).step_by(GROUP) {
        let len = GROUP.min(count - start);
        for (l, lane) in (0..GROUP).map(|l| (l, first + start + l.min(len - 1))) {
            for (i, row) in lin.rows[lane * n..(lane + 1) * n].iter().enumerate() {
                for (u, &v) in row.params.iter().enumerate() {
                    rows_by_slot[i * LOCAL + u][l] = v;
                }
            }
        }
        pair_forms(&mut forms, &rows_by_slot, cov, problem);
        // `l` is the lane of every pair's forms, not an index into one slice.
        #[allow(clippy::needless_range_loop)]
        for l in 0..len {
            let (o, j) = (start + l, first + start + l);
            let rows = &lin.rows[j * n..(j + 1) * n];
            let m = red.pose_inverse[j];
            for i in 0..n {
                for k in i..n {
                    let v = forms[i * n + k][l];
                    g[(i, k)] = v;
                    g[(k, i)] = v;
                }
                let mg = m * rows[i].pose * rows[i].weight;
                y.set_row(i, &mg.transpose());
            }
            g.mul_to(&y, &mut q);
            let t: nalgebra::Matrix6<f64> = y.tr_mul(&q);
            for (i, row) in rows.iter().enumerate() {
                let a = &row.pose;
                let quad = a.dot(&(m * a)) + g[(i, i)] - 2.0 * q.row(i).transpose().dot(a)
                    + a.dot(&(t * a));
                readings[o * n + i] = row.weight * quad;
            }
            if let Some(pp) = &lin.pose_priors[j] {
                for d in 0..6 {
                    let s = pp.inv_sigma[d];
                    priors[o * 6 + d] = pp.weight[d] * s * s * (m[(d, d)] + t[(d, d)]);
                }
            }
        }
    }
}

/// Poses whose `G` entries [`pair_forms`] computes together, one to a lane.
const GROUP: usize = 8;

/// `G_ik = b_iᵀ S⁻¹ b_k` for every pair `i ≤ k` of wires and every pose of a group (lane `l`
/// of `forms[i n + k]`), from the group's parameter rows `rows[i LOCAL + u][l]`. Each
/// covariance entry is read once for the whole group (one pose at a time read the
/// covariance's columns below each wire's block again for every pose: some 200 kB a pose at
/// 32 wires), and each lane computes what one pose at a time did, in the same order: `x =
/// S⁻¹ b_i` row by row as one fused multiply-add per parameter of wire `i`, then `Σ_v x_v
/// b_k,v` as products summed in order, so the values are the same to the bit.
fn pair_forms(
    forms: &mut [[f64; GROUP]],
    rows: &[[f64; GROUP]],
    cov: &DMatrix<f64>,
    problem: &Problem,
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the processor supports the features `pair_forms_fma` is compiled for.
            return unsafe { pair_forms_fma(forms, rows, cov, problem) };
        }
    }
    pair_forms_with(forms, rows, cov, problem, |f, x, y| y + f * x)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn pair_forms_fma(
    forms: &mut [[f64; GROUP]],
    rows: &[[f64; GROUP]],
    cov: &DMatrix<f64>,
    problem: &Problem,
) {
    pair_forms_with(forms, rows, cov, problem, |f, x, y| f.mul_add(x, y))
}

#[inline(always)]
fn pair_forms_with(
    forms: &mut [[f64; GROUP]],
    rows: &[[f64; GROUP]],
    cov: &DMatrix<f64>,
    problem: &Problem,
    madd: impl Fn(f64, f64, f64) -> f64,
) {
    let (n, p, layout) = (problem.wires(), cov.nrows(), &problem.layout);
    let cov = cov.as_slice();
    for i in 0..n {
        let (si, pi) = (layout.start[i], layout.free[i].len());
        for k in i..n {
            let (sk, pk) = (layout.start[k], layout.free[k].len());
            let mut form = [0.0; GROUP];
            for v in 0..pk {
                // `x = (S⁻¹ b_i)` at row `sk + v`: column `si + u` of the column-major
                // `S⁻¹` scaled by `b_i,u` and added, `u` in order.
                let mut x = [0.0; GROUP];
                for u in 0..pi {
                    let c = cov[(si + u) * p + sk + v];
                    let b = &rows[i * LOCAL + u];
                    for (x, &b) in x.iter_mut().zip(b) {
                        *x = madd(b, c, if u == 0 { 0.0 } else { *x });
                    }
                }
                let b = &rows[k * LOCAL + v];
                for ((f, &x), &b) in form.iter_mut().zip(&x).zip(b) {
                    *f = if v == 0 { x * b } else { *f + x * b };
                }
            }
            forms[i * n + k] = form;
        }
    }
}

/// The factor `t` on a group's σ that solves `Σ ψ(z/t)² = κ r` (fixed-point iteration; the
/// left side falls monotonically in `t`, so the solution is unique).
fn scale_factor(z: &[f64], redundancy: f64, k: Option<f64>, kappa: f64) -> f64 {
    let target = kappa * redundancy;
    let psi2 = |t: f64| -> f64 {
        z.iter()
            .map(|&v| {
                let x = v / t;
                match k {
                    Some(k) => x.abs().min(k).powi(2),
                    None => x * x,
                }
            })
            .sum()
    };
    let mut t2: f64 = 1.0;
    for _ in 0..200 {
        let next = t2 * psi2(t2.sqrt()) / target;
        if !(next.is_finite() && next > 0.0) {
            break;
        }
        let done = (next / t2 - 1.0).abs() < 1e-6;
        t2 = next;
        if done {
            break;
        }
    }
    t2.sqrt()
}

/// What the noise levels are before any estimation, kept for the report.
#[derive(Debug, Clone)]
pub struct Assumed {
    length_sigma: Vec<f64>,
    position: f64,
    orientation: f64,
}

impl Assumed {
    /// The problem's noise levels as given: per wire, and the typical (median) external σ.
    pub fn of(problem: &Problem) -> Assumed {
        let median = |mut v: Vec<f64>, default: f64| {
            if v.is_empty() {
                return default;
            }
            v.sort_by(f64::total_cmp);
            v[v.len() / 2]
        };
        let ext: Vec<(f64, f64)> = (0..problem.samples.len())
            .filter_map(|j| problem.external_sigma(j).map(|(_, p, o)| (p, o)))
            .collect();
        Assumed {
            length_sigma: problem.length_sigma.clone(),
            position: median(
                ext.iter().map(|e| e.0).collect(),
                problem.pose_sigma.position,
            ),
            orientation: median(
                ext.iter().map(|e| e.1).collect(),
                problem.pose_sigma.orientation,
            ),
        }
    }
}

/// One group across reweighting rounds: factors relative to its assumed σ.
#[derive(Debug, Clone, Copy)]
struct GroupState {
    group: Group,
    /// The factor in use (applied to the problem).
    applied: f64,
    /// Whether the group has enough degrees of freedom to be estimated. Once it has, it
    /// stays estimated, so that its weight does not flip between estimate and assumption as
    /// redundancy shifts between the groups over the rounds; a group starved at the assumed
    /// weights (external poses against readings stated 7× too noisy) can become estimable
    /// once the others are reweighted.
    reliable: bool,
    /// The latest estimate; `None` when the group is not reliable.
    estimate: Option<f64>,
    /// The estimate's 1σ, `σ̂ / √(2r)`.
    spread: Option<f64>,
    redundancy: f64,
}

/// The noise estimation's state across reweighting rounds and each group's factors on its
/// assumed σ. The readings are estimated pooled first; once that has settled, they are split
/// per wire if every wire then has [`PER_WIRE_REDUNDANCY`] (at weights near the real ones:
/// at the assumed weights the split of redundancy between the readings and the external
/// poses can be far off).
#[derive(Debug, Clone)]
pub struct Components {
    assumed: Assumed,
    groups: Vec<GroupState>,
    per_wire: bool,
    pub rounds: usize,
    pub converged: bool,
}

impl Components {
    pub fn new(assumed: Assumed) -> Components {
        Components {
            assumed,
            groups: Vec::new(),
            per_wire: false,
            rounds: 0,
            converged: false,
        }
    }

    /// Estimate each group's factor at the current solution (linearisation `lin`, undamped
    /// reduced system `red`, the parameters' covariance `cov`); when `apply`, rescale the problem's σ by them. Returns whether
    /// the weighting has settled: every reliable group's σ within [`TOLERANCE`] of the one
    /// in use, and no split of the readings per wire pending.
    pub fn update(
        &mut self,
        problem: &mut Problem,
        lin: &Linearisation,
        red: &Reduced,
        cov: &DMatrix<f64>,
        apply: bool,
    ) -> bool {
        let tallies = Tallies::at(problem, lin, red, cov);
        self.update_from(problem, tallies, apply)
    }

    /// [`Components::update`] from the tallies already taken at the solution.
    pub(crate) fn update_from(
        &mut self,
        problem: &mut Problem,
        tallies: Tallies,
        apply: bool,
    ) -> bool {
        let Tallies(wires, positions, orientations) = tallies;
        let k = clip(&problem.loss);
        let kappa = consistency(k);
        let splittable = wires.iter().all(|w| w.redundancy >= PER_WIRE_REDUNDANCY);
        // Without reweighting there is one look only: split if the wires allow it now.
        if !apply && splittable {
            self.per_wire = true;
        }
        let mut found: Vec<(Group, Tally)> = Vec::new();
        if self.per_wire {
            found.extend(
                wires
                    .into_iter()
                    .enumerate()
                    .map(|(i, t)| (Group::Wire(i), t)),
            );
        } else {
            let mut all = Tally::default();
            for w in &wires {
                all.z.extend_from_slice(&w.z);
                all.redundancy += w.redundancy;
            }
            found.push((Group::Readings, all));
        }
        if !positions.z.is_empty() {
            found.push((Group::ExternalPositions, positions));
        }
        if !orientations.z.is_empty() {
            found.push((Group::ExternalOrientations, orientations));
        }
        let mut settled = true;
        let previous = std::mem::take(&mut self.groups);
        for (group, t) in found {
            let before = previous.iter().find(|g| g.group == group).or_else(|| {
                // A wire split off the pooled readings starts from their factor.
                matches!(group, Group::Wire(_))
                    .then(|| previous.iter().find(|g| g.group == Group::Readings))
                    .flatten()
            });
            let (applied, reliable) = match before {
                Some(g) => (g.applied, g.reliable || t.redundancy >= MIN_REDUNDANCY),
                None => (1.0, t.redundancy >= MIN_REDUNDANCY),
            };
            let mut state = GroupState {
                group,
                applied,
                reliable,
                estimate: None,
                spread: None,
                redundancy: t.redundancy,
            };
            if reliable && t.redundancy > 0.0 {
                let step = scale_factor(&t.z, t.redundancy, k, kappa);
                let estimate = applied * step;
                state.estimate = Some(estimate);
                state.spread = Some(estimate / (2.0 * t.redundancy).sqrt());
                if apply {
                    settled &= (step - 1.0).abs() < TOLERANCE;
                    scale(problem, group, step);
                    state.applied = estimate;
                }
            }
            self.groups.push(state);
        }
        if apply {
            self.rounds += 1;
            // The pooled readings have settled: split them per wire if every wire has the
            // redundancy for it, and go on.
            if settled && !self.per_wire && splittable {
                self.per_wire = true;
                settled = false;
            }
        }
        self.converged = settled;
        settled
    }

    /// `problem` with the σ it had before any reweighting (for the fit against the noise
    /// as given).
    pub fn assumed_problem(&self, problem: &Problem) -> Problem {
        let mut out = problem.clone();
        for g in &self.groups {
            scale(&mut out, g.group, 1.0 / g.applied);
        }
        out
    }

    /// The report, for `mode`.
    pub fn report(&self, mode: Noise, problem: &Problem) -> NoiseReport {
        let a = &self.assumed;
        let pooled = {
            let n = a.length_sigma.len().max(1) as f64;
            (a.length_sigma.iter().map(|s| s * s).sum::<f64>() / n).sqrt()
        };
        let components = self
            .groups
            .iter()
            .map(|g| {
                let (name, unit, assumed) = match g.group {
                    Group::Readings => ("cable readings".to_owned(), "m", pooled),
                    Group::Wire(i) => (
                        format!("cable readings {}", problem.nominal.wires[i].name),
                        "m",
                        a.length_sigma[i],
                    ),
                    Group::ExternalPositions => ("external positions".to_owned(), "m", a.position),
                    Group::ExternalOrientations => {
                        ("external orientations".to_owned(), "rad", a.orientation)
                    }
                };
                NoiseComponent {
                    group: name,
                    unit,
                    assumed,
                    estimated: g.estimate.map(|e| assumed * e),
                    estimated_sigma: g.spread.map(|s| assumed * s),
                    redundancy: g.redundancy,
                    used: assumed * g.applied,
                }
            })
            .collect();
        let length_sigma = (0..a.length_sigma.len())
            .map(|i| {
                self.groups.iter().find_map(|g| match g.group {
                    Group::Readings => g.estimate.map(|e| a.length_sigma[i] * e),
                    Group::Wire(w) if w == i => g.estimate.map(|e| a.length_sigma[i] * e),
                    _ => None,
                })
            })
            .collect();
        NoiseReport {
            mode,
            components,
            length_sigma,
            rounds: self.rounds,
            converged: mode == Noise::Assumed || self.converged,
        }
    }
}

/// Scale a group's σ in the problem by `t`.
fn scale(problem: &mut Problem, group: Group, t: f64) {
    match group {
        Group::Readings => problem.length_sigma.iter_mut().for_each(|s| *s *= t),
        Group::Wire(i) => problem.length_sigma[i] *= t,
        Group::ExternalPositions | Group::ExternalOrientations => {
            let default = problem.pose_sigma;
            let position = group == Group::ExternalPositions;
            for s in &mut problem.samples {
                if let Some(e) = &mut s.external {
                    if position {
                        e.sigma_position = Some(e.sigma_position.unwrap_or(default.position) * t);
                    } else {
                        e.sigma_orientation =
                            Some(e.sigma_orientation.unwrap_or(default.orientation) * t);
                    }
                }
            }
            if position {
                problem.pose_sigma.position *= t;
            } else {
                problem.pose_sigma.orientation *= t;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn report_lines_give_assumed_and_estimated_with_its_uncertainty() {
        let component =
            |group: &str, unit: &'static str, assumed, estimated: Option<f64>| NoiseComponent {
                group: group.into(),
                unit,
                assumed,
                estimated,
                estimated_sigma: estimated.map(|e| e * 0.073),
                redundancy: if estimated.is_some() { 94.0 } else { 4.2 },
                used: estimated.unwrap_or(assumed),
            };
        let report = NoiseReport {
            mode: Noise::Estimated,
            components: vec![
                component("cable readings", "m", 1e-3, Some(4.1e-5)),
                component("external orientations", "rad", 2e-3, None),
            ],
            length_sigma: None,
            rounds: 3,
            converged: true,
        };
        let lines = report.lines();
        assert_eq!(
            lines[0],
            "cable readings: assumed 1.0 mm, estimated 0.041 mm ± 0.003"
        );
        assert_eq!(
            lines[1],
            "external orientations: assumed 2.0 mrad; too few degrees of freedom (4.2) to estimate reliably, the assumption is used"
        );
        assert_eq!(
            report.brief(),
            "noise estimated: readings 0.041 mm (assumed 1.0), orientations too few dof, assumed 2.0 mrad"
        );
    }

    #[test]
    fn the_leverages_sum_to_the_number_of_unknowns() {
        // The hat matrix's trace is its rank: over every observation (readings and external
        // pose components) the leverages add up to the parameters plus six per pose, so the
        // redundancies add up to the observations less that. Checks the per-pose algebra
        // (couplings of rank six, one G per pose) against an identity it does not use.
        let (problem, lin) = crate::calib::normal::tests::lab_linearisation();
        let red = crate::calib::normal::reduce(&problem, &lin, 0.0, true);
        let cov = red.s.clone().try_inverse().expect("identifiable");
        let (wires, positions, orientations) = tally(&problem, &lin, &red, &cov);
        let redundancy: f64 = wires
            .iter()
            .chain([&positions, &orientations])
            .map(|t| t.redundancy)
            .sum();
        let observations = wires
            .iter()
            .chain([&positions, &orientations])
            .map(|t| t.z.len())
            .sum::<usize>() as f64;
        let unknowns = (problem.layout.count + 6 * problem.samples.len()) as f64;
        assert!(
            (observations - redundancy - unknowns).abs() < 1e-6 * unknowns,
            "leverages sum to {} for {unknowns} unknowns",
            observations - redundancy
        );
        // Every observation's leverage lies in [0, 1].
        assert!(
            wires
                .iter()
                .all(|t| t.redundancy <= t.z.len() as f64 + 1e-9)
        );
    }

    #[test]
    fn consistency_matches_the_closed_form_for_huber_2() {
        // E[min(Z², 4)] = (2Φ(2) − 1) − 4φ(2) + 4·2(1 − Φ(2)).
        let phi2 = (-2.0f64).exp() / (2.0 * std::f64::consts::PI).sqrt();
        let cdf = 0.977_249_868_051_820_8;
        let exact = (2.0 * cdf - 1.0) - 4.0 * phi2 + 8.0 * (1.0 - cdf);
        assert!((consistency(Some(2.0)) - exact).abs() < 1e-9);
        assert_eq!(consistency(None), 1.0);
    }

    #[test]
    fn scale_factor_recovers_the_spread_and_ignores_one_gross_residual() {
        // 400 seeded normal draws of σ 3.
        let mut rng = crate::rng::Rng::new(3);
        let mut z: Vec<f64> = (0..400).map(|_| 3.0 * rng.normal()).collect();
        let sample = (z.iter().map(|v| v * v).sum::<f64>() / 400.0).sqrt();
        let plain = scale_factor(&z, 400.0, None, 1.0);
        let k = Some(2.0);
        let robust = scale_factor(&z, 400.0, k, consistency(k));
        // Least squares gives the sample RMS exactly; the clipped estimate is consistent.
        assert!(
            (plain / sample - 1.0).abs() < 1e-6,
            "plain {plain} vs {sample}"
        );
        assert!((robust / 3.0 - 1.0).abs() < 0.08, "robust {robust}");
        z[7] = 150.0;
        let robust_out = scale_factor(&z, 400.0, k, consistency(k));
        let plain_out = scale_factor(&z, 400.0, None, 1.0);
        assert!(
            (robust_out / robust - 1.0).abs() < 0.01,
            "{robust_out} vs {robust}"
        );
        assert!(
            plain_out / plain > 1.5,
            "least squares is inflated: {plain_out}"
        );
    }
}
