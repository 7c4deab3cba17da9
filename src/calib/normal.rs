//! Normal equations of the calibration problem and the elimination of the pose blocks.
//!
//! Every reading touches one pose and one wire's parameters, so the Gauss–Newton matrix has
//! 6 × 6 pose blocks on its diagonal, a block-diagonal parameter part, and couplings of rank
//! one per reading. The pose blocks are eliminated by Schur complement: for a pose with
//! inverse block `M`, wires `i` and `k` couple their parameters through the scalar
//! `ω_i ω_k g_iᵀ M g_k` times the outer product of their parameter rows. That costs
//! `n² p²/2` per pose instead of the `6 P²` of a dense update.

use std::any::Any;
use std::panic::{self, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Barrier, Mutex, RwLock};

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

use super::parallel::threads_for;
use super::params::LOCAL;

use super::problem::{Linearisation, Problem};

/// The reduced (pose-eliminated) system `S δθ = −b` and what back-substitution needs.
pub struct Reduced {
    pub s: DMatrix<f64>,
    pub b: DVector<f64>,
    /// Inverse of each (damped) pose block.
    pub pose_inverse: Vec<Matrix6<f64>>,
    /// Gradient of each pose block.
    pub pose_gradient: Vec<Vector6<f64>>,
    /// The elimination's per-thread buffers, kept for the next reduction of the same
    /// problem ([`reduce_reusing`]): megabytes that would otherwise be faulted in again.
    scratch: Vec<ChunkPart>,
}

/// Marquardt damping: scale the diagonal by `1 + λ`, keeping a floor so that a direction with
/// no information still gets damped.
fn damp(d: f64, lambda: f64) -> f64 {
    d + lambda * d.max(1e-9)
}

/// One pose block `Σ ω g gᵀ (+ prior)` and its gradient `Σ ω g z (+ prior)`.
pub fn pose_block(
    problem: &Problem,
    lin: &Linearisation,
    j: usize,
    with_pose_prior: bool,
) -> (Matrix6<f64>, Vector6<f64>) {
    let n = problem.wires();
    let mut h = Matrix6::zeros();
    let mut g = Vector6::zeros();
    for row in &lin.rows[j * n..(j + 1) * n] {
        h += row.pose * row.pose.transpose() * row.weight;
        g += row.pose * (row.weight * row.z);
    }
    if with_pose_prior && let Some(pp) = &lin.pose_priors[j] {
        for d in 0..6 {
            h[(d, d)] += pp.weight[d] * pp.inv_sigma[d] * pp.inv_sigma[d];
            g[d] += pp.weight[d] * pp.inv_sigma[d] * pp.z[d];
        }
    }
    (h, g)
}

/// The parameter block `H_θθ` (with priors) and gradient `b_θ`, poses held fixed.
/// `include(j)` selects the samples that take part.
pub fn parameter_system(
    problem: &Problem,
    lin: &Linearisation,
    include: impl Fn(usize) -> bool,
) -> (DMatrix<f64>, DVector<f64>) {
    let p = problem.layout.count;
    let n = problem.wires();
    let mut h = DMatrix::zeros(p, p);
    let mut b = DVector::zeros(p);
    for j in (0..problem.samples.len()).filter(|&j| include(j)) {
        for (i, row) in lin.rows[j * n..(j + 1) * n].iter().enumerate() {
            let start = problem.layout.start[i];
            let pi = problem.layout.free[i].len();
            for v in 0..pi {
                let f = row.weight * row.params[v];
                b[start + v] += f * row.z;
                for u in 0..pi {
                    h[(start + u, start + v)] += f * row.params[u];
                }
            }
        }
    }
    add_parameter_priors(lin, &mut h, &mut b);
    (h, b)
}

fn add_parameter_priors(lin: &Linearisation, h: &mut DMatrix<f64>, b: &mut DVector<f64>) {
    for (k, prior) in lin.param_priors.iter().enumerate() {
        if let Some((z, inv)) = prior {
            h[(k, k)] += inv * inv;
            b[k] += inv * z;
        }
    }
}

