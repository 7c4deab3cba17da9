//! TUI budget (DESIGN.md §6): one frame with 32 wires in ≤ 2 ms. Renders into ratatui's
//! TestBackend, at 160 × 48 and 80 × 24, a 32-wire robot's calibration step mid-run
//! (residual, pose and parameter tables, the convergence chart over 200 iterations) and its
//! attachment and pose steps with a full 30 s history (32 wires × 300 points in each of
//! the tension and reading charts).
//! Run: `cargo bench --bench wizard`.

use std::hint::black_box;
use std::path::PathBuf;

use criterion::{Criterion, criterion_group, criterion_main};
use nalgebra::{Unit, Vector3};
use ratatui::Terminal;
use ratatui::backend::TestBackend;
use wirecal::calib::Stage;
use wirecal::calib::report::{IterationReport, ParameterEstimate, StageReport};
use wirecal::model::{Platform, Robot, TensionRange, Wire};
use wirecal::profile::Profile;
use wirecal::wizard::{App, Session, Step, view};

/// 32 wires: 16 upper and 16 lower anchors on an 8 m × 6 m frame, crossed attachments.
fn robot32() -> Robot {
    let wires = (0..32)
        .map(|i| {
            let k = i % 16;
            let upper = i < 16;
            let angle = std::f64::consts::TAU * k as f64 / 16.0;
            let anchor = Vector3::new(
                4.0 * angle.cos(),
                3.0 * angle.sin(),
                if upper { 3.0 } else { 0.1 },
            );
            let back = angle + std::f64::consts::PI * 0.9;
            let attachment = Vector3::new(
                0.3 * back.cos(),
                0.3 * back.sin(),
                if upper { 0.1 } else { -0.1 },
            );
            Wire {
                name: format!("w{}", i + 1),
                anchor,
                axis: Unit::new_normalize(Vector3::new(0.0, 0.0, 1.0)),
                radius: 0.0,
                attachment,
                offset: 0.0,
                stiffness: None,
                mass_per_length: 0.0,
                tension: TensionRange {
                    min: 10.0,
                    max: 1500.0,
                },
            }
        })
        .collect();
    Robot {
        platform: Platform {
            mass: 10.0,
            center_of_mass: Vector3::zeros(),
            gravity: Vector3::new(0.0, 0.0, -9.81),
        },
        wires,
    }
}

fn app() -> App {
    let profile = Profile::new("bench-32", "nominal", robot32());
    let session = Session {
        backend: "built-in sim".into(),
        simulated: true,
        profile_source: "bench".into(),
        out_dir: PathBuf::from("/tmp"),
        journal: None,
        color: true,
    };
    let mut app = App::new(session, profile);
    app.step = Step::Calibration;
    let poses = 100;
    let it = IterationReport {
        iteration: 7,
        cost: 3.2e3,
        wire_rms: (0..32).map(|i| 1e-4 * (1.0 + i as f64 * 0.1)).collect(),
        wire_max: (0..32).map(|i| 3e-4 * (1.0 + i as f64 * 0.1)).collect(),
        pose_max: (0..poses).map(|j| 2e-4 * (1.0 + (j % 13) as f64)).collect(),
        step_norm: 1e-5,
    };
    app.calib.running = true;
    app.calib.stage = Some(Stage::Joint);
    app.calib.costs = (0..200).map(|k| 1e6 / (1.0 + k as f64)).collect();
    app.calib.rms = (0..200).map(|k| 1e-2 / (1.0 + k as f64)).collect();
    app.calib.sample_ids = (0..poses).map(|j| format!("p{}", j + 1)).collect();
    app.calib.finished.push(StageReport {
        stage: Stage::Loop,
        iterations: vec![it.clone()],
        termination: wirecal::calib::Termination::Converged,
        parameters: (0..32 * 4)
            .map(|k| ParameterEstimate {
                name: format!("w{}.anchor.x", k / 4 + 1),
                nominal: 1.0,
                estimate: 1.001,
                sigma: Some(1e-3),
            })
            .collect(),
        samples_used: poses,
        notes: Vec::new(),
    });
    app.calib.last = Some(it);
    app
}

/// Half a minute of 20 Hz ticks with every wire's tension and reading moving.
fn with_history(mut app: App, step: Step) -> App {
    app.step = step;
    for k in 0..600 {
        let t = k as f64 * 0.05;
        for (i, w) in app.wires.iter_mut().enumerate() {
            w.tension = Some(50.0 + 30.0 * (t * 0.5 + i as f64).sin());
            w.reading = 3.0 + 0.2 * (t * 0.2 + i as f64 * 0.3).cos();
        }
        app.now = t;
        app.history.record(t, &app.wires);
    }
    app.attach.hold = Some(vec![50.0; 32]);
    app.poses.hold_target = Some(vec![60.0; 32]);
    app
}

fn frames(c: &mut Criterion) {
    let calibration = app();
    let attachment = with_history(app(), Step::Attachment);
    let poses = with_history(app(), Step::Poses);
    for (name, app) in [
        ("calibration", &calibration),
        ("attachment", &attachment),
        ("poses", &poses),
    ] {
        for (w, h) in [(160u16, 48u16), (80, 24)] {
            let mut terminal = Terminal::new(TestBackend::new(w, h)).expect("test backend");
            c.bench_function(&format!("{name} step, 32 wires, {w}x{h}"), |b| {
                b.iter(|| {
                    terminal
                        .draw(|f| view::draw(f, black_box(app)))
                        .expect("draw");
                })
            });
        }
    }
}

criterion_group!(benches, frames);
criterion_main!(benches);
