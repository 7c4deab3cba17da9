//! The wrench-feasible workspace: poses where tensions inside the limits (shrunk by a
//! margin) hold the platform's weight, and every cable stays clear of its pulley's
//! singularities. Sampled over a grid at a fixed orientation.

use std::fmt::Write as _;

use nalgebra::Vector3;

use super::kinematics::{KinematicsError, inverse_kinematics, jacobian};
use super::pose::Pose;
use super::robot::{Robot, TensionRange};
use super::statics::{
    Distribution, StaticsError, TensionSolver, platform_wrench, sagging_distribution,
};

#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum WorkspaceError {
    #[error(
        "a tension margin of {margin} N leaves no room in wire {wire}'s range [{min}, {max}] N: the margin must be below half the range"
    )]
    MarginTooLarge {
        wire: String,
        margin: f64,
        min: f64,
        max: f64,
    },
    #[error("{0}")]
    Statics(StaticsError),
    #[error("{what} must be a positive number (got {value})")]
    BadOption { what: &'static str, value: f64 },
    #[error("--cells: at most {MAX_CELLS} cells along the longest side (asked for {cells})")]
    TooManyCells { cells: usize },
}

/// Why a pose is not in the workspace.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Rejection {
    #[error("{0}")]
    Singular(KinematicsError),
    #[error(
        "wire {wire}: the platform point is {distance:.3} m from the pulley's swivel axis or circle (clearance {clearance} m)"
    )]
    NearPulley {
        wire: String,
        distance: f64,
        clearance: f64,
    },
    #[error(
        "wire {wire}: the platform point leaves the frame (the anchors' box less the clearance)"
    )]
    OutsideFrame { wire: String },
    #[error("{0}")]
    Wrench(StaticsError),
}

/// Tension limits shrunk by `margin` on both sides.
pub fn margin_limits(robot: &Robot, margin: f64) -> Result<Vec<TensionRange>, WorkspaceError> {
    if !(margin.is_finite() && margin >= 0.0) {
        return Err(WorkspaceError::BadOption {
            what: "the tension margin",
            value: margin,
        });
    }
    robot
        .wires
        .iter()
        .map(|w| {
            let (min, max) = (w.tension.min + margin, w.tension.max - margin);
            if min > max {
                Err(WorkspaceError::MarginTooLarge {
                    wire: w.name.clone(),
                    margin,
                    min: w.tension.min,
                    max: w.tension.max,
                })
            } else {
                Ok(TensionRange { min, max })
            }
        })
        .collect()
}

/// Decides whether poses belong to the workspace; owns one reusable tension solver.
#[derive(Debug)]
pub struct Checker {
    solver: TensionSolver,
    /// Least distance of each platform point from its pulley's swivel axis and from the
    /// pulley circle, m.
    pub clearance: f64,
    pub margin: f64,
}

impl Checker {
    pub fn new(robot: &Robot, margin: f64, clearance: f64) -> Result<Checker, WorkspaceError> {
        if !(clearance.is_finite() && clearance >= 0.0) {
            return Err(WorkspaceError::BadOption {
                what: "the pulley clearance",
                value: clearance,
            });
        }
        let limits = margin_limits(robot, margin)?;
        let solver = TensionSolver::with_limits(limits).map_err(WorkspaceError::Statics)?;
        Ok(Checker {
            solver,
            clearance,
            margin,
        })
    }