/// Build the reduced system with the pose blocks eliminated. `lambda` damps both the pose
/// blocks and the parameter block (Levenberg–Marquardt); 0 gives the undamped system whose
/// inverse is the parameters' covariance.
///
/// The elimination subtracts, for each pair of wires `i ≤ k`, `Σ_j c_ik,j a_ij a_kjᵀ` from
/// their parameter block, with `c_ik,j = ω_i ω_k g_ijᵀ M_j g_kj`. The poses stream past in
/// chunks small enough to stay in cache: per chunk, the pose blocks, their inverses and the
/// couplings `c` are computed pose by pose, then every pair of wires adds the chunk to its
/// own `LOCAL × LOCAL` accumulator (which stays in registers while the chunk streams past).
///
/// Both steps run on the machine's cores ([`threads_for`]): the poses of a chunk are split
/// between the threads, and so are the pairs of wires. Each pair's accumulator sums its poses
/// in pose order whatever the split, and the gradient is reduced in pose order on one
/// thread, so the result is bit-identical run to run and for any number of threads. Memory
/// is bounded by the chunk, not the number of poses.
pub fn reduce(
    problem: &Problem,
    lin: &Linearisation,
    lambda: f64,
    with_pose_priors: bool,
) -> Reduced {
    reduce_on(problem, lin, lambda, with_pose_priors, None, None, None)
}

/// [`reduce`] with the buffers of a `spare` reduced system that is no longer needed (the
/// joint stage reduces once an iteration).
pub fn reduce_reusing(
    problem: &Problem,
    lin: &Linearisation,
    lambda: f64,
    with_pose_priors: bool,
    spare: Option<Reduced>,
) -> Reduced {
    reduce_on(problem, lin, lambda, with_pose_priors, None, None, spare)
}

