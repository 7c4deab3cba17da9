//! Normal equations of the calibration problem and the elimination of the pose blocks.
//!
//! Every reading touches one pose and one wire's parameters, so the Gauss–Newton matrix has
//! 6 × 6 pose blocks on its diagonal, a block-diagonal parameter part, and couplings of rank
//! one per reading. The pose blocks are eliminated by Schur complement: for a pose with
//! inverse block `M`, wires `i` and `k` couple their parameters through the scalar
//! `ω_i ω_k g_iᵀ M g_k` times the outer product of their parameter rows. That costs
//! `n² p²/2` per pose instead of the `6 P²` of a dense update.
//!
//! One file because it is one algorithm: the elimination's lanes and chunks, the per-pose
//! fill and the pair kernels (AVX-512, AVX2, plain) share one data layout that only makes
//! sense read together; the tests are the last eighth.

use nalgebra::{DMatrix, DVector, Matrix6, Vector6};

use super::parallel::{run_blocks, share, threads_for};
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
///
/// Each wire's block is summed in a small local accumulator (the blocks of all wires stay in
/// the first-level cache while the rows stream past once), then written into the matrix:
/// every entry still sums its samples in sample order, from zero.
pub fn parameter_system(
    problem: &Problem,
    lin: &Linearisation,
    include: impl Fn(usize) -> bool,
) -> (DMatrix<f64>, DVector<f64>) {
    let p = problem.layout.count;
    let n = problem.wires();
    let mut blocks = vec![([[0.0; LOCAL]; LOCAL], [0.0; LOCAL]); n];
    for j in (0..problem.samples.len()).filter(|&j| include(j)) {
        for ((row, (block, grad)), free) in lin.rows[j * n..(j + 1) * n]
            .iter()
            .zip(blocks.iter_mut())
            .zip(&problem.layout.free)
        {
            let a = &row.params[..free.len()];
            for ((column, g), &av) in block.iter_mut().zip(grad.iter_mut()).zip(a) {
                let f = row.weight * av;
                *g += f * row.z;
                for (slot, &au) in column.iter_mut().zip(a) {
                    *slot += f * au;
                }
            }
        }
    }
    let mut h = DMatrix::zeros(p, p);
    let mut b = DVector::zeros(p);
    for (i, (block, grad)) in blocks.iter().enumerate() {
        let start = problem.layout.start[i];
        for v in 0..problem.layout.free[i].len() {
            b[start + v] = grad[v];
            for u in 0..problem.layout.free[i].len() {
                h[(start + u, start + v)] = block[v][u];
            }
        }
    }
    add_parameter_priors(lin, &mut h, &mut b);
    (h, b)
}

