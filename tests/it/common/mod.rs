//! Shared helpers for the integration tests: a seeded generator and random geometry.

use std::path::PathBuf;
use std::process::{Command, Output};

use nalgebra::{Unit, Vector3};
use wirecal::model::{Pose, TensionRange, Wire};
use wirecal::profile::Profile;

/// The library's seeded generator, with the helpers the tests use to spread geometries.
pub struct Rng(wirecal::rng::Rng);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(wirecal::rng::Rng::new(seed))
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0.next_u64()
    }
    pub fn range(&mut self, lo: f64, hi: f64) -> f64 {
        self.0.uniform(lo, hi)
    }
    pub fn vector(&mut self, half: f64) -> Vector3<f64> {
        Vector3::new(
            self.range(-half, half),
            self.range(-half, half),
            self.range(-half, half),
        )
    }
    pub fn direction(&mut self) -> Unit<Vector3<f64>> {
        loop {
            let v = self.vector(1.0);
            let n = v.norm();
            if n > 0.1 && n <= 1.0 {
                return Unit::new_normalize(v);
            }
        }
    }
    pub fn pose(&mut self, centre: Vector3<f64>, half: Vector3<f64>, max_angle: f64) -> Pose {
        let p = centre
            + Vector3::new(
                self.range(-half.x, half.x),
                self.range(-half.y, half.y),
                self.range(-half.z, half.z),
            );
        let axis = self.direction();
        Pose::new(p, axis.as_ref() * self.range(0.0, max_angle))
    }
}

pub fn wire(
    anchor: Vector3<f64>,
    axis: Unit<Vector3<f64>>,
    radius: f64,
    attachment: Vector3<f64>,
) -> Wire {
    Wire {
        name: "w".into(),
        anchor,
        axis,
        radius,
        attachment,
        offset: 0.0,
        tension: TensionRange {
            min: 1.0,
            max: 100.0,
        },
        stiffness: None,
        mass_per_length: 0.0,
    }
}

/// A random wire and platform pose whose geometry is comfortably away from the singular
/// cases (platform point near the swivel axis or the pulley).
pub fn random_geometry(rng: &mut Rng, point_anchor: bool) -> (Wire, Pose) {
    loop {
        let radius = if point_anchor {
            0.0
        } else {
            rng.range(0.01, 0.5)
        };
        let w = wire(rng.vector(20.0), rng.direction(), radius, rng.vector(1.0));
        let pose = rng.pose(Vector3::zeros(), Vector3::repeat(20.0), 3.0);
        let b = pose.transform_point(&w.attachment);
        let span = b - w.anchor;
        let h = w.axis.dot(&span);
        let rho = (span - w.axis.as_ref() * h).norm();
        let c = ((rho - radius).powi(2) + h * h).sqrt();
        if span.norm() > 1.0 && rho > 0.1 * span.norm() && c > 2.0 * radius + 0.2 {
            return (w, pose);
        }
    }
}

pub fn repo_path(rel: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join(rel)
}

pub fn shipped_profile(name: &str) -> Profile {
    Profile::load(&repo_path(&format!("profiles/{name}.yaml"))).expect("shipped profile loads")
}

/// A region of poses inside each shipped profile's workspace: centre, half extents, and the
/// largest rotation angle.
pub fn workspace_region(name: &str) -> (Vector3<f64>, Vector3<f64>, f64) {
    match name {
        "agri-8x100m" => (
            Vector3::new(0.0, 0.0, 12.5),
            Vector3::new(30.0, 30.0, 8.0),
            0.3,
        ),
        "lab-8x4m" => (
            Vector3::new(0.0, 0.0, 1.3),
            Vector3::new(1.2, 0.9, 0.6),
            0.3,
        ),
        "crane-7" => (
            Vector3::new(0.0, 0.0, 2.5),
            Vector3::new(1.5, 1.5, 1.0),
            0.2,
        ),
        _ => panic!("no workspace region for {name}"),
    }
}

pub const SHIPPED: [&str; 3] = ["agri-8x100m", "lab-8x4m", "crane-7"];

/// Run the wirecal binary with `args`.
pub fn wirecal(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_wirecal"))
        .args(args)
        .output()
        .expect("run wirecal")
}

pub fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// The shipped lab profile's path, as an argument.
pub fn lab() -> String {
    repo_path("profiles/lab-8x4m.yaml").display().to_string()
}