/// [`reduce`] on `threads` threads (`None`: as many as the work is worth), `chunk` poses at
/// a time (`None`: as many as [`chunk_poses`] allows), reusing the buffers of `spare`.
pub(crate) fn reduce_on(
    problem: &Problem,
    lin: &Linearisation,
    lambda: f64,
    with_pose_priors: bool,
    threads: Option<usize>,
    chunk: Option<usize>,
    spare: Option<Reduced>,
) -> Reduced {
    let p = problem.layout.count;
    let n = problem.wires();
    let samples = problem.samples.len();
    let (mut h, mut b) = parameter_system(problem, lin, |_| true);
    for k in 0..p {
        h[(k, k)] = damp(h[(k, k)], lambda);
    }
    let width = |i: usize| problem.layout.free[i].len();
    // The pairs of wires with free parameters, i ≤ k, in row-major order.
    let pairs: Vec<(usize, usize)> = (0..n)
        .filter(|&i| width(i) > 0)
        .flat_map(|i| (i..n).filter(move |&k| width(k) > 0).map(move |k| (i, k)))
        .collect();
    let threads = threads
        .unwrap_or_else(|| threads_for(samples * pairs.len() * LOCAL * LOCAL))
        .max(1);
    let chunk = chunk
        .unwrap_or_else(|| chunk_poses(n))
        .clamp(1, samples.max(1));
    let (mut scratch, mut pose_inverse, mut pose_gradient) = match spare {
        Some(r) => (r.scratch, r.pose_inverse, r.pose_gradient),
        None => Default::default(),
    };
    // Per thread: its share of a chunk's poses (written by it, then read by all).
    let stride = chunk.div_ceil(threads);
    let parts: Vec<RwLock<ChunkPart>> = (0..threads)
        .map(|_| {
            let part = scratch
                .pop()
                .filter(|p| p.fits(n, pairs.len(), stride))
                .unwrap_or_else(|| ChunkPart::new(n, pairs.len(), stride));
            RwLock::new(part)
        })
        .collect();
    pose_inverse.clear();
    pose_inverse.reserve(samples);
    pose_gradient.clear();
    pose_gradient.reserve(samples);
    // Per thread: the accumulators of its share of the pairs.
    let share = |t: usize| (pairs.len() * t / threads)..(pairs.len() * (t + 1) / threads);
    let barrier = Barrier::new(threads);
    // A panic on one thread must not leave the others waiting at a barrier for ever: each
    // phase runs under `catch_unwind`, after a failure every thread still meets the
    // barriers but does no more work, and the first panic is raised again at the end.
    let failed = AtomicBool::new(false);
    let first_panic: Mutex<Option<Box<dyn Any + Send>>> = Mutex::new(None);
    let guarded = |phase: &mut dyn FnMut()| {
        if failed.load(Ordering::Relaxed) {
            return;
        }
        if let Err(e) = panic::catch_unwind(AssertUnwindSafe(phase)) {
            failed.store(true, Ordering::Relaxed);
            first_panic
                .lock()
                .unwrap_or_else(|poisoned| poisoned.into_inner())
                .get_or_insert(e);
        }
    };
    let mut accumulators: Vec<Vec<[[f64; LOCAL]; LOCAL]>> = Vec::with_capacity(threads);
    let work = |t: usize, collect: &mut dyn FnMut(&ChunkPart)| {
        let mine = share(t);
        let mut acc = vec![[[0.0; LOCAL]; LOCAL]; mine.len()];
        for first in (0..samples).step_by(chunk) {
            let len = chunk.min(samples - first);
            let poses = (first + len * t / threads)..(first + len * (t + 1) / threads);
            guarded(&mut || {
                let mut part = parts[t].write().expect("no thread panics while holding it");
                part.fill(
                    problem,
                    lin,
                    lambda,
                    with_pose_priors,
                    &pairs,
                    poses.clone(),
                );
            });
            barrier.wait();
            guarded(&mut || {
                let read: Vec<_> = parts
                    .iter()
                    .map(|p| p.read().expect("no thread panics while holding it"))
                    .collect();
                for (a, q) in acc.iter_mut().zip(mine.clone()) {
                    let (i, k) = pairs[q];
                    for part in &read {
                        let c = &part.coupling[q * part.stride..q * part.stride + part.len];
                        pair_block(
                            a,
                            (width(i), width(k)),
                            &part.by_wire[i * part.stride..i * part.stride + part.len],
                            &part.by_wire[k * part.stride..k * part.stride + part.len],
                            c,
                        );
                    }
                }
                if t == 0 {
                    for part in &read {
                        collect(part);
                    }
                }
            });
            barrier.wait();
        }
        acc
    };
    let mut collect = |part: &ChunkPart| {
        for (o, j) in part.poses.clone().enumerate() {
            for (i, row) in lin.rows[j * n..(j + 1) * n].iter().enumerate() {
                let si = problem.layout.start[i];
                let bi = part.b_coupling[o * n + i];
                for u in 0..width(i) {
                    b[si + u] -= bi * row.params[u];
                }
            }
        }
        pose_inverse.extend_from_slice(&part.pose_inverse[..part.len]);
        pose_gradient.extend_from_slice(&part.pose_gradient[..part.len]);
    };
    if threads == 1 {
        accumulators.push(work(0, &mut collect));
    } else {
        std::thread::scope(|scope| {
            let others: Vec<_> = (1..threads)
                .map(|t| {
                    let work = &work;
                    scope.spawn(move || work(t, &mut |_| {}))
                })
                .collect();
            accumulators.push(work(0, &mut collect));
            for o in others {
                accumulators.push(o.join().expect("a reduction thread panicked"));
            }
        });
    }
    if let Some(e) = first_panic
        .into_inner()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
    {
        panic::resume_unwind(e);
    }
    for (q, acc) in accumulators.iter().flatten().enumerate() {
        let (i, k) = pairs[q];
        let (si, sk) = (problem.layout.start[i], problem.layout.start[k]);
        for v in 0..width(k) {
            for u in 0..width(i) {
                h[(si + u, sk + v)] -= acc[v][u];
            }
        }
    }
    // Only blocks with row wire ≤ column wire were updated: mirror them.
    for c in 0..p {
        for r in (c + 1)..p {
            h[(r, c)] = h[(c, r)];
        }
    }
    Reduced {
        s: h,
        b,
        pose_inverse,
        pose_gradient,
        scratch: parts
            .into_iter()
            .map(|p| {
                p.into_inner()
                    .unwrap_or_else(|poisoned| poisoned.into_inner())
            })
            .collect(),
    }
}