/// The diagonal of `H_θθ` (priors excluded): what the damping of the reduced system scales.
fn parameter_diagonal(problem: &Problem, lin: &Linearisation) -> Vec<f64> {
    let n = problem.wires();
    let mut d = vec![0.0; problem.layout.count];
    for rows in lin.rows.chunks(n.max(1)) {
        for (i, row) in rows.iter().enumerate() {
            let start = problem.layout.start[i];
            for u in 0..problem.layout.free[i].len() {
                d[start + u] += row.weight * row.params[u] * row.params[u];
            }
        }
    }
    d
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
/// The elimination adds, for each pair of wires `i ≤ k`, `−Σ_j c_ik,j a_ij a_kjᵀ` to their
/// parameter block, with `c_ik,j = ω_i ω_k g_ijᵀ M_j g_kj` (and a reading's own `ω a aᵀ` to
/// its wire's diagonal pair). The poses stream past in chunks small enough to stay in cache:
/// per chunk, the pose blocks, their inverses and the couplings `c` are computed pose by
/// pose, then every pair of wires adds the chunk to its own `LOCAL × LOCAL` accumulator
/// (which stays in registers while the chunk streams past).
///
/// The poses are split into [`LANES`] contiguous lanes, each summed on its own into its own
/// accumulators, and the lanes are added in lane order at the end. The machine's cores
/// ([`threads_for`]) take the lanes one after another and never wait for each other, and the
/// result does not depend on which took which: bit-identical run to run and for any number of
/// threads.
/// Memory is bounded by the chunk and the lanes' accumulators, not the number of poses.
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
    let width = |i: usize| problem.layout.free[i].len();
    // The pairs of wires with free parameters, i ≤ k, in row-major order.
    let pairs: Vec<(usize, usize)> = (0..n)
        .filter(|&i| width(i) > 0)
        .flat_map(|i| (i..n).filter(move |&k| width(k) > 0).map(move |k| (i, k)))
        .collect();
    let lanes = LANES.min(samples).max(1);
    let threads = threads
        .unwrap_or_else(|| threads_for(samples * pairs.len() * LOCAL * LOCAL))
        .clamp(1, lanes);
    let chunk = chunk.unwrap_or(CHUNK).clamp(1, samples.max(1));
    let of = Eliminated {
        problem,
        lin,
        lambda,
        with_pose_priors,
        has_params: (0..n).map(|i| width(i) > 0).collect(),
    };
    let (mut scratch, mut pose_inverse, mut pose_gradient) = match spare {
        Some(r) => (r.scratch, r.pose_inverse, r.pose_gradient),
        None => Default::default(),
    };
    let mut parts: Vec<ChunkPart> = (0..threads)
        .map(|_| {
            scratch
                .pop()
                .filter(|part| part.fits(n, pairs.len(), chunk))
                .unwrap_or_else(|| ChunkPart::new(n, pairs.len(), chunk))
        })
        .collect();
    pose_inverse.clear();
    pose_inverse.resize(samples, Matrix6::zeros());
    pose_gradient.clear();
    pose_gradient.resize(samples, Vector6::zeros());
    // One lane: its poses in chunks, each pair's accumulator and the gradient summed in pose
    // order, the poses' inverse blocks and gradients written to their slots.
    let run_lane = |part: &mut ChunkPart,
                    poses: std::ops::Range<usize>,
                    inverse: &mut [Matrix6<f64>],
                    gradient: &mut [Vector6<f64>]|
     -> Lane {
        // A spare lane's buffers (fresh ones would be faulted in page by page). Its
        // accumulators are not zeroed: the first chunk writes them instead of adding to
        // them (zeroing them took a twentieth of the paper scenario's time).
        let mut lane = part.spare_lanes.pop().unwrap_or_default();
        if lane.acc.len() != pairs.len() || poses.is_empty() {
            lane.acc.clear();
            lane.acc.resize(pairs.len(), [[0.0; LOCAL]; LOCAL]);
        }
        lane.b.clear();
        lane.b.resize(p, 0.0);
        for first in poses.clone().step_by(chunk) {
            let these = first..(first + chunk).min(poses.end);
            part.fill(&of, these.clone());
            let len = these.len();
            let fresh = first == poses.start;
            for (q, (a, &(i, k))) in lane.acc.iter_mut().zip(&pairs).enumerate() {
                pair_block(
                    a,
                    fresh,
                    (width(i), width(k)),
                    &part.by_wire[i * chunk..i * chunk + len],
                    &part.by_wire[k * chunk..k * chunk + len],
                    (
                        &part.coupling[q * COUPLING_BLOCK..],
                        pairs.len() * COUPLING_BLOCK,
                    ),
                );
            }
            for o in 0..len {
                for i in 0..n {
                    let si = problem.layout.start[i];
                    let beta = part.b_coupling[o * n + i];
                    let a = &part.by_wire[i * chunk + o][..width(i)];
                    for (slot, &au) in lane.b[si..].iter_mut().zip(a) {
                        *slot += beta * au;
                    }
                }
            }
            let at = first - poses.start;
            inverse[at..at + len].copy_from_slice(&part.pose_inverse[..len]);
            gradient[at..at + len].copy_from_slice(&part.pose_gradient[..len]);
        }
        lane
    };
    // Each lane with its poses' slots; the threads take the lanes one after another.
    let mut results: Vec<Option<Lane>> = (0..lanes).map(|_| None).collect();
    {
        let mut jobs = Vec::with_capacity(lanes);
        let (mut inverse, mut gradient) = (&mut pose_inverse[..], &mut pose_gradient[..]);
        for (l, out) in results.iter_mut().enumerate() {
            let poses = share(samples, l, lanes);
            let (inv, inv_rest) = inverse.split_at_mut(poses.len());
            let (grad, grad_rest) = gradient.split_at_mut(poses.len());
            (inverse, gradient) = (inv_rest, grad_rest);
            jobs.push((poses, inv, grad, out));
        }
        run_blocks(&mut parts, jobs, |part, (poses, inv, grad, out): Job| {
            *out = Some(run_lane(part, poses, inv, grad));
        });
    }
    let results: Vec<Lane> = results.into_iter().flatten().collect();
    let mut h = DMatrix::zeros(p, p);
    let mut b = DVector::zeros(p);
    // `H_θθ` itself is summed with the couplings: a reading's own block enters its wire's
    // diagonal pair with the weight `ω − c_ii` (and its gradient with `ω z − β`), so the
    // rows stream past once. Only the damping needs the diagonal of `H_θθ` on its own.
    if lambda != 0.0 {
        for (k, d) in parameter_diagonal(problem, lin).into_iter().enumerate() {
            h[(k, k)] = damp(d, lambda) - d;
        }
    }
    add_parameter_priors(lin, &mut h, &mut b);
    for lane in &results {
        for (acc, &(i, k)) in lane.acc.iter().zip(&pairs) {
            let (si, sk) = (problem.layout.start[i], problem.layout.start[k]);
            for v in 0..width(k) {
                for u in 0..width(i) {
                    h[(si + u, sk + v)] -= acc[v][u];
                }
            }
        }
        for (bk, lb) in b.iter_mut().zip(&lane.b) {
            *bk += lb;
        }
    }
    // Only blocks with row wire ≤ column wire were updated: mirror them.
    for c in 0..p {
        for r in (c + 1)..p {
            h[(r, c)] = h[(c, r)];
        }
    }
    for (k, lane) in results.into_iter().enumerate() {
        let t = k % parts.len();
        parts[t].spare_lanes.push(lane);
    }
    Reduced {
        s: h,
        b,
        pose_inverse,
        pose_gradient,
        scratch: parts,
    }
}

