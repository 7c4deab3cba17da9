//! Calibration budgets (DESIGN.md §6): the staged calibration of the paper scenario ≤ 2 ms;
//! the joint stage with 32 wires × 1000 poses and 10 free parameters per wire ≤ 200 ms.
//! Run: `cargo bench --bench calibration`.

use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Unit, Vector3};
use wirecal::calib::Options;
use wirecal::calib::samples::read_csv;
use wirecal::calib::synth::{self, Noise};
use wirecal::calib::{Layout, Loss, PoseSigma, Problem, Stage, solve};
use wirecal::model::{Platform, Robot, TensionRange, Wire};
use wirecal::profile::Profile;
use wirecal::rng::Rng;

fn repo(rel: &str) -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join(rel)
}

/// A 32-wire robot: four rings of eight pulleys on a 20 m × 16 m × 10 m frame, with tilted
/// axes, 0.1 m pulleys and a 2 m platform.
fn robot32() -> Robot {
    let mut wires = Vec::new();
    for ring in 0..4 {
        let z = [0.5, 3.5, 6.5, 9.5][ring];
        for k in 0..8 {
            let a = std::f64::consts::TAU * (k as f64 + 0.5 * ring as f64) / 8.0;
            let (c, s) = (a.cos(), a.sin());
            let anchor = Vector3::new(10.0 * c, 8.0 * s, z);
            let axis = Unit::new_normalize(Vector3::new(
                -0.3 * c,
                -0.3 * s,
                if z > 5.0 { 1.0 } else { -1.0 },
            ));
            // Attachments on a 2 m box, offset from the anchor's own radial line so that the
            // platform's rotations are well constrained.
            let b = std::f64::consts::TAU * (k as f64 + 1.5) / 8.0;
            let attachment = Vector3::new(b.cos(), 0.8 * b.sin(), if z > 5.0 { 0.4 } else { -0.4 });
            wires.push(Wire {
                name: format!("w{}", wires.len() + 1),
                anchor,
                axis,
                radius: 0.1,
                attachment,
                offset: 0.0,
                tension: TensionRange {
                    min: 10.0,
                    max: 5000.0,
                },
                stiffness: None,
                mass_per_length: 0.0,
            });
        }
    }
    Robot {
        platform: Platform {
            mass: 50.0,
            center_of_mass: Vector3::zeros(),
            gravity: Vector3::new(0.0, 0.0, -9.81),
        },
        wires,
    }
}

fn benches(c: &mut Criterion) {
    // The paper scenario, from the shipped fixtures.
    let nominal = Profile::load(&repo("fixtures/paper/nominal.yaml")).unwrap();
    let text = std::fs::read_to_string(repo("fixtures/paper/samples-pose-errors.csv")).unwrap();
    let set = read_csv(&text, "samples", 8).unwrap();
    let layout = Layout::parse("anchors", &nominal.robot).unwrap();
    let problem = Problem::builder(&nominal)
        .sample_set(set)
        .free(layout)
        .pose_sigma(PoseSigma::new(0.023, 1e-6).unwrap())
        .loss(Loss::None)
        .build()
        .unwrap();
    let staged = Options::default().stages(vec![Stage::Explicit, Stage::Pose, Stage::Loop]);
    c.bench_function(
        "staged calibration (explicit, pose, loop), paper scenario",
        |b| b.iter(|| solve(&problem, &staged, &mut |_| {}).unwrap()),
    );

    // The joint stage at scale.
    let truth = robot32();
    let mut rng = Rng::new(5);
    let poses = synth::poses_in_box(
        &truth,
        Vector3::new(0.0, 0.0, 5.0),
        Vector3::new(4.0, 3.0, 2.5),
        0.3,
        1000,
        &mut rng,
    );
    let noise = Noise {
        reading: 1e-3,
        external: Some((1e-4, 2e-4)),
    };
    let samples: Vec<_> = poses
        .iter()
        .enumerate()
        .map(|(j, p)| synth::sample(&truth, &format!("p{j}"), p, &noise, &mut rng).unwrap())
        .collect();
    let mut nominal = Profile::new("bench-32", "nominal", truth.clone());
    for w in &mut nominal.robot.wires {
        w.anchor += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.02;
        w.attachment += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.005;
        w.offset += 0.01 * rng.normal();
        w.radius += 0.002 * rng.normal();
    }
    let layout = Layout::parse("anchors,attachments,axes,radii,offsets", &nominal.robot).unwrap();
    assert_eq!(layout.count, 320);
    // The Ceres comparison solves one weighted problem with the noise as given: so does
    // ours here. The noise estimation (re-solves until the σ settle) is its own entry.
    let joint = Options::default()
        .stages(vec![Stage::Joint])
        .noise(wirecal::calib::Noise::Assumed);
    let estimating = Options::default().stages(vec![Stage::Joint]);
    let mut group = c.benchmark_group("joint");
    group.sample_size(10);
    for loss in [Loss::None, Loss::Huber(Loss::HUBER_SCALE)] {
        let problem = Problem::builder(&nominal)
            .samples(samples.clone())
            .free(layout.clone())
            .pose_sigma(PoseSigma::new(1e-4, 2e-4).unwrap())
            .loss(loss)
            .build()
            .unwrap();
        let name = format!(
            "joint stage, 32 wires × 1000 poses × 10 parameters, loss {}",
            loss.name()
        );
        group.bench_function(name, |b| {
            b.iter(|| solve(&problem, &joint, &mut |_| {}).unwrap())
        });
        if loss != Loss::None {
            let name = format!(
                "joint stage, 32 wires × 1000 poses × 10 parameters, loss {}, noise estimated",
                loss.name()
            );
            group.bench_function(name, |b| {
                b.iter(|| solve(&problem, &estimating, &mut |_| {}).unwrap())
            });
        }
    }
    group.finish();
}

criterion_group!(calibration, benches);
criterion_main!(calibration);