/// Poses per chunk of the elimination: as many as about 16 MB of couplings and parameter
/// rows hold (all of them, up to a few thousand poses of 32 wires). Every chunk costs the
/// threads two meetings, which on a loaded machine wait for a descheduled thread: few and
/// large chunks, with memory still bounded by the chunk.
fn chunk_poses(wires: usize) -> usize {
    let pairs = wires * (wires + 1) / 2;
    let per_pose = pairs * std::mem::size_of::<f64>() + wires * std::mem::size_of::<[f64; LOCAL]>();
    ((16 << 20) / per_pose.max(1)).max(64)
}

/// One thread's share of a chunk of poses, as the pairs of wires read it.
struct ChunkPart {
    poses: std::ops::Range<usize>,
    len: usize,
    /// Capacity per pair and per wire.
    stride: usize,
    /// `c_ik,j` per pair (in `pairs` order), pose-contiguous.
    coupling: Vec<f64>,
    /// Each wire's parameter rows, pose-contiguous.
    by_wire: Vec<[f64; LOCAL]>,
    /// `ω_i g_ijᵀ M_j g_j` per pose and wire: its share of the reduced gradient.
    b_coupling: Vec<f64>,
    pose_inverse: Vec<Matrix6<f64>>,
    pose_gradient: Vec<Vector6<f64>>,
}

impl ChunkPart {
    fn new(wires: usize, pairs: usize, stride: usize) -> ChunkPart {
        ChunkPart {
            poses: 0..0,
            len: 0,
            stride,
            coupling: vec![0.0; pairs * stride],
            by_wire: vec![[0.0; LOCAL]; wires * stride],
            b_coupling: vec![0.0; wires * stride],
            pose_inverse: vec![Matrix6::zeros(); stride],
            pose_gradient: vec![Vector6::zeros(); stride],
        }
    }

    /// Whether this part has the shape [`ChunkPart::new`] would give (every slot a chunk
    /// uses is written before it is read, so a reused part needs no clearing).
    fn fits(&self, wires: usize, pairs: usize, stride: usize) -> bool {
        self.stride == stride
            && self.coupling.len() == pairs * stride
            && self.by_wire.len() == wires * stride
    }

    /// Eliminate the poses `poses`: their inverse blocks, gradients and couplings.
    fn fill(
        &mut self,
        problem: &Problem,
        lin: &Linearisation,
        lambda: f64,
        with_pose_priors: bool,
        pairs: &[(usize, usize)],
        poses: std::ops::Range<usize>,
    ) {
        let n = problem.wires();
        let stride = self.stride;
        self.len = poses.len();
        self.poses = poses.clone();
        let mut mg = [Vector6::zeros(); MAX_WIRES_ON_STACK];
        let mut mg_heap = Vec::new();
        let mg: &mut [Vector6<f64>] = if n <= MAX_WIRES_ON_STACK {
            &mut mg[..n]
        } else {
            mg_heap.resize(n, Vector6::zeros());
            &mut mg_heap
        };
        for (o, j) in poses.enumerate() {
            let (mut hxx, gx) = pose_block(problem, lin, j, with_pose_priors);
            for d in 0..6 {
                hxx[(d, d)] = damp(hxx[(d, d)], lambda);
            }
            let m = invert6(&hxx);
            let rows = &lin.rows[j * n..(j + 1) * n];
            for (k, row) in rows.iter().enumerate() {
                mg[k] = m * row.pose * row.weight;
                self.by_wire[k * stride + o] = row.params;
            }
            let t = m * gx;
            for (i, ri) in rows.iter().enumerate() {
                self.b_coupling[o * n + i] = (ri.pose * ri.weight).dot(&t);
            }
            for (q, &(i, k)) in pairs.iter().enumerate() {
                let ri = &rows[i];
                self.coupling[q * stride + o] = (ri.pose * ri.weight).dot(&mg[k]);
            }
            self.pose_inverse[o] = m;
            self.pose_gradient[o] = gx;
        }
    }
}