/// The poses are summed in this many lanes, whatever the number of threads (see [`reduce`]):
/// enough that the threads share them out evenly when one of them starts late.
const LANES: usize = 8;

/// Poses per chunk of the elimination: their couplings and parameter rows stay in the
/// second-level cache while every pair of wires reads them (about 400 kB with 32 wires).
const CHUNK: usize = 64;

/// What the poses are eliminated from: the linearised problem, the damping, and whether
/// the external poses' priors take part.
struct Eliminated<'a> {
    problem: &'a Problem,
    lin: &'a Linearisation,
    lambda: f64,
    with_pose_priors: bool,
    /// Per wire: whether it has free parameters (takes part in the pairs).
    has_params: Vec<bool>,
}

/// One lane: its poses, their slots of the pose inverses and gradients, and where its sums go.
type Job<'a> = (
    std::ops::Range<usize>,
    &'a mut [Matrix6<f64>],
    &'a mut [Vector6<f64>],
    &'a mut Option<Lane>,
);

/// Poses whose couplings lie side by side (one cache line).
const COUPLING_BLOCK: usize = 8;

/// One lane's share of the reduced system: per pair of wires, and of the gradient.
#[derive(Default)]
struct Lane {
    acc: Vec<[[f64; LOCAL]; LOCAL]>,
    b: Vec<f64>,
}

