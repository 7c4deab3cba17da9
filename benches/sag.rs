//! Cable sag budgets (DESIGN.md §6, issue 14): the sagging-cable reading with all its
//! derivatives, per wire, ≤ 2 µs; the joint calibration of the agricultural robot with steel
//! rope from 40 poses ≤ 20 ms. Run: `cargo bench --bench sag`.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector3;
use wirecal::calib::synth::{self, Noise};
use wirecal::calib::{Layout, Loss, Options, PoseSigma, Problem, Stage, solve};
use wirecal::model::statics::{TensionSolver, platform_wrench};
use wirecal::model::{Pose, inverse_kinematics, jacobian, wire_reading};
use wirecal::profile::Profile;
use wirecal::rng::Rng;

/// The agricultural robot with 8 mm steel rope (0.25 kg/m, EA 4 MN) held at 1–5 kN.
fn steel_agri() -> Profile {
    let mut p =
        Profile::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/agri-8x100m.yaml"))
            .expect("shipped profile");
    for w in &mut p.robot.wires {
        w.mass_per_length = 0.25;
        w.stiffness = Some(4e6);
        w.tension.min = 1000.0;
    }
    p
}

fn sag(c: &mut Criterion) {
    let truth = steel_agri();
    let robot = &truth.robot;
    let pose = Pose::from_array([3.0, -2.0, 11.0, 0.01, 0.02, 0.03]);
    let g = robot.platform.gravity;
    c.bench_function("sagging reading + derivatives, 1 wire (70 m span)", |b| {
        b.iter(|| wire_reading(&robot.wires[0], black_box(&pose), Some(2500.0), &g).unwrap())
    });

    // 40 wrench-feasible poses, their statics tensions, 1 mm readings, a 1 mm / 2 mrad
    // total station; anchors 10 cm and offsets 5 cm off.
    let mut rng = Rng::new(41);
    let mut solver = TensionSolver::new(robot).unwrap();
    let (poses, tensions): (Vec<Pose>, Vec<Vec<f64>>) = synth::poses_in_box(
        robot,
        Vector3::new(0.0, 0.0, 12.5),
        Vector3::new(20.0, 20.0, 6.0),
        0.1,
        800,
        &mut rng,
    )
    .into_iter()
    .filter_map(|p| {
        let j = jacobian(&inverse_kinematics(robot, &p).ok()?);
        let d = solver.solve(&j, &platform_wrench(robot, &p, None)).ok()?;
        Some((p, d.tensions))
    })
    .take(40)
    .unzip();
    let noise = Noise {
        reading: 1e-3,
        external: Some((1e-3, 2e-3)),
    };
    let samples: Vec<_> = poses
        .iter()
        .zip(&tensions)
        .enumerate()
        .map(|(j, (p, t))| {
            synth::sample_under_tension(robot, &format!("p{j}"), p, t, &noise, &mut rng).unwrap()
        })
        .collect();
    let mut nominal = truth.clone();
    for w in &mut nominal.robot.wires {
        w.anchor += Vector3::new(rng.normal(), rng.normal(), rng.normal()) * 0.1;
        w.offset += 0.05 * rng.normal();
    }
    let options = Options::default().stages(vec![Stage::Joint]);
    c.bench_function(
        "joint calibration with sag, agri 8 wires × 40 poses",
        |b| {
            b.iter(|| {
                let problem = Problem::builder(&nominal)
                    .samples(samples.clone())
                    .free(Layout::parse("anchors,offsets", &nominal.robot).unwrap())
                    .pose_sigma(PoseSigma::new(1e-3, 2e-3).unwrap())
                    .loss(Loss::DEFAULT)
                    .build()
                    .unwrap();
                solve(&problem, &options, &mut |_| {}).unwrap()
            })
        },
    );
}

criterion_group!(benches, sag);
criterion_main!(benches);