/// Wires whose per-pose scratch lives on the stack.
const MAX_WIRES_ON_STACK: usize = 64;

/// Adds `Σ_j c_j a_ij a_kjᵀ` for wires `i` and `k` (`pi` and `pk` free parameters) over a
/// run of poses to `acc` (column-major). This is the innermost loop of the whole
/// calibration: two wires with the same number of free parameters (the usual case) run a
/// loop of exactly that width, and on x86-64 it runs with fused multiply-adds where the
/// processor has them (checked at run time). Every slot sums its poses in the same order
/// whatever the width.
fn pair_block(
    acc: &mut [[f64; LOCAL]; LOCAL],
    (pi, pk): (usize, usize),
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: &[f64],
) {
    #[cfg(target_arch = "x86_64")]
    {
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the processor supports the features `pair_block_fma` is compiled for.
            return unsafe { pair_block_fma(acc, (pi, pk), a_i, a_k, c) };
        }
    }
    by_width(acc, (pi, pk), a_i, a_k, c, |f, a, s| s + f * a)
}

/// The same loop compiled for AVX2 + FMA (the body is inlined here, so it gets the features).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn pair_block_fma(
    acc: &mut [[f64; LOCAL]; LOCAL],
    widths: (usize, usize),
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: &[f64],
) {
    by_width(acc, widths, a_i, a_k, c, |f, a, s| f.mul_add(a, s))
}

/// [`accumulate`] at the pair's width where both wires share it, else at the full width.
#[inline(always)]
fn by_width(
    acc: &mut [[f64; LOCAL]; LOCAL],
    (pi, pk): (usize, usize),
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: &[f64],
    madd: impl Fn(f64, f64, f64) -> f64,
) {
    match (pi, pk) {
        (3, 3) => accumulate::<3>(acc, a_i, a_k, c, madd),
        (4, 4) => accumulate::<4>(acc, a_i, a_k, c, madd),
        (6, 6) => accumulate::<6>(acc, a_i, a_k, c, madd),
        (7, 7) => accumulate::<7>(acc, a_i, a_k, c, madd),
        (8, 8) => accumulate::<8>(acc, a_i, a_k, c, madd),
        _ => accumulate::<LOCAL>(acc, a_i, a_k, c, madd),
    }
}

/// `acc[v][u] = madd(c_j a_k[v], a_i[u], acc[v][u])` over the poses, for `u, v < W`;
/// `madd` is a plain multiply-add or a fused one (without hardware FMA, `mul_add` would
/// call a slow library routine). The accumulator is copied into a local so that it stays
/// in registers.
#[inline(always)]
fn accumulate<const W: usize>(
    out: &mut [[f64; LOCAL]; LOCAL],
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: &[f64],
    madd: impl Fn(f64, f64, f64) -> f64,
) {
    let mut acc = [[0.0; W]; W];
    for (v, col) in acc.iter_mut().enumerate() {
        col.copy_from_slice(&out[v][..W]);
    }
    for ((&cj, ai), ak) in c.iter().zip(a_i).zip(a_k) {
        for (col, &akv) in acc.iter_mut().zip(&ak[..W]) {
            let f = cj * akv;
            for (slot, &aiu) in col.iter_mut().zip(&ai[..W]) {
                *slot = madd(f, aiu, *slot);
            }
        }
    }
    for (v, col) in acc.iter().enumerate() {
        out[v][..W].copy_from_slice(col);
    }
}