/// One chunk of poses as the pairs of wires read it (a thread's buffers, reused chunk after
/// chunk and, through [`Reduced`], reduction after reduction).
struct ChunkPart {
    /// Capacity per pair and per wire.
    stride: usize,
    /// `c_ik,j` in blocks of [`COUPLING_BLOCK`] poses: per block, per pair (in `pairs`
    /// order), its poses side by side. A pose's couplings are written within one block
    /// (which stays in the first-level cache), and a pair reads a block's poses together.
    coupling: Vec<f64>,
    /// Each wire's parameter rows, pose-contiguous.
    by_wire: Vec<[f64; LOCAL]>,
    /// `ω_i z_ij − ω_i g_ijᵀ M_j g_j` per pose and wire: its reading's weight in the reduced
    /// gradient.
    b_coupling: Vec<f64>,
    pose_inverse: Vec<Matrix6<f64>>,
    pose_gradient: Vec<Vector6<f64>>,
    /// One pose's `ω_i g_i` per wire, `M ω_k g_k` by dimension then wire, and one wire's
    /// couplings to the wires after it.
    weighted: Vec<[f64; 6]>,
    moved: Vec<f64>,
    row_coupling: Vec<f64>,
    /// The lanes this thread summed last time, their buffers kept for the next reduction.
    spare_lanes: Vec<Lane>,
}

impl ChunkPart {
    fn new(wires: usize, pairs: usize, stride: usize) -> ChunkPart {
        ChunkPart {
            stride,
            coupling: vec![0.0; pairs * stride.next_multiple_of(COUPLING_BLOCK)],
            by_wire: vec![[0.0; LOCAL]; wires * stride],
            b_coupling: vec![0.0; wires * stride],
            pose_inverse: vec![Matrix6::zeros(); stride],
            pose_gradient: vec![Vector6::zeros(); stride],
            weighted: Vec::new(),
            moved: Vec::new(),
            row_coupling: Vec::new(),
            spare_lanes: Vec::new(),
        }
    }

    /// Whether this part has the shape [`ChunkPart::new`] would give (every slot a chunk
    /// uses is written before it is read, so a reused part needs no clearing).
    fn fits(&self, wires: usize, pairs: usize, stride: usize) -> bool {
        self.stride == stride
            && self.coupling.len() == pairs * stride.next_multiple_of(COUPLING_BLOCK)
            && self.by_wire.len() == wires * stride
    }

