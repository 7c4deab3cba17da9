//! Kinematics budgets (DESIGN.md §6): IK + J for 8 wires ≤ 1 µs, all parameter sensitivities
//! for 8 wires ≤ 2 µs, FK from a warm start ≤ 20 µs. Run: `cargo bench --bench kinematics`.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::Vector6;
use wirecal::model::{
    ForwardOptions, Pose, cable_lengths, forward_kinematics, inverse_kinematics, jacobian,
    sensitivities,
};
use wirecal::profile::Profile;

fn lab() -> Profile {
    Profile::load(&Path::new(env!("CARGO_MANIFEST_DIR")).join("profiles/lab-8x4m.yaml"))
        .expect("shipped profile")
}

fn kinematics(c: &mut Criterion) {
    let profile = lab();
    let robot = &profile.robot;
    let pose = Pose::from_array([0.3, -0.2, 1.2, 0.05, -0.02, 0.1]);

    c.bench_function("ik+jacobian, 8 wires", |b| {
        b.iter(|| {
            let ks = inverse_kinematics(robot, black_box(&pose)).unwrap();
            jacobian(&ks)
        })
    });

    c.bench_function("sensitivities, 8 wires", |b| {
        b.iter(|| sensitivities(robot, black_box(&pose)).unwrap())
    });

    let lengths = cable_lengths(robot, &pose).unwrap();
    let warm = pose.perturbed(&Vector6::repeat(0.01));
    let options = ForwardOptions::default();
    c.bench_function("fk warm start (1 cm, 10 mrad), 8 wires", |b| {
        b.iter(|| forward_kinematics(robot, black_box(&lengths), Some(&warm), &options).unwrap())
    });
}

criterion_group!(benches, kinematics);
criterion_main!(benches);