    /// The tension distribution at `pose` when it is in the workspace, else why not.
    pub fn check(&mut self, robot: &Robot, pose: &Pose) -> Result<Distribution, Rejection> {
        let ks = inverse_kinematics(robot, pose).map_err(Rejection::Singular)?;
        for (k, w) in ks.iter().zip(&robot.wires) {
            let s = &k.state;
            // Off the swivel axis (ρ) and off the pulley circle (c − r).
            let distance = if w.radius > 0.0 {
                s.rho.min(s.c2.sqrt() - w.radius)
            } else {
                s.free_length
            };
            if distance < self.clearance {
                return Err(Rejection::NearPulley {
                    wire: w.name.clone(),
                    distance,
                    clearance: self.clearance,
                });
            }
        }
        // The platform stays inside the frame: a point beyond the anchors' box would be in
        // the frame's posts or outside the robot, wherever the statics would allow it.
        let (lo, hi) = robot.anchor_bounds();
        let inner = |v: f64, a: f64, b: f64| {
            // A flat box (all anchors at one height) only bounds the other axes.
            b - a <= 2.0 * self.clearance || (v >= a + self.clearance && v <= b - self.clearance)
        };
        for w in &robot.wires {
            let b = pose.transform_point(&w.attachment);
            if !(0..3).all(|d| inner(b[d], lo[d], hi[d])) {
                return Err(Rejection::OutsideFrame {
                    wire: w.name.clone(),
                });
            }
        }
        let wrench = platform_wrench(robot, pose, None);
        // Sagging cables: the spans' end forces hold the platform, the winch tensions are
        // what the limits bound.
        if robot.wires.iter().any(|w| w.mass_per_length > 0.0) {
            return sagging_distribution(robot, pose, &wrench, self.solver.limits())
                .map(|d| Distribution {
                    tensions: d.winch,
                    method: d.method,
                })
                .map_err(Rejection::Wrench);
        }
        let j = jacobian(&ks);
        self.solver.solve(&j, &wrench).map_err(Rejection::Wrench)
    }
}

impl Checker {
    /// Whether the straight way from `from` to `to` (the geodesic a jog ramps along) stays
    /// in the workspace, checked every `step` (m, rad) along it (at most `max_points`
    /// points), ends excluded: else the share of the way where it leaves, and why.
    pub fn check_way(
        &mut self,
        robot: &Robot,
        from: &Pose,
        to: &Pose,
        step: (f64, f64),
        max_points: usize,
    ) -> Result<(), (f64, Rejection)> {
        let d = from.difference(to);
        let points = (d.fixed_rows::<3>(0).norm() / step.0.max(f64::MIN_POSITIVE))
            .max(d.fixed_rows::<3>(3).norm() / step.1.max(f64::MIN_POSITIVE));
        let steps = (points.ceil().min(usize::MAX as f64) as usize).clamp(1, max_points.max(1));
        for k in 1..steps {
            let s = k as f64 / steps as f64;
            if let Err(e) = self.check(robot, &from.perturbed(&(d * s))) {
                return Err((s, e));
            }
        }
        Ok(())
    }
}

/// The spacing of the points [`Checker::check_way`] checks on a robot: a share of the
/// anchors' widest extent (tensions change over distances that scale with the robot), and
/// `rad` in rotation.
pub fn way_step(robot: &Robot, share: f64, rad: f64) -> (f64, f64) {
    let (lo, hi) = robot.anchor_bounds();
    let span = (hi - lo).max();
    let m = if span.is_finite() && span > 0.0 {
        share * span
    } else {
        share
    };
    (m, rad)
}

/// The default pulley clearance: 2 % of the anchors' bounding-box diagonal.
pub fn default_clearance(robot: &Robot) -> f64 {
    let (lo, hi) = robot.anchor_bounds();
    0.02 * (hi - lo).norm()
}

/// How to sample the workspace.
#[derive(Debug, Clone, PartialEq)]
pub struct GridOptions {
    /// Region of platform positions, `(min, max)`; the anchors' bounding box if `None`.
    pub region: Option<(Vector3<f64>, Vector3<f64>)>,
    /// Cells along the longest side of the region.
    pub cells: usize,
    /// Platform orientation, rotation vector, rad.
    pub orientation: Vector3<f64>,
    /// Tension margin, N.
    pub margin: f64,
    /// Pulley clearance, m; [`default_clearance`] if `None`.
    pub clearance: Option<f64>,
}

impl Default for GridOptions {
    fn default() -> Self {
        GridOptions {
            region: None,
            cells: 24,
            orientation: Vector3::zeros(),
            margin: 0.0,
            clearance: None,
        }
    }
}