    /// Eliminate the poses `poses`: their inverse blocks, gradients and couplings. With
    /// fused multiply-adds where the processor has them (checked at run time).
    fn fill(&mut self, of: &Eliminated, poses: std::ops::Range<usize>) {
        #[cfg(target_arch = "x86_64")]
        {
            if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
                // SAFETY: the processor supports the features `fill_fma` is compiled for.
                return unsafe { self.fill_fma(of, poses) };
            }
        }
        self.fill_with(of, poses, |f, a, s| s + f * a)
    }

    /// [`ChunkPart::fill`] compiled for AVX2 + FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    fn fill_fma(&mut self, of: &Eliminated, poses: std::ops::Range<usize>) {
        self.fill_with(of, poses, |f, a, s| f.mul_add(a, s))
    }

    /// Per pose: the weighted pose rows `ω_i g_i`, the pose block `Σ ω g gᵀ` and gradient,
    /// its inverse `M`, then `M ω_k g_k` for every wire, laid out by pose dimension so that
    /// each wire's couplings to all the wires after it are one vectorised loop:
    /// `c_ik = Σ_d (ω_i g_i)_d (M ω_k g_k)_d`.
    #[inline(always)]
    fn fill_with(
        &mut self,
        of: &Eliminated,
        poses: std::ops::Range<usize>,
        madd: impl Fn(f64, f64, f64) -> f64,
    ) {
        let &Eliminated {
            problem,
            lin,
            lambda,
            with_pose_priors,
            ref has_params,
        } = of;
        let n = problem.wires();
        let stride = self.stride;
        self.weighted.resize(n, [0.0; 6]);
        self.moved.resize(6 * n, 0.0);
        self.row_coupling.resize(n, 0.0);
        let pairs = self.coupling.len() / stride.next_multiple_of(COUPLING_BLOCK).max(1);
        for (o, j) in poses.enumerate() {
            let rows = &lin.rows[j * n..(j + 1) * n];
            let mut hxx = Matrix6::zeros();
            let mut gx = Vector6::zeros();
            for (row, wg) in rows.iter().zip(self.weighted.iter_mut()) {
                let g = &row.pose;
                for d in 0..6 {
                    wg[d] = row.weight * g[d];
                }
                let z = row.z;
                for v in 0..6 {
                    gx[v] = madd(wg[v], z, gx[v]);
                    for u in v..6 {
                        hxx[(u, v)] = madd(wg[u], g[v], hxx[(u, v)]);
                    }
                }
            }
            for v in 0..6 {
                for u in (v + 1)..6 {
                    hxx[(v, u)] = hxx[(u, v)];
                }
            }
            if with_pose_priors && let Some(pp) = &lin.pose_priors[j] {
                for d in 0..6 {
                    hxx[(d, d)] += pp.weight[d] * pp.inv_sigma[d] * pp.inv_sigma[d];
                    gx[d] += pp.weight[d] * pp.inv_sigma[d] * pp.z[d];
                }
            }
            for d in 0..6 {
                hxx[(d, d)] = damp(hxx[(d, d)], lambda);
            }
            let m = invert6(&hxx);
            let t = m * gx;
            for (k, (row, wg)) in rows.iter().zip(&self.weighted).enumerate() {
                // M ω_k g_k, dimension-major; the gradient's share `ω z − ω gᵀ M g_x`.
                let mut beta = 0.0;
                for d in 0..6 {
                    let mut acc = 0.0;
                    for e in 0..6 {
                        acc = madd(m[(d, e)], wg[e], acc);
                    }
                    self.moved[d * n + k] = acc;
                    beta = madd(wg[d], t[d], beta);
                }
                self.b_coupling[o * n + k] = row.weight * row.z - beta;
                self.by_wire[k * stride + o] = row.params;
            }
            let mut q = 0;
            for i in (0..n).filter(|&i| has_params[i]) {
                let w = self.weighted[i];
                let c = &mut self.row_coupling[i..];
                let m: [&[f64]; 6] = std::array::from_fn(|d| &self.moved[d * n + i..(d + 1) * n]);
                for (k, c) in c.iter_mut().enumerate() {
                    let mut acc = w[0] * m[0][k];
                    for d in 1..6 {
                        acc = madd(w[d], m[d][k], acc);
                    }
                    *c = acc;
                }
                // The wire's own block enters with the reading's weight: `c_ii − ω_i`.
                c[0] -= rows[i].weight;
                // Pose o's coupling of pair q (see `coupling`).
                let base = (o / COUPLING_BLOCK) * pairs * COUPLING_BLOCK + o % COUPLING_BLOCK;
                for (k, &cik) in c.iter().enumerate() {
                    if has_params[i + k] {
                        self.coupling[base + q * COUPLING_BLOCK] = cik;
                        q += 1;
                    }
                }
            }
            self.pose_inverse[o] = m;
            self.pose_gradient[o] = gx;
        }
    }
}

