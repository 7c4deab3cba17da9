//! The calibration plan file (`format: wirecal-plan/1`, `wirecal-plan(5)`): the poses to
//! jog to and hold, in order, with the uncertainty they predict. Written by `wirecal plan`
//! from a [`crate::calib::plan::Plan`] ([`Plan::to_file`](crate::calib::plan::Plan::to_file)),
//! read back by what follows it.

use std::fmt::Write as _;
use std::path::Path;

use serde::Deserialize;

use super::emit::{number, numbers, string};
use crate::fsutil;
use crate::model::Pose;

pub const FORMAT: &str = "wirecal-plan/1";

/// A plan file as read back (what the wizard's jog-and-hold step follows).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PlanFile {
    pub format: String,
    pub robot: String,
    pub profile_label: String,
    pub free: String,
    pub objective: String,
    pub candidates: usize,
    pub tension_margin: f64,
    pub noise: NoiseFile,
    pub start: [f64; 6],
    pub path_length: f64,
    pub poses: Vec<PoseFile>,
    pub predicted_sigma: Vec<ClassSigmaFile>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct NoiseFile {
    pub length_sigma: Vec<f64>,
    #[serde(default)]
    pub pose_sigma: Option<[f64; 2]>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseFile {
    pub id: String,
    pub pose: [f64; 6],
    pub tensions: Vec<f64>,
}

#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ClassSigmaFile {
    pub class: String,
    pub unit: String,
    pub rms: f64,
    pub max: f64,
}

impl PlanFile {
    /// The plan file (`format: wirecal-plan/1`, see `man/wirecal-plan.5`).
    pub fn to_yaml(&self) -> String {
        let mut out = String::new();
        let _ = writeln!(out, "format: {}", string(&self.format));
        let _ = writeln!(out, "robot: {}", string(&self.robot));
        let _ = writeln!(out, "profile_label: {}", string(&self.profile_label));
        let _ = writeln!(out, "free: {}", string(&self.free));
        let _ = writeln!(out, "objective: {}", string(&self.objective));
        let _ = writeln!(out, "candidates: {}", self.candidates);
        let _ = writeln!(out, "tension_margin: {}", number(self.tension_margin));
        let _ = writeln!(out, "noise:");
        let _ = writeln!(out, "  length_sigma: {}", numbers(&self.noise.length_sigma));
        if let Some([sp, so]) = self.noise.pose_sigma {
            let _ = writeln!(out, "  pose_sigma: [{}, {}]", number(sp), number(so));
        }
        let _ = writeln!(out, "start: {}", numbers(&self.start));
        let _ = writeln!(out, "path_length: {}", number(self.path_length));
        let _ = writeln!(out, "poses:");
        for p in &self.poses {
            let _ = writeln!(out, "  - id: {}", string(&p.id));
            let _ = writeln!(out, "    pose: {}", numbers(&p.pose));
            let _ = writeln!(out, "    tensions: {}", numbers(&p.tensions));
        }
        let _ = writeln!(out, "predicted_sigma:");
        for c in &self.predicted_sigma {
            let _ = writeln!(out, "  - class: {}", string(&c.class));
            let _ = writeln!(out, "    unit: {}", string(&c.unit));
            let _ = writeln!(out, "    rms: {}", number(c.rms));
            let _ = writeln!(out, "    max: {}", number(c.max));
        }
        out
    }

    /// Write the plan file atomically.
    pub fn save(&self, path: &Path) -> std::io::Result<()> {
        fsutil::write_atomic(path, self.to_yaml().as_bytes())
    }

    /// Read a plan file; `source` names it in error messages.
    pub fn parse(text: &str, source: &str) -> Result<PlanFile, String> {
        let file: PlanFile = serde_yaml::from_str(text).map_err(|e| match e.location() {
            Some(l) => format!("{source}:{}:{}: {e}", l.line(), l.column()),
            None => format!("{source}: {e}"),
        })?;
        if file.format != FORMAT {
            return Err(format!(
                "{source}: unknown format `{}`: this wirecal reads `{FORMAT}`",
                file.format
            ));
        }
        let wires = file.noise.length_sigma.len();
        if let Some(p) = file.poses.iter().find(|p| p.tensions.len() != wires) {
            return Err(format!(
                "{source}: pose {}: {} tensions for {wires} wires",
                p.id,
                p.tensions.len()
            ));
        }
        let finite = |v: &[f64]| v.iter().all(|x| x.is_finite());
        if !file
            .poses
            .iter()
            .all(|p| finite(&p.pose) && finite(&p.tensions))
        {
            return Err(format!(
                "{source}: a pose or tension is not a finite number"
            ));
        }
        Ok(file)
    }

    pub fn poses(&self) -> Vec<Pose> {
        self.poses
            .iter()
            .map(|p| Pose::from_array(p.pose))
            .collect()
    }
}