/// A sampled workspace: one flag per grid cell (x fastest, then y, then z).
#[derive(Debug, Clone, PartialEq)]
pub struct Workspace {
    pub region: (Vector3<f64>, Vector3<f64>),
    pub dims: [usize; 3],
    pub cell: Vector3<f64>,
    pub feasible: Vec<bool>,
    pub margin: f64,
    pub clearance: f64,
}

impl Workspace {
    /// The platform position at the centre of cell `(ix, iy, iz)`.
    pub fn point(&self, ix: usize, iy: usize, iz: usize) -> Vector3<f64> {
        self.region.0
            + Vector3::new(
                (ix as f64 + 0.5) * self.cell.x,
                (iy as f64 + 0.5) * self.cell.y,
                (iz as f64 + 0.5) * self.cell.z,
            )
    }

    fn index(&self, ix: usize, iy: usize, iz: usize) -> usize {
        ix + self.dims[0] * (iy + self.dims[1] * iz)
    }

    pub fn is_feasible(&self, ix: usize, iy: usize, iz: usize) -> bool {
        self.feasible[self.index(ix, iy, iz)]
    }

    pub fn feasible_count(&self) -> usize {
        self.feasible.iter().filter(|f| **f).count()
    }

    /// Share of the sampled cells that are feasible.
    pub fn share(&self) -> f64 {
        self.feasible_count() as f64 / self.feasible.len().max(1) as f64
    }

    /// Estimated volume of the feasible positions, m³ (feasible cells × cell volume).
    pub fn volume(&self) -> f64 {
        self.feasible_count() as f64 * self.cell.x * self.cell.y * self.cell.z
    }

    /// Bounding box of the feasible cells (their outer faces), if any cell is feasible.
    pub fn bounding_box(&self) -> Option<(Vector3<f64>, Vector3<f64>)> {
        let mut lo = Vector3::repeat(f64::INFINITY);
        let mut hi = Vector3::repeat(f64::NEG_INFINITY);
        let half = self.cell * 0.5;
        for iz in 0..self.dims[2] {
            for iy in 0..self.dims[1] {
                for ix in 0..self.dims[0] {
                    if self.is_feasible(ix, iy, iz) {
                        let p = self.point(ix, iy, iz);
                        lo = lo.inf(&(p - half));
                        hi = hi.sup(&(p + half));
                    }
                }
            }
        }
        (lo.x <= hi.x).then_some((lo, hi))
    }

    /// Feasible cell centres.
    pub fn points(&self) -> Vec<Vector3<f64>> {
        let mut out = Vec::new();
        for iz in 0..self.dims[2] {
            for iy in 0..self.dims[1] {
                for ix in 0..self.dims[0] {
                    if self.is_feasible(ix, iy, iz) {
                        out.push(self.point(ix, iy, iz));
                    }
                }
            }
        }
        out
    }

    /// A view along one axis: `#` where some cell along the line of sight is feasible.
    /// `across` is the horizontal axis and `up` the vertical one (0 = x, 1 = y, 2 = z).
    fn view(&self, across: usize, up: usize) -> String {
        let along = 3 - across - up;
        let mut out = String::new();
        for v in (0..self.dims[up]).rev() {
            for h in 0..self.dims[across] {
                let any = (0..self.dims[along]).any(|a| {
                    let mut i = [0; 3];
                    i[across] = h;
                    i[up] = v;
                    i[along] = a;
                    self.is_feasible(i[0], i[1], i[2])
                });
                out.push(if any { '#' } else { '.' });
            }
            out.push('\n');
        }
        out
    }

    /// Top view (x to the right, y up), looking down z.
    pub fn top_view(&self) -> String {
        self.view(0, 1)
    }

    /// Side view (x to the right, z up), looking along y.
    pub fn side_view(&self) -> String {
        self.view(0, 2)
    }