/// Adds `Σ_j c_j a_ij a_kjᵀ` for wires `i` and `k` (`pi` and `pk` free parameters) over a
/// run of poses to `acc` (column-major), or, `fresh`, writes it there (the slots of the
/// pair's width, as if added to zeros). This is the innermost loop of the whole
/// calibration: two wires with the same number of free parameters (the usual case) run a
/// loop of exactly that width, and on x86-64 it runs with fused multiply-adds where the
/// processor has them (checked at run time). Every slot sums its poses in the same order
/// whatever the width. `c` holds the couplings in blocks of [`COUPLING_BLOCK`] poses,
/// `stride` apart.
fn pair_block(
    acc: &mut [[f64; LOCAL]; LOCAL],
    fresh: bool,
    (pi, pk): (usize, usize),
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: (&[f64], usize),
) {
    #[cfg(target_arch = "x86_64")]
    {
        if pi == pk && pi <= 8 && std::is_x86_feature_detected!("avx512f") {
            // SAFETY: the processor supports the features `pair_block_avx512` is compiled for.
            return unsafe { pair_block_avx512(acc, fresh, pi, a_i, a_k, c) };
        }
        if std::is_x86_feature_detected!("avx2") && std::is_x86_feature_detected!("fma") {
            // SAFETY: the processor supports the features `pair_block_fma` is compiled for.
            return unsafe { pair_block_fma(acc, fresh, (pi, pk), a_i, a_k, c) };
        }
    }
    by_width(acc, fresh, (pi, pk), a_i, a_k, c, |f, a, s| s + f * a)
}