/// Pose steps for a parameter step: `δx_j = −M_j (g_j + H_xθ,j δθ)`.
pub fn back_substitute(
    problem: &Problem,
    lin: &Linearisation,
    red: &Reduced,
    dtheta: &DVector<f64>,
) -> Vec<Vector6<f64>> {
    let n = problem.wires();
    (0..problem.samples.len())
        .map(|j| {
            let mut g = red.pose_gradient[j];
            for (i, row) in lin.rows[j * n..(j + 1) * n].iter().enumerate() {
                let si = problem.layout.start[i];
                let pi = problem.layout.free[i].len();
                let a_dot: f64 = (0..pi).map(|u| row.params[u] * dtheta[si + u]).sum();
                g += row.pose * (row.weight * a_dot);
            }
            -(red.pose_inverse[j] * g)
        })
        .collect()
}

fn invert6(h: &Matrix6<f64>) -> Matrix6<f64> {
    match h.cholesky() {
        Some(c) => c.inverse(),
        None => pseudo_inverse(&DMatrix::from_column_slice(6, 6, h.as_slice()))
            .fixed_view::<6, 6>(0, 0)
            .into_owned(),
    }
}

/// Relative eigenvalue below which a direction counts as carrying no information.
pub const RANK_TOLERANCE: f64 = 1e-12;

/// Minimum-norm solution of `H x = r` for a symmetric positive semi-definite `H`, and
/// whether `H` was singular (a direction the data does not determine is left unchanged).
pub fn solve_psd(h: &DMatrix<f64>, r: &DVector<f64>) -> (DVector<f64>, bool) {
    if let Some(l) = super::dense::cholesky(h) {
        let x = super::dense::solve(&l, r);
        if x.iter().all(|v| v.is_finite()) {
            return (x, false);
        }
    }
    (pseudo_inverse(h) * r, true)
}