    /// A short human summary with both views.
    pub fn summary(&self) -> String {
        let mut out = String::new();
        let (lo, hi) = self.region;
        let _ = writeln!(
            out,
            "sampled   {} × {} × {} cells over [{:.3}, {:.3}] × [{:.3}, {:.3}] × [{:.3}, {:.3}] m",
            self.dims[0], self.dims[1], self.dims[2], lo.x, hi.x, lo.y, hi.y, lo.z, hi.z
        );
        let _ = writeln!(
            out,
            "criteria  tension margin {} N, pulley clearance {:.3} m",
            self.margin, self.clearance
        );
        match self.bounding_box() {
            Some((a, b)) => {
                let _ = writeln!(
                    out,
                    "feasible  x [{:.3}, {:.3}]  y [{:.3}, {:.3}]  z [{:.3}, {:.3}] m",
                    a.x, b.x, a.y, b.y, a.z, b.z
                );
            }
            None => {
                let _ = writeln!(out, "feasible  none");
            }
        }
        let _ = writeln!(
            out,
            "volume    {:.4} m³ ({:.1} % of the sampled region)",
            self.volume(),
            100.0 * self.share()
        );
        let _ = writeln!(out, "\ntop view (x →, y ↑)");
        out.push_str(&self.top_view());
        let _ = writeln!(out, "\nside view (x →, z ↑)");
        out.push_str(&self.side_view());
        out
    }
}

/// The most grid cells along the longest side: 200³ = 8 million poses, each a tension
/// problem, is already far finer than any pulley clearance.
pub const MAX_CELLS: usize = 200;

/// Sample the workspace of `robot` over a grid.
pub fn sample_grid(robot: &Robot, options: &GridOptions) -> Result<Workspace, WorkspaceError> {
    sample_grid_with_progress(robot, options, &mut |_, _| {})
}

/// [`sample_grid`], telling `progress(done, total)` after each layer of the grid.
pub fn sample_grid_with_progress(
    robot: &Robot,
    options: &GridOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Workspace, WorkspaceError> {
    if options.cells == 0 {
        return Err(WorkspaceError::BadOption {
            what: "the number of cells",
            value: 0.0,
        });
    }
    if options.cells > MAX_CELLS {
        return Err(WorkspaceError::TooManyCells {
            cells: options.cells,
        });
    }
    let clearance = options
        .clearance
        .unwrap_or_else(|| default_clearance(robot));
    let mut checker = Checker::new(robot, options.margin, clearance)?;
    let region = options.region.unwrap_or_else(|| robot.anchor_bounds());
    let extent = region.1 - region.0;
    let longest = extent.max();
    if !(longest.is_finite() && longest > 0.0) {
        return Err(WorkspaceError::BadOption {
            what: "the region's size",
            value: longest,
        });
    }
    let step = longest / options.cells as f64;
    let dims = [0, 1, 2].map(|k| ((extent[k] / step).round() as usize).max(1));
    let cell = Vector3::new(
        extent.x / dims[0] as f64,
        extent.y / dims[1] as f64,
        extent.z / dims[2] as f64,
    );
    let mut ws = Workspace {
        region,
        dims,
        cell,
        feasible: vec![false; dims[0] * dims[1] * dims[2]],
        margin: options.margin,
        clearance,
    };
    for iz in 0..dims[2] {
        progress(iz, dims[2]);
        for iy in 0..dims[1] {
            for ix in 0..dims[0] {
                let pose = Pose::new(ws.point(ix, iy, iz), options.orientation);
                let ok = checker.check(robot, &pose).is_ok();
                let i = ws.index(ix, iy, iz);
                ws.feasible[i] = ok;
            }
        }
    }
    progress(dims[2], dims[2]);
    Ok(ws)
}

/// Why no pose is feasible anywhere, for messages: the weight and the tension limits.
pub fn nothing_feasible_message(robot: &Robot, margin: f64, sampled: usize) -> String {
    let weight = robot.platform.mass * robot.platform.gravity.norm();
    let total: f64 = robot.wires.iter().map(|w| w.tension.max - margin).sum();
    format!(
        "no pose among {sampled} sampled in the frame is wrench-feasible: the tension limits (less a margin of {margin} N; at most {total:.1} N summed over all wires) cannot hold the platform's weight of {weight:.1} N ({} kg) with every wire inside its range",
        robot.platform.mass
    )
}