/// [`pair_block`] for two wires of the same width `w ≤ 8` on AVX-512: each column of the
/// accumulator is one 8-lane register (the lanes past `w` stay zero: a parameter row's
/// unused slots are zero), so a pose costs one load of `a_i`, its product with `c_j`, and `w`
/// fused multiply-adds with `a_k`'s entries broadcast from memory.
/// Every slot gets the same fused operations in the same order as [`pair_block_fma`]'s,
/// so the two give the same result to the bit.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn pair_block_avx512(
    acc: &mut [[f64; LOCAL]; LOCAL],
    fresh: bool,
    w: usize,
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: (&[f64], usize),
) {
    match w {
        1 => columns_avx512::<1>(acc, fresh, a_i, a_k, c),
        2 => columns_avx512::<2>(acc, fresh, a_i, a_k, c),
        3 => columns_avx512::<3>(acc, fresh, a_i, a_k, c),
        4 => columns_avx512::<4>(acc, fresh, a_i, a_k, c),
        5 => columns_avx512::<5>(acc, fresh, a_i, a_k, c),
        6 => columns_avx512::<6>(acc, fresh, a_i, a_k, c),
        7 => columns_avx512::<7>(acc, fresh, a_i, a_k, c),
        _ => columns_avx512::<8>(acc, fresh, a_i, a_k, c),
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
fn columns_avx512<const W: usize>(
    out: &mut [[f64; LOCAL]; LOCAL],
    fresh: bool,
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    (c, stride): (&[f64], usize),
) {
    use std::arch::x86_64::{
        __m512d, _mm512_fmadd_pd, _mm512_loadu_pd, _mm512_maskz_loadu_pd, _mm512_mul_pd,
        _mm512_set1_pd, _mm512_setzero_pd, _mm512_storeu_pd,
    };
    const { assert!(W <= 8 && LOCAL >= 8) };
    let lanes: u8 = if W == 8 { 0xff } else { (1u8 << W) - 1 };
    // SAFETY (all loads and stores): every row is `LOCAL ≥ 8` doubles, so eight lanes from
    // its start stay inside it; the masked load reads only the first `W`.
    let mut acc: [__m512d; W] = std::array::from_fn(|v| {
        if fresh {
            _mm512_setzero_pd()
        } else {
            unsafe { _mm512_loadu_pd(out[v].as_ptr()) }
        }
    });
    for (o, (ai, ak)) in a_i.iter().zip(a_k).enumerate() {
        let cj = c[(o / COUPLING_BLOCK) * stride + o % COUPLING_BLOCK];
        let x = _mm512_mul_pd(_mm512_set1_pd(cj), unsafe {
            _mm512_maskz_loadu_pd(lanes, ai.as_ptr())
        });
        for (col, &akv) in acc.iter_mut().zip(&ak[..W]) {
            *col = _mm512_fmadd_pd(_mm512_set1_pd(akv), x, *col);
        }
    }
    // Only the first `W` lanes hold sums, and only they are stored.
    let mut column = [0.0; 8];
    for (v, col) in acc.iter().enumerate() {
        unsafe { _mm512_storeu_pd(column.as_mut_ptr(), *col) };
        out[v][..W].copy_from_slice(&column[..W]);
    }
}

/// The same loop compiled for AVX2 + FMA (the body is inlined here, so it gets the features).
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
fn pair_block_fma(
    acc: &mut [[f64; LOCAL]; LOCAL],
    fresh: bool,
    widths: (usize, usize),
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: (&[f64], usize),
) {
    by_width(acc, fresh, widths, a_i, a_k, c, |f, a, s| f.mul_add(a, s))
}

/// [`accumulate`] at the pair's width where both wires share it, else at the full width.
#[inline(always)]
fn by_width(
    acc: &mut [[f64; LOCAL]; LOCAL],
    fresh: bool,
    (pi, pk): (usize, usize),
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    c: (&[f64], usize),
    madd: impl Fn(f64, f64, f64) -> f64,
) {
    match (pi, pk) {
        (3, 3) => accumulate::<3>(acc, fresh, a_i, a_k, c, madd),
        (4, 4) => accumulate::<4>(acc, fresh, a_i, a_k, c, madd),
        (6, 6) => accumulate::<6>(acc, fresh, a_i, a_k, c, madd),
        (7, 7) => accumulate::<7>(acc, fresh, a_i, a_k, c, madd),
        (8, 8) => accumulate::<8>(acc, fresh, a_i, a_k, c, madd),
        _ => accumulate::<LOCAL>(acc, fresh, a_i, a_k, c, madd),
    }
}

/// `acc[v][u] = madd(a_k[v], c_j a_i[u], acc[v][u])` over the poses, for `u, v < W`;
/// `madd` is a plain multiply-add or a fused one (without hardware FMA, `mul_add` would
/// call a slow library routine). The accumulator is copied into a local so that it stays
/// in registers (zeros instead where `fresh`).
#[inline(always)]
fn accumulate<const W: usize>(
    out: &mut [[f64; LOCAL]; LOCAL],
    fresh: bool,
    a_i: &[[f64; LOCAL]],
    a_k: &[[f64; LOCAL]],
    (c, stride): (&[f64], usize),
    madd: impl Fn(f64, f64, f64) -> f64,
) {
    let mut acc = [[0.0; W]; W];
    if !fresh {
        for (v, col) in acc.iter_mut().enumerate() {
            col.copy_from_slice(&out[v][..W]);
        }
    }
    for (o, (ai, ak)) in a_i.iter().zip(a_k).enumerate() {
        let cj = c[(o / COUPLING_BLOCK) * stride + o % COUPLING_BLOCK];
        let x: [f64; W] = std::array::from_fn(|u| cj * ai[u]);
        for (col, &akv) in acc.iter_mut().zip(&ak[..W]) {
            for (slot, &xu) in col.iter_mut().zip(&x) {
                *slot = madd(akv, xu, *slot);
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

#[inline(never)]
fn invert6(h: &Matrix6<f64>) -> Matrix6<f64> {
    match super::pose_fit::cholesky_inverse(h) {
        Some(m) => m,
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
    solve_psd_in(h, r, &mut DMatrix::zeros(0, 0))
}

/// [`solve_psd`] with the factor made in `factor`, a buffer kept by a caller that solves
/// again and again (the same values to the bit).
pub fn solve_psd_in(
    h: &DMatrix<f64>,
    r: &DVector<f64>,
    factor: &mut DMatrix<f64>,
) -> (DVector<f64>, bool) {
    if factor.shape() == h.shape() {
        factor.copy_from(h);
    } else {
        *factor = h.clone();
    }
    if super::dense::factor_in_place(factor) {
        let x = super::dense::solve(factor, r);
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
        let (problem, est) = lab_problem();
        let lin = problem::linearise(&problem, &est).unwrap();
        (problem, lin)
    }

    /// [`lab_linearisation`]'s problem and the estimate it is linearised at.
    pub(crate) fn lab_problem() -> (Problem, problem::Estimate) {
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
        (problem, est)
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
