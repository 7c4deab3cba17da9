//! Shared helpers for the wizard tests: an app on the built-in lab robot without any
//! terminal or link, keys, and fake link events.

use std::path::PathBuf;
use std::sync::Mutex;

use crossterm::event::{KeyCode, KeyEvent, KeyModifiers};
use wirecal::calib::solve;
use wirecal::calib::synth::{self, Noise};
use wirecal::link::LinkEvent;
use wirecal::link::protocol::{Address, Faults, Mode, PoseReading, Telemetry};
use wirecal::model::Sample;
use wirecal::model::{Pose, cable_lengths};
use wirecal::rng::Rng;
use wirecal::sim::Scenario;
use wirecal::wizard::app::{AttachPhase, Captured};
use wirecal::wizard::headless::update_now;
use wirecal::wizard::msg::{CalibMsg, Effect, Msg};
use wirecal::wizard::plan::{self, Plan, PlanRequest};
use wirecal::wizard::update;
use wirecal::wizard::{App, Session, Step};

pub fn scenario() -> Scenario {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/sim/lab-moved.yaml");
    Scenario::load(&path).expect("lab-moved scenario")
}

pub fn session(color: bool) -> Session {
    Session {
        backend: "built-in sim".into(),
        simulated: true,
        profile_source: "built-in lab-8x4m.yaml".into(),
        out_dir: PathBuf::from("/tmp/wirecal-test-out"),
        journal: Some(PathBuf::from("/tmp/wirecal-test-out/sessions/s.jsonl")),
        color,
    }
}

pub fn app() -> App {
    let mut a = App::new(session(true), scenario().nominal);
    let fx = vec![a.request_plan()];
    plan_now(&mut a, &fx);
    a
}

/// Carry out any plan request among `fx` on this thread (plans are cached per process: the
/// planner takes seconds in a debug build).
pub fn plan_now(app: &mut App, fx: &[Effect]) {
    type Planned = Result<Box<Plan>, String>;
    static CACHE: Mutex<Vec<(PlanRequest, Planned)>> = Mutex::new(Vec::new());
    for e in fx {
        let Effect::Plan(req) = e else { continue };
        let key = PlanRequest {
            job: 0,
            ..(**req).clone()
        };
        let cached = {
            let cache = CACHE.lock().unwrap_or_else(|e| e.into_inner());
            cache
                .iter()
                .find(|(k, _)| *k == key)
                .map(|(_, r)| r.clone())
        };
        let result = cached.unwrap_or_else(|| {
            let r = plan::compute(&key).map(Box::new);
            CACHE
                .lock()
                .unwrap_or_else(|e| e.into_inner())
                .push((key.clone(), r.clone()));
            r
        });
        update(
            app,
            Msg::Planned {
                job: req.job,
                result,
            },
        );
    }
}

pub fn key(code: KeyCode) -> Msg {
    Msg::Key(KeyEvent::new(code, KeyModifiers::NONE))
}

pub fn ch(c: char) -> Msg {
    key(KeyCode::Char(c))
}

pub fn ctrl(c: char) -> Msg {
    Msg::Key(KeyEvent::new(KeyCode::Char(c), KeyModifiers::CONTROL))
}

/// Send messages, collecting every effect. A jog's check (a worker's job in the runtime) is
/// answered before the next message, as the headless driver does.
pub fn send(app: &mut App, msgs: impl IntoIterator<Item = Msg>) -> Vec<Effect> {
    msgs.into_iter().flat_map(|m| update_now(app, m)).collect()
}

pub fn telemetry(wire: usize, reading: f64, speed: f64, tension: f64, mode: Mode) -> Msg {
    telemetry_faulted(wire, reading, speed, tension, mode, Faults::NONE)
}

/// Telemetry of wire `wire` (0-based) reporting `faults`.
pub fn telemetry_faulted(
    wire: usize,
    reading: f64,
    speed: f64,
    tension: f64,
    mode: Mode,
    faults: Faults,
) -> Msg {
    Msg::Link(LinkEvent::Telemetry {
        port: 0,
        node: Address(wire as u8 + 1),
        seq: 0,
        telemetry: Telemetry {
            time_us: 0,
            length: reading,
            speed,
            tension: Some(tension),
            mode,
            faults,
        },
    })
}

pub fn pose_reading(pose: &Pose) -> Msg {
    Msg::Link(LinkEvent::Pose {
        port: 0,
        node: Address(100),
        seq: 0,
        reading: PoseReading {
            time_us: 0,
            pose: pose.to_array(),
            sigma: [0.0005, 0.0005, 0.0005, 0.001, 0.001, 0.001],
        },
    })
}

/// Telemetry of every wire at the readings the true robot gives at `pose`.
pub fn rig_at(app: &mut App, pose: &Pose, tension: f64, mode: Mode) {
    let s = scenario();
    let lengths = cable_lengths(&s.truth, pose).unwrap();
    for (i, l) in lengths.iter().enumerate() {
        let reading = l + s.truth.wires[i].offset;
        update(app, telemetry(i, reading, 0.0, tension, mode));
    }
    update(app, pose_reading(pose));
}

/// An app with every wire attached and pretensioned, on the pose step.
pub fn app_on_poses() -> App {
    let mut a = app();
    let centre = scenario().start_pose;
    rig_at(&mut a, &centre, 50.0, Mode::Tension);
    update(&mut a, Msg::Tick(0.1));
    a.attach.phase = vec![AttachPhase::Attached; a.wire_count()];
    a.attach.pretensioned = true;
    a.step = Step::Poses;
    a
}

/// Synthetic samples of the scenario's true robot at the plan's poses (sensor noise only).
pub fn true_samples(app: &App, count: usize) -> Vec<Sample> {
    let s = scenario();
    let mut rng = Rng::new(3);
    let plan = app.plan.ready().unwrap();
    plan.poses
        .iter()
        .take(count)
        .enumerate()
        .map(|(k, p)| {
            synth::sample(
                &s.truth,
                &format!("p{}", k + 1),
                p,
                &Noise {
                    reading: 0.0002,
                    external: Some((0.0005, 0.001)),
                },
                &mut rng,
            )
            .unwrap()
        })
        .collect()
}

/// Put samples into the app as captured.
pub fn capture_all(app: &mut App, samples: Vec<Sample>) {
    app.poses.captured = samples
        .into_iter()
        .enumerate()
        .map(|(k, sample)| Captured {
            sample,
            planned: Some(k),
            reading_spread: 0.0002,
            fk_rms: 0.03,
        })
        .collect();
    app.poses.index = app.poses.captured.len();
}

/// Run the calibration the app would start, on this thread, feeding its events back.
pub fn run_calibration(app: &mut App, fx: &[Effect]) {
    let Some(Effect::StartCalibration {
        job,
        problem,
        options,
    }) = fx
        .iter()
        .find(|e| matches!(e, Effect::StartCalibration { .. }))
        .cloned()
    else {
        panic!("no calibration started: {fx:?}")
    };
    let mut events = Vec::new();
    let result = solve(&problem, &options, &mut |e| {
        events.push(match e {
            wirecal::calib::Event::StageStarted(s) => CalibMsg::StageStarted(s),
            wirecal::calib::Event::Iteration(s, it) => CalibMsg::Iteration(s, it.clone()),
            wirecal::calib::Event::StageFinished(r) => CalibMsg::StageFinished(r.clone()),
        })
    });
    for e in events {
        update(app, Msg::Calib { job, event: e });
    }
    update(
        app,
        Msg::Calib {
            job,
            event: CalibMsg::Done(result.map(Box::new).map_err(|e| e.to_string())),
        },
    );
}
