//! Statics and planning budgets (DESIGN.md §6): tension distribution for 8 wires, closed form
//! ≤ 1 µs and the reused clarabel QP ≤ 60 µs; planning 20 poses from 2000 candidates ≤ 1 s.
//! Run: `cargo bench --bench statics`.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::DMatrix;
use wirecal::calib::Layout;
use wirecal::calib::plan::{
    PlanOptions, draw_candidates, order_path, platform_lever, prior_information, select_d_optimal,
};
use wirecal::model::statics::{TensionSolver, closed_form, platform_wrench};
use wirecal::model::{Pose, TensionRange, inverse_kinematics, jacobian};
use wirecal::profile::Profile;

fn lab() -> Profile {
    Profile::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/lab-8x4m.yaml"))
        .expect("shipped profile")
}

fn statics(c: &mut Criterion) {
    let profile = lab();
    let robot = &profile.robot;
    let pose = Pose::from_array([0.3, -0.2, 1.2, 0.05, -0.02, 0.1]);
    let j = jacobian(&inverse_kinematics(robot, &pose).unwrap());
    let w = platform_wrench(robot, &pose, None);
    let limits: Vec<TensionRange> = robot.wires.iter().map(|w| w.tension).collect();

    c.bench_function("tension closed form, 8 wires", |b| {
        b.iter(|| closed_form(black_box(&j), black_box(&w), &limits).unwrap())
    });

    // The QP where it is needed: tight limits that the closed form leaves.
    let mut tight = robot.clone();
    tight.platform.mass = 20.0;
    for w in &mut tight.wires {
        w.tension = TensionRange {
            min: 20.0,
            max: 400.0,
        };
    }
    let tlimits: Vec<TensionRange> = tight.wires.iter().map(|w| w.tension).collect();
    let mut solver = TensionSolver::new(&tight).unwrap();
    // The first pose on a sweep where the closed form leaves the limits but the QP holds.
    let (jt, wt) = (0..400)
        .find_map(|k| {
            let s = k as f64 / 400.0;
            let pose =
                Pose::from_array([1.6 * s - 0.8, 1.2 * s - 0.6, 0.6 + 1.4 * s, 0.1, 0.0, 0.0]);
            let j = jacobian(&inverse_kinematics(&tight, &pose).ok()?);
            let w = platform_wrench(&tight, &pose, None);
            let (_, inside) = closed_form(&j, &w, &tlimits)?;
            (!inside && solver.qp(&j, &w).is_ok()).then_some((j, w))
        })
        .expect("a pose that needs the QP");
    eprintln!("QP iterations: {}", solver.last_iterations());
    c.bench_function("tension QP (reused clarabel solver), 8 wires", |b| {
        b.iter(|| solver.qp(black_box(&jt), black_box(&wt)).unwrap())
    });
}

fn planning(c: &mut Criterion) {
    let profile = lab();
    let layout = Layout::parse("anchors,offsets", &profile.robot).unwrap();
    let options = PlanOptions {
        poses: 20,
        candidates: 2000,
        pose_sigma: Some((0.01, 0.001)),
        ..PlanOptions::default()
    };
    let (cands, _) = draw_candidates(&profile, &layout, &options).unwrap();
    assert_eq!(cands.len(), 2000);
    let factors: Vec<DMatrix<f64>> = cands.iter().map(|c| c.factor.clone()).collect();
    let prior = prior_information(&profile, &layout);
    let start = profile.robot.workspace_centre();
    let lever = platform_lever(&profile.robot);
    let mut group = c.benchmark_group("planning");
    group.sample_size(10);
    group.bench_function("20 poses from 2000 candidates (select + order)", |b| {
        b.iter(|| {
            let chosen = select_d_optimal(black_box(&factors), &prior, 20, 2);
            let poses: Vec<Pose> = chosen.iter().map(|&j| cands[j].pose).collect();
            order_path(&start, &poses, lever)
        })
    });
    group.bench_function("draw 2000 feasible candidates with information", |b| {
        b.iter(|| draw_candidates(&profile, &layout, black_box(&options)).unwrap())
    });
    group.finish();
}

criterion_group!(benches, statics, planning);
criterion_main!(benches);