/// Pseudo-inverse of a symmetric positive semi-definite matrix.
pub fn pseudo_inverse(h: &DMatrix<f64>) -> DMatrix<f64> {
    let eig = h.clone().symmetric_eigen();
    let max = eig.eigenvalues.iter().cloned().fold(0.0, f64::max);
    let mut inv = DMatrix::zeros(h.nrows(), h.ncols());
    for (k, &l) in eig.eigenvalues.iter().enumerate() {
        if l > RANK_TOLERANCE * max && l > 0.0 {
            let v = eig.eigenvectors.column(k);
            inv += v * v.transpose() / l;
        }
    }
    inv
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::calib::synth::{self, Noise};
    use crate::calib::{Layout, Loss, PoseSigma, problem};
    use crate::profile::Profile;
    use crate::rng::Rng;
    use nalgebra::{Matrix6xX, Vector3};

    /// The lab robot, 300 noisy poses (half with an external pose), every parameter free,
    /// linearised a little off the truth and with a robust loss so that weights vary.
    pub(crate) fn lab_linearisation() -> (Problem, Linearisation) {
        let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/lab-8x4m.yaml");
        let profile = Profile::load(&path).expect("shipped profile");
        let truth = profile.robot.clone();
        let mut rng = Rng::new(16);
        let poses = synth::poses_in_box(
            &truth,
            Vector3::new(0.0, 0.0, 1.5),
            Vector3::new(0.8, 0.8, 0.5),
            0.2,
            300,
            &mut rng,
        );
        let samples = poses
            .iter()
            .enumerate()
            .map(|(j, p)| {
                let external = (j % 2 == 0).then_some((1e-3, 2e-3));
                let noise = Noise {
                    reading: 1e-3,
                    external,
                };
                synth::sample(&truth, &format!("p{j}"), p, &noise, &mut rng).unwrap()
            })
            .collect();
        let layout =
            Layout::parse("anchors,attachments,axes,radii,offsets", &profile.robot).unwrap();
        let problem = Problem::builder(&profile)
            .samples(samples)
            .free(layout)
            .pose_sigma(PoseSigma::new(1e-3, 2e-3).unwrap())
            .loss(Loss::DEFAULT)
            .build()
            .unwrap();
        let mut est = problem::Estimate {
            robot: problem.nominal.clone(),
            poses: poses.clone(),
        };
        for w in &mut est.robot.wires {
            w.anchor += Vector3::new(0.01, -0.004, 0.002);
            w.offset += 0.002;
        }
        let lin = problem::linearise(&problem, &est).unwrap();
        (problem, lin)
    }

    #[test]
    fn the_reduction_is_bit_identical_for_any_number_of_threads() {
        let (problem, lin) = lab_linearisation();
        let one = reduce_on(&problem, &lin, 1e-3, true, Some(1), None, None);
        // Chunks of 7 poses: the accumulators and the pose order carried across chunks
        // (the default chunk holds every pose of this small problem).
        for chunk in [None, Some(7)] {
            for threads in [1, 2, 3, 7] {
                let many = reduce_on(&problem, &lin, 1e-3, true, Some(threads), chunk, None);
                let what = format!("{threads} threads, chunk {chunk:?}");
                assert_eq!(one.s, many.s, "{what}");
                assert_eq!(one.b, many.b, "{what}");
                assert_eq!(one.pose_inverse, many.pose_inverse, "{what}");
                assert_eq!(one.pose_gradient, many.pose_gradient, "{what}");
                // Reusing the buffers of another reduction (other damping, so every buffer
                // holds other values) changes nothing either.
                let stale = reduce_on(&problem, &lin, 0.5, false, Some(threads), chunk, None);
                let reused = reduce_on(
                    &problem,
                    &lin,
                    1e-3,
                    true,
                    Some(threads),
                    chunk,
                    Some(stale),
                );
                assert_eq!(one.s, reused.s, "{what}, reused");
                assert_eq!(one.b, reused.b, "{what}, reused");
                assert_eq!(one.pose_inverse, reused.pose_inverse, "{what}, reused");
                assert_eq!(one.pose_gradient, reused.pose_gradient, "{what}, reused");
            }
        }
    }

    #[test]
    fn the_reduction_matches_the_dense_schur_complement() {
        let (problem, lin) = lab_linearisation();
        let red = reduce_on(&problem, &lin, 0.0, true, Some(2), Some(7), None);
        // S = H_θθ − Σ_j H_θx,j H_xx,j⁻¹ H_xθ,j and b = b_θ − Σ_j H_θx,j H_xx,j⁻¹ g_j, built
        // from dense per-pose blocks.
        let (mut s, mut b) = parameter_system(&problem, &lin, |_| true);
        let n = problem.wires();
        let p = problem.layout.count;
        for j in 0..problem.samples.len() {
            let (hxx, gx) = pose_block(&problem, &lin, j, true);
            let mut hxt = Matrix6xX::zeros(p);
            for (i, row) in lin.rows[j * n..(j + 1) * n].iter().enumerate() {
                let start = problem.layout.start[i];
                for u in 0..problem.layout.free[i].len() {
                    let col = row.pose * (row.weight * row.params[u]);
                    let mut target = hxt.column_mut(start + u);
                    target += col;
                }
            }
            let m = hxx.try_inverse().unwrap();
            s -= hxt.transpose() * m * &hxt;
            b -= hxt.transpose() * (m * gx);
        }
        let scale = s.amax();
        assert!(
            (&red.s - &s).amax() < 1e-9 * scale,
            "{}",
            (&red.s - &s).amax()
        );
        assert!((&red.b - &b).amax() < 1e-9 * b.amax().max(1.0));
    }
}
