//! The wizard's state machine, without a terminal or a link: each step's keys and gates,
//! the emergency stop from every step and screen and its deliberate clear, going back, the
//! quit confirmation, capture after settling, the calibration messages, export, resume.

use crate::wizard_util::*;
use crossterm::event::KeyCode;
use wirecal::link::protocol::{Message, Mode};
use wirecal::model::Pose;
use wirecal::session::journal::{Entry, ExternalRecord, JournalContents, Record};
use wirecal::wizard::app::{
    AttachPhase, Editing, ExternalSource, Motion, Overlay, PlanState, TextInput,
};
use wirecal::wizard::capture::DWELL;
use wirecal::wizard::motion::hold_tensions;
use wirecal::wizard::msg::{Effect, Msg};
use wirecal::wizard::plan::Change;
use wirecal::wizard::update::{blocker, update};
use wirecal::wizard::{Step, resume};

fn has(fx: &[Effect], pred: impl Fn(&Effect) -> bool) -> bool {
    fx.iter().any(pred)
}

#[test]
fn f12_stops_every_winch_from_every_step_and_screen_and_space_too_outside_text() {
    for step in Step::ALL {
        for screen in ["plain", "help", "quit", "typing"] {
            let mut a = app();
            a.step = step;
            match screen {
                "help" => a.overlay = Overlay::Help,
                "quit" => a.overlay = Overlay::QuitConfirm,
                "typing" => {
                    a.input = Some(TextInput {
                        target: Editing::Label,
                        text: "x".into(),
                    })
                }
                _ => {}
            }
            let mut b = app();
            b.step = a.step;
            b.overlay = a.overlay;
            b.input = a.input.clone();
            let fx = send(&mut a, [key(KeyCode::F(12))]);
            assert!(
                has(&fx, |e| matches!(e, Effect::Estop)),
                "{step:?} {screen}: {fx:?}"
            );
            assert!(a.estop.engaged, "{step:?} {screen}");
            assert!(!a.quit);
            // Typing is not disturbed: F12 never becomes text.
            if let Some(i) = &a.input {
                assert_eq!(i.text, "x");
            }
            // Space stops too, except in a text field, where it is a space.
            let fx = send(&mut b, [ch(' ')]);
            let stopped = has(&fx, |e| matches!(e, Effect::Estop));
            match &b.input {
                Some(i) => {
                    assert!(!stopped && !b.estop.engaged, "{step:?} {screen}");
                    assert_eq!(i.text, "x ");
                }
                None => assert!(stopped && b.estop.engaged, "{step:?} {screen}"),
            }
        }
    }
}

#[test]
fn clearing_the_estop_takes_two_deliberate_keys() {
    let mut a = app_on_poses();
    send(&mut a, [ch(' ')]);
    // Any key but R leaves it engaged; R arms; anything but y cancels.
    let fx = send(&mut a, [ch('y'), ch('R'), ch('n')]);
    assert!(a.estop.engaged);
    assert!(!has(&fx, |e| matches!(e, Effect::ClearFaults)));
    // While engaged the rig takes no commands: jogging is refused.
    let fx = send(&mut a, [key(KeyCode::Right), Msg::Tick(0.2)]);
    assert!(!has(&fx, |e| matches!(e, Effect::Positions(_))), "{fx:?}");
    assert!(a.notice.as_deref().unwrap_or("").contains("emergency stop"));
    let fx = send(&mut a, [ch('R'), ch('y')]);
    assert!(!a.estop.engaged);
    assert!(has(&fx, |e| matches!(e, Effect::ClearFaults)));
    // A controller that reports ESTOP (its own button) latches the wizard too.
    let fx = send(
        &mut a,
        [Msg::Link(wirecal::link::LinkEvent::Telemetry {
            port: 0,
            node: wirecal::link::protocol::Address(3),
            seq: 0,
            telemetry: wirecal::link::protocol::Telemetry {
                time_us: 0,
                length: 2.0,
                speed: 0.0,
                tension: Some(0.0),
                mode: Mode::Idle,
                faults: wirecal::link::protocol::Faults::ESTOP,
            },
        })],
    );
    assert!(a.estop.engaged);
    assert!(has(&fx, |e| matches!(e, Effect::Estop)));
    // Cleared again: telemetry still in flight with the old latch does not re-engage it;
    // only a new latch (the bit going 0 → 1) does.
    let estop_frame = |faults| {
        Msg::Link(wirecal::link::LinkEvent::Telemetry {
            port: 0,
            node: wirecal::link::protocol::Address(3),
            seq: 1,
            telemetry: wirecal::link::protocol::Telemetry {
                time_us: 0,
                length: 2.0,
                speed: 0.0,
                tension: Some(0.0),
                mode: Mode::Idle,
                faults,
            },
        })
    };
    send(&mut a, [ch('R'), ch('y')]);
    assert!(!a.estop.engaged);
    send(
        &mut a,
        [estop_frame(wirecal::link::protocol::Faults::ESTOP)],
    );
    assert!(!a.estop.engaged, "a stale latch re-engaged the stop");
    send(&mut a, [estop_frame(wirecal::link::protocol::Faults(0))]);
    let fx = send(
        &mut a,
        [estop_frame(wirecal::link::protocol::Faults::ESTOP)],
    );
    assert!(a.estop.engaged);
    assert!(has(&fx, |e| matches!(e, Effect::Estop)));
}

#[test]
fn tab_goes_on_only_when_the_step_is_done_and_shift_tab_goes_back() {
    let mut a = app();
    assert!(a.plan.is_ready());
    send(&mut a, [key(KeyCode::Tab)]);
    assert_eq!(a.step, Step::Placement);
    send(&mut a, [key(KeyCode::Tab)]);
    assert_eq!(a.step, Step::Attachment);
    // Wires not attached: refused, and the notice names them.
    send(&mut a, [key(KeyCode::Tab)]);
    assert_eq!(a.step, Step::Attachment);
    assert!(
        a.notice.as_deref().unwrap().contains("w1"),
        "{:?}",
        a.notice
    );
    send(&mut a, [key(KeyCode::BackTab)]);
    assert_eq!(a.step, Step::Placement);
    send(&mut a, [key(KeyCode::BackTab), key(KeyCode::BackTab)]);
    assert_eq!(a.step, Step::Reconfiguration);
    // Nothing ticked: no plan, step 1 cannot be left.
    let fx = send(&mut a, [key(KeyCode::Enter)]);
    assert!(a.reconfig.changes.is_empty());
    plan_now(&mut a, &fx);
    assert!(
        matches!(&a.plan, PlanState::Failed(e) if e.contains("nothing is free")),
        "{:?}",
        a.plan
    );
    send(&mut a, [key(KeyCode::Tab)]);
    assert_eq!(a.step, Step::Reconfiguration);
}

#[test]
fn reconfiguration_choices_set_free_parameters_poses_and_label() {
    let mut a = app();
    assert_eq!(a.plan.ready().unwrap().free, "anchors,offsets");
    assert_eq!(a.planned_count(), 12);
    // Tick "new platform" (third row is pulleys; second is platform): a new plan is asked
    // for, and until it comes the step cannot be left.
    let fx = send(&mut a, [key(KeyCode::Down), ch('x')]);
    assert!(a.reconfig.changes.contains(&Change::NewPlatform));
    assert!(has(&fx, |e| matches!(e, Effect::Plan(_))));
    send(&mut a, [key(KeyCode::Tab)]);
    assert_eq!(a.step, Step::Reconfiguration);
    // A stale plan (an older request) is ignored.
    let stale = a.plan_job - 1;
    update(
        &mut a,
        Msg::Planned {
            job: stale,
            result: Err("stale".into()),
        },
    );
    assert_eq!(a.plan, PlanState::Planning);
    assert_eq!(a.plan.not_ready().unwrap(), wirecal::wizard::app::PLANNING);
    plan_now(&mut a, &fx);
    let plan = a.plan.ready().unwrap();
    assert_eq!(plan.free, "anchors,attachments,offsets");
    assert_eq!(plan.layout.count, 8 * 7);
    assert_eq!(plan.poses.len(), 21);
    assert!(plan.predicted.iter().all(|s| s.is_some_and(|s| s > 0.0)));
    assert_eq!(plan.tensions.len(), plan.poses.len());
    // Every planned pose is one the jog accepts.
    for p in &plan.poses {
        wirecal::wizard::motion::check_target(&a.nominal.robot, p).unwrap();
    }
    assert!(has(
        &fx,
        |e| matches!(e, Effect::Journal(t) if t.to_string() == "wizard.changes winches,platform")
    ));
    // The label: `l`, type, Enter. Space is the E-stop, so it never enters a label.
    send(&mut a, [ch('l')]);
    for _ in 0..20 {
        send(&mut a, [key(KeyCode::Backspace)]);
    }
    send(&mut a, "field-b".chars().map(ch));
    send(&mut a, [key(KeyCode::Enter)]);
    assert_eq!(a.reconfig.label, "field-b");
    // The starting profile: `p` cycles through the given one and the stored ones.
    let mut stored = a.nominal.clone();
    stored.label = "calibrated-2026".into();
    stored.robot.wires[0].anchor.x += 0.1;
    a.profiles
        .push(("profiles/lab-8x4m/x-calibrated-2026.yaml".into(), stored));
    let fx = send(&mut a, [ch('p')]);
    assert_eq!(a.nominal.label, "calibrated-2026");
    assert_eq!(
        a.session.profile_source,
        "profiles/lab-8x4m/x-calibrated-2026.yaml"
    );
    assert!(has(&fx, |e| matches!(e, Effect::Plan(_))));
    assert!(has(
        &fx,
        |e| matches!(e, Effect::Journal(t) if t.to_string().starts_with("wizard.profile "))
    ));
    send(&mut a, [ch('p')]);
    assert_eq!(a.nominal.label, "nominal");
    // A label with a slash would escape the profile folder: refused.
    send(&mut a, [ch('l'), ch('/'), key(KeyCode::Enter)]);
    assert_eq!(a.reconfig.label, "field-b");
}

#[test]
fn placement_cells_are_edited_in_place_and_replan() {
    let mut a = app();
    a.step = Step::Placement;
    send(
        &mut a,
        [key(KeyCode::Down), key(KeyCode::Right), key(KeyCode::Right)],
    );
    assert_eq!((a.placement.row, a.placement.column), (1, 2));
    send(&mut a, [key(KeyCode::Enter)]);
    for _ in 0..10 {
        send(&mut a, [key(KeyCode::Backspace)]);
    }
    send(&mut a, "2.55".chars().map(ch));
    let fx = send(&mut a, [key(KeyCode::Enter)]);
    assert_eq!(a.nominal.robot.wires[1].anchor.z, 2.55);
    assert!(has(
        &fx,
        |e| matches!(e, Effect::Journal(t) if t.to_string().starts_with("wizard.placement w2"))
    ));
    // Survey uncertainty column, and a bad number.
    send(
        &mut a,
        [
            key(KeyCode::Right),
            key(KeyCode::Right),
            key(KeyCode::Enter),
        ],
    );
    for _ in 0..10 {
        send(&mut a, [key(KeyCode::Backspace)]);
    }
    send(&mut a, "0.02".chars().map(ch));
    send(&mut a, [key(KeyCode::Enter)]);
    assert_eq!(a.nominal.wire_uncertainty(1).anchor.unwrap().x, 0.02);
    send(&mut a, [key(KeyCode::Enter), ch('z'), key(KeyCode::Enter)]);
    assert!(a.notice.as_deref().unwrap().contains("not a number"));
}

#[test]
fn attachment_is_detected_from_the_tension_step_confirmed_then_pretensioned() {
    let mut a = app();
    a.step = Step::Attachment;
    rig_at(&mut a, &scenario().start_pose, 50.0, Mode::Idle);
    let r0 = a.wires[0].reading;
    let fx = send(&mut a, [ch('i')]);
    assert!(has(&fx, |e| matches!(
        e,
        Effect::Mode {
            wire: 0,
            mode: Message::Impedance { .. }
        }
    )));
    assert_eq!(a.attach.phase[0], AttachPhase::Impedance);
    // Simulated operator keys go to the sim.
    let fx = send(&mut a, [ch('p'), ch('a')]);
    assert!(has(&fx, |e| matches!(e, Effect::SimPull { wire: 0, .. })));
    assert!(has(&fx, |e| matches!(e, Effect::SimAttach { wire: 0 })));
    // Enter before any attachment is seen does nothing.
    send(&mut a, [key(KeyCode::Enter)]);
    assert_eq!(a.attach.phase[0], AttachPhase::Impedance);
    // Pulled out 0.3 m on the soft spring: 20 N; hooked on: 50 N within the window.
    let mut t = 0.2;
    for _ in 0..5 {
        t += 0.05;
        send(
            &mut a,
            [
                Msg::Tick(t),
                telemetry(0, r0 + 0.3, 0.0, 20.0, Mode::Impedance),
            ],
        );
    }
    assert_eq!(a.attach.phase[0], AttachPhase::Impedance);
    send(
        &mut a,
        [
            Msg::Tick(t + 0.05),
            telemetry(0, r0, 0.0, 50.0, Mode::Impedance),
        ],
    );
    assert_eq!(a.attach.phase[0], AttachPhase::Detected);
    let fx = send(&mut a, [key(KeyCode::Enter)]);
    assert_eq!(a.attach.phase[0], AttachPhase::Attached);
    assert!(has(&fx, |e| matches!(
        e,
        Effect::Mode {
            wire: 0,
            mode: Message::Hold
        }
    )));
    assert_eq!(a.attach.selected, 1, "goes on to the next wire");
    // Pretension refuses until every wire is attached; the step refuses to be left.
    let fx = send(&mut a, [ch('t')]);
    assert!(fx.iter().all(|e| !matches!(e, Effect::Mode { .. })));
    assert!(blocker(&a).is_some());
    a.attach.phase = vec![AttachPhase::Attached; 8];
    let fx = send(&mut a, [ch('t')]);
    let tensions = fx
        .iter()
        .filter(|e| {
            matches!(
                e,
                Effect::Mode {
                    mode: Message::Tension { .. },
                    ..
                }
            )
        })
        .count();
    assert_eq!(tensions, 8);
    // The hold tensions are the statics at the pose: inside the limits, holding the weight.
    let h = a.attach.hold.clone().unwrap();
    assert_eq!(h, hold_tensions(&a.nominal.robot, &scenario().start_pose));
    for (t, w) in h.iter().zip(&a.nominal.robot.wires) {
        assert!(*t >= w.tension.min && *t <= w.tension.max, "{t}");
    }
    let k = wirecal::model::inverse_kinematics(&a.nominal.robot, &scenario().start_pose).unwrap();
    let j = wirecal::model::jacobian(&k);
    let w =
        wirecal::model::statics::platform_wrench(&a.nominal.robot, &scenario().start_pose, None);
    assert!(wirecal::model::statics::equilibrium_residual(&j, &h, &w) < 1e-6);
    // A slack wire (tension below its minimum) still blocks.
    send(&mut a, [telemetry(4, 2.0, 0.0, 1.0, Mode::Tension)]);
    assert!(blocker(&a).unwrap().contains("w5"));
    send(&mut a, [telemetry(4, 2.0, 0.0, 50.0, Mode::Tension)]);
    assert_eq!(blocker(&a), None);
    send(&mut a, [key(KeyCode::Tab)]);
    assert_eq!(a.step, Step::Poses);
}

#[test]
fn jogging_commands_positions_and_refuses_targets_outside_the_box() {
    let mut a = app_on_poses();
    let start = a.poses.commanded;
    let fx = send(
        &mut a,
        [key(KeyCode::Right), Msg::Tick(0.15), Msg::Tick(0.2)],
    );
    assert_eq!(a.poses.motion, Motion::Jogging);
    let sp: Vec<&Vec<f64>> = fx
        .iter()
        .filter_map(|e| match e {
            Effect::Positions(sp) => Some(sp),
            _ => None,
        })
        .collect();
    assert!(!sp.is_empty());
    assert_eq!(sp[0].len(), 8);
    // 10 mm in +x at the default step.
    assert!((a.poses.target.position.x - start.position.x - 0.01).abs() < 1e-12);
    // Rotation mode and step sizes.
    send(&mut a, [ch('r'), ch('+'), key(KeyCode::PageUp)]);
    assert!(a.poses.rotate);
    assert_eq!(a.poses.speed_step, 2);
    // Far outside the anchors' box: refused, the target stays.
    let before = a.poses.target;
    send(&mut a, [ch('r'), ch('+')]);
    for _ in 0..20 {
        send(&mut a, [key(KeyCode::PageUp)]);
    }
    assert!(a.poses.target.position.z < 2.5);
    assert!(
        a.notice.as_deref().unwrap().contains("refused"),
        "{:?}",
        a.notice
    );
    assert!(a.poses.target.position.z >= before.position.z);
}

#[test]
fn a_held_pose_is_captured_after_settling_with_the_sensor_pose() {
    let mut a = app_on_poses();
    let plan_pose = a.plan.ready().unwrap().poses[0];
    let mut t = 0.2;
    send(&mut a, [ch('g'), key(KeyCode::Enter)]);
    assert!(a.poses.capture_armed);
    // Ramp to the target; then the winches hold under tension control.
    let mut fx = Vec::new();
    while a.poses.motion == Motion::Jogging {
        t += 0.05;
        fx.extend(send(&mut a, [Msg::Tick(t)]));
        assert!(t < 60.0);
    }
    assert_eq!(a.poses.motion, Motion::Settling);
    assert!(has(&fx, |e| matches!(
        e,
        Effect::Mode {
            mode: Message::Tension { .. },
            ..
        }
    )));
    // Still moving: no capture however long.
    for _ in 0..30 {
        t += 0.05;
        send(
            &mut a,
            [Msg::Tick(t), telemetry(0, 2.0, 0.01, 50.0, Mode::Tension)],
        );
    }
    assert!(a.poses.captured.is_empty());
    // Still: after the dwell the sample is captured and journaled.
    let still_from = t;
    let mut fx = Vec::new();
    while a.poses.captured.is_empty() {
        t += 0.05;
        rig_at(&mut a, &plan_pose, 50.0, Mode::Tension);
        fx.extend(send(&mut a, [Msg::Tick(t)]));
        assert!(t < 10.0, "never settled");
    }
    let c = &a.poses.captured[0];
    assert_eq!(c.sample.id, "p1");
    assert_eq!(c.planned, Some(0));
    let ext = c.sample.external.as_ref().unwrap();
    assert!((ext.pose.position - plan_pose.position).norm() < 1e-9);
    assert!(has(
        &fx,
        |e| matches!(e, Effect::JournalSample(s) if s.id == "p1")
    ));
    assert_eq!(a.poses.index, 1);
    assert!(
        t - still_from >= 0.9 * DWELL,
        "captured after {} s",
        t - still_from
    );
    // Redo asks first: any key but y keeps the sample.
    let fx = send(&mut a, [ch('d')]);
    assert!(fx.is_empty(), "{fx:?}");
    assert!(a.notice.as_deref().unwrap().contains("discard p1"));
    send(&mut a, [ch('n')]);
    assert_eq!(a.poses.captured.len(), 1);
    assert_eq!(a.notice.as_deref(), Some("the sample is kept"));
    // y: the sample goes, the plan comes back to it.
    send(&mut a, [ch('d')]);
    let fx = send(&mut a, [ch('y')]);
    assert!(a.poses.captured.is_empty());
    assert_eq!(a.poses.index, 0);
    assert!(has(
        &fx,
        |e| matches!(e, Effect::Journal(t) if t.to_string() == "wizard.discard p1")
    ));
    // Skip.
    send(&mut a, [ch('s')]);
    assert_eq!(a.poses.index, 1);
    assert_eq!(a.poses.skipped, vec![0]);
}

#[test]
fn a_typed_external_pose_completes_the_capture() {
    let mut a = app_on_poses();
    send(&mut a, [ch('e')]);
    assert_eq!(a.poses.external, ExternalSource::Typed);
    send(&mut a, [key(KeyCode::Enter)]);
    let pose = a.poses.commanded;
    let mut t = 0.2;
    while a.poses.motion != Motion::AwaitingExternal {
        t += 0.05;
        rig_at(&mut a, &pose, 50.0, Mode::Tension);
        send(&mut a, [Msg::Tick(t)]);
        assert!(t < 10.0);
    }
    assert!(a.input.is_some());
    send(&mut a, "0.1,0.2,1.3,0,0,0.05".chars().map(ch));
    let fx = send(&mut a, [key(KeyCode::Enter)]);
    let c = a.poses.captured.last().unwrap();
    let e = c.sample.external.as_ref().unwrap().pose.to_array();
    assert!((e[1] - 0.2).abs() < 1e-12 && (e[5] - 0.05).abs() < 1e-12);
    assert_eq!(c.sample.id, "j1");
    assert!(has(&fx, |e| matches!(e, Effect::JournalSample(_))));
}

#[test]
fn quitting_with_unexported_samples_asks_first() {
    let mut a = app();
    let fx = send(&mut a, [ch('q')]);
    assert!(a.quit && has(&fx, |e| matches!(e, Effect::Quit)));

    let mut a = app_on_poses();
    let s = true_samples(&a, 1);
    capture_all(&mut a, s);
    send(&mut a, [ch('q')]);
    assert_eq!(a.overlay, Overlay::QuitConfirm);
    assert!(!a.quit);
    send(&mut a, [ch('n')]);
    assert_eq!(a.overlay, Overlay::None);
    assert!(!a.quit);
    let fx = send(&mut a, [ctrl('c'), ch('y')]);
    assert!(a.quit && has(&fx, |e| matches!(e, Effect::Quit)));
    // Help opens and closes; it swallows step keys.
    let mut a = app();
    send(&mut a, [ch('?'), key(KeyCode::Tab)]);
    assert_eq!(a.overlay, Overlay::Help);
    assert_eq!(a.step, Step::Reconfiguration);
    send(&mut a, [key(KeyCode::Esc)]);
    assert_eq!(a.overlay, Overlay::None);
}

#[test]
fn calibration_runs_on_entry_streams_progress_and_is_accepted_into_export() {
    let mut a = app_on_poses();
    let samples = true_samples(&a, 12);
    capture_all(&mut a, samples);
    assert_eq!(blocker(&a), None);
    let fx = send(&mut a, [key(KeyCode::Tab)]);
    assert_eq!(a.step, Step::Calibration);
    assert!(a.calib.running);
    // Messages of an older job are ignored.
    let stale = a.calib.job + 7;
    update(
        &mut a,
        Msg::Calib {
            job: stale,
            event: wirecal::wizard::msg::CalibMsg::Done(Err("stale".into())),
        },
    );
    assert!(a.calib.running && a.calib.error.is_none());
    run_calibration(&mut a, &fx);
    assert!(!a.calib.running);
    assert!(a.calib.costs.len() > 3);
    assert!(a.calib.finished.len() >= 3);
    let cal = a.calib.result.as_ref().unwrap();
    let truth = scenario().truth;
    for (w, t) in cal.estimate.robot.wires.iter().zip(&truth.wires) {
        // Worst predicted 1σ at this noise (0.2 mm readings) is about 4 mm.
        assert!(
            (w.anchor - t.anchor).norm() < 0.02,
            "{}: {}",
            w.name,
            (w.anchor - t.anchor).norm()
        );
    }
    // Not acceptable past the export without accepting.
    send(&mut a, [key(KeyCode::Tab)]);
    assert_eq!(a.step, Step::Calibration);
    let fx = send(&mut a, [ch('a')]);
    assert_eq!(a.step, Step::Export);
    assert!(has(
        &fx,
        |e| matches!(e, Effect::Journal(t) if t.to_string() == "wizard.accepted")
    ));
    // Export: write, then push.
    let fx = send(&mut a, [ch('p')]);
    assert!(
        !has(&fx, |e| matches!(e, Effect::Push(_))),
        "push before write"
    );
    let fx = send(&mut a, [ch('w')]);
    let Some(Effect::WriteProfile {
        profile, journal, ..
    }) = fx.iter().find(|e| matches!(e, Effect::WriteProfile { .. }))
    else {
        panic!("{fx:?}")
    };
    assert!(journal.is_some());
    assert_eq!(profile.label, "recommissioning");
    assert!(profile.calibration.is_some());
    assert!(a.has_unexported());
    let fx = send(
        &mut a,
        [Msg::Exported(Ok(
            "/tmp/x/lab-8x4m/t-recommissioning.yaml".into()
        ))],
    );
    assert!(!a.has_unexported());
    // The commissioning report goes beside the profile, from the session's calibration.
    let report = |fx: &[Effect]| {
        fx.iter()
            .find_map(|e| match e {
                Effect::WriteReport(r) => Some(r.clone()),
                _ => None,
            })
            .unwrap_or_else(|| panic!("no report written: {fx:?}"))
    };
    let r = report(&fx);
    assert_eq!(
        r.profile,
        std::path::PathBuf::from("/tmp/x/lab-8x4m/t-recommissioning.yaml")
    );
    assert_eq!(r.solution.used.len(), 12);
    assert!(r.predicted.is_some());
    // One residual per sample used and wire, at the readings' noise (about 0.3 mm RMS here,
    // against a 1 mm σ assumed), so nowhere near a geometry error of centimetres.
    let res = r.residuals.as_ref().expect("residuals");
    assert_eq!((res.len(), res[0].len()), (12, 8));
    let rms = (res.iter().flatten().map(|v| v * v).sum::<f64>() / 96.0).sqrt();
    assert!(rms < 1e-3 && rms > 0.0, "rms {rms}");
    assert!(res.iter().flatten().all(|v| v.abs() < 5e-3), "{res:?}");
    assert!(
        r.export.iter().any(|l| l.contains("not pushed")),
        "{:?}",
        r.export
    );
    // `p` reads what the controllers hold, shows what will change on which and asks first.
    let fx = send(&mut a, [ch('p')]);
    let Some(Effect::PlanPush(pushed_profile)) =
        fx.iter().find(|e| matches!(e, Effect::PlanPush(_)))
    else {
        panic!("{fx:?}")
    };
    assert!(!has(&fx, |e| matches!(e, Effect::Push(_))), "{fx:?}");
    assert!(a.export.reading);
    // What controller 1 holds: the nominal's anchor.x, and everything else as the profile.
    let plan = |anchor_x: f64| {
        let target = pushed_profile.robot.wires[0].anchor.x;
        wirecal::export::PushPlan {
            robot: "lab-8x4m".into(),
            states: Vec::new(),
            plans: vec![
                wirecal::export::WinchPlan {
                    wire: "w1".into(),
                    node: 1,
                    changes: if anchor_x == target {
                        vec![]
                    } else {
                        vec![wirecal::export::ParameterChange {
                            key: "anchor.x".into(),
                            current: anchor_x,
                            target,
                        }]
                    },
                    names: vec![],
                },
                wirecal::export::WinchPlan {
                    wire: "w2".into(),
                    node: 2,
                    changes: vec![],
                    names: vec![],
                },
            ],
        }
    };
    let held = plan(1.875);
    send(&mut a, [Msg::PushPlanned(Ok(Box::new(held.clone())))]);
    assert!(!a.export.reading);
    let question = a.notice.clone().unwrap_or_default();
    assert!(
        question.contains("push into the controllers?")
            && question.contains("1 values change on 1 of 2"),
        "{question}"
    );
    let described = held.describe();
    assert!(
        described[0].starts_with("w1 (1): anchor.x 1.8750 -> ")
            && described[1] == "w2 (2): already current",
        "{described:?}"
    );
    // What the link says meanwhile does not take the question off the screen; the push's
    // own HELLO to a ninth winch that does not exist says nothing.
    use wirecal::link::LinkEvent;
    use wirecal::link::protocol::{Address, Faults, Frame};
    send(
        &mut a,
        [
            Msg::Link(LinkEvent::Timeout {
                request: Frame {
                    dst: Address(9),
                    src: Address(0),
                    seq: 7,
                    body: Message::Hello { protocol: 1 },
                },
            }),
            Msg::Link(LinkEvent::Faults {
                node: Address(3),
                faults: Faults::OVERTENSION,
                previous: Faults::NONE,
            }),
        ],
    );
    let shown = a.notice.clone().unwrap_or_default();
    assert!(
        shown.starts_with(&question)
            && shown.contains("meanwhile: w3: faults")
            && !shown.contains("HELLO"),
        "{shown}"
    );
    let fx = send(&mut a, [ch('n')]);
    assert!(!has(&fx, |e| matches!(e, Effect::Push(_))) && !a.export.pushing);
    assert!(a.export.planned.is_none());
    // Asked again, and yes: the push writes exactly what was shown.
    send(&mut a, [ch('p')]);
    send(&mut a, [Msg::PushPlanned(Ok(Box::new(held.clone())))]);
    let fx = send(&mut a, [ch('y')]);
    assert!(has(&fx, |e| matches!(e, Effect::Push(p) if **p == held)));
    assert!(a.export.pushing);
    let fx = send(
        &mut a,
        [Msg::Pushed {
            lines: vec!["w1 ok".into()],
            ok: true,
        }],
    );
    assert!(!a.export.pushing);
    // Written again, now saying what reached the controllers.
    assert!(report(&fx).export.iter().any(|l| l == "w1 ok"));
    // Controllers that already hold the profile: nothing to ask.
    send(&mut a, [ch('p')]);
    let fx = send(
        &mut a,
        [Msg::PushPlanned(Ok(Box::new(plan(
            pushed_profile.robot.wires[0].anchor.x,
        ))))],
    );
    assert!(a.confirm.is_none() && !has(&fx, |e| matches!(e, Effect::Push(_))));
    assert!(
        a.notice.as_deref() == Some("every controller already holds this profile"),
        "{:?}",
        a.notice
    );
    // A rig that is not this robot's: refused, and said so.
    send(&mut a, [ch('p')]);
    send(
        &mut a,
        [Msg::PushPlanned(Err(vec![
            "refused, nothing was written:".into(),
            "controller 1 (w1) belongs to robot `crane-7`".into(),
        ]))],
    );
    assert!(a.confirm.is_none());
    assert!(
        a.export
            .pushed
            .as_ref()
            .is_some_and(|l| l[1].contains("crane-7"))
    );
    assert!(!a.export.pushing);
    // Going back to add poses reruns the calibration on the new sample set.
    send(&mut a, [key(KeyCode::BackTab), key(KeyCode::BackTab)]);
    assert_eq!(a.step, Step::Poses);
    a.poses.captured.pop();
    let fx = send(&mut a, [key(KeyCode::Tab)]);
    assert!(has(&fx, |e| matches!(e, Effect::StartCalibration { .. })));
}

fn record(t: f64, entry: Entry) -> (usize, Record) {
    (0, Record { t, entry })
}

#[test]
fn resume_restores_choices_samples_and_step_from_the_journal() {
    let a0 = app();
    let samples = true_samples(&a0, 3);
    let sample_entry = |k: usize| Entry::Sample {
        id: samples[k].id.clone(),
        readings: samples[k].readings.clone(),
        tensions: None,
        external: samples[k].external.as_ref().map(|e| ExternalRecord {
            pose: e.pose.to_array(),
            sigma_position: None,
            sigma_orientation: None,
            rotation: None,
        }),
    };
    let contents = JournalContents {
        records: vec![
            record(
                0.0,
                Entry::Action {
                    text: "wizard.changes winches,encoders".into(),
                },
            ),
            record(
                0.1,
                Entry::Action {
                    text: "wizard.label hall-3".into(),
                },
            ),
            record(
                0.2,
                Entry::Action {
                    text: "wizard.step 4".into(),
                },
            ),
            record(1.0, sample_entry(0)),
            record(
                1.0,
                Entry::Action {
                    text: "wizard.captured p1 spread=2e-4 fk-rms=3.5e-3".into(),
                },
            ),
            record(
                1.5,
                Entry::Action {
                    text: "wizard.stages loop,joint".into(),
                },
            ),
            record(2.0, sample_entry(1)),
            record(
                2.5,
                Entry::Action {
                    text: "wizard.discard p2".into(),
                },
            ),
            record(3.0, sample_entry(2)),
            record(
                3.1,
                Entry::Tx {
                    port: 0,
                    line: "$255,0,1,HB*0000".into(),
                },
            ),
        ],
        cut: None,
    };
    let r = resume::read(&contents);
    assert_eq!(r.samples.len(), 2);
    let mut a = app();
    let fx = resume::restore(&mut a, r);
    plan_now(&mut a, &fx);
    assert_eq!(a.reconfig.label, "hall-3");
    assert_eq!(
        a.reconfig.changes,
        vec![Change::WinchesMoved, Change::EncodersRehomed]
    );
    assert_eq!(a.step, Step::Poses);
    let ids: Vec<&str> = a
        .poses
        .captured
        .iter()
        .map(|c| c.sample.id.as_str())
        .collect();
    assert_eq!(ids, ["p1", "p3"]);
    // The dwell statistics come back where the journal has them.
    assert_eq!(a.poses.captured[0].reading_spread, 2e-4);
    assert_eq!(a.poses.captured[0].fk_rms, 3.5e-3);
    assert!(a.poses.captured[1].reading_spread.is_nan());
    assert_eq!(
        a.calib.stages,
        Some(vec![
            wirecal::calib::Stage::Loop,
            wirecal::calib::Stage::Joint
        ])
    );
    assert_eq!(a.poses.index, 1, "p2 was discarded: it is next");
    // The stages a calibration ran automatically are not an operator's choice: a resumed
    // session chooses again (a replay runs them, see `ran_stages`).
    let auto = JournalContents {
        records: vec![record(
            0.0,
            Entry::Action {
                text: "wizard.calibrate free=anchors samples=12 sigma=5e-4,1e-3 stages=loop,joint"
                    .into(),
            },
        )],
        cut: None,
    };
    let r = resume::read(&auto);
    assert_eq!(r.stages, None);
    assert_eq!(
        r.ran_stages,
        Some(vec![
            wirecal::calib::Stage::Loop,
            wirecal::calib::Stage::Joint
        ])
    );
    // The journal says the wires were pretensioned; only the rig can say they still are.
    assert!(!a.attach.pretensioned);
    assert!(has(
        &fx,
        |e| matches!(e, Effect::Journal(t) if t.to_string().starts_with("wizard.resumed"))
    ));
    let _ = Pose::identity();
}

fn journaled(fx: &[Effect]) -> Vec<String> {
    fx.iter()
        .filter_map(|e| match e {
            Effect::Journal(t) => Some(t.to_string()),
            _ => None,
        })
        .collect()
}

#[test]
fn the_operator_chooses_the_stages_and_the_journal_says_which_ran() {
    use wirecal::calib::Stage;
    let mut a = app_on_poses();
    let samples = true_samples(&a, 12);
    capture_all(&mut a, samples);
    let fx = send(&mut a, [key(KeyCode::Tab)]);
    let lines = journaled(&fx);
    assert!(
        lines.iter().any(|l| l.starts_with("wizard.calibrate ")
            && l.ends_with(" stages=explicit,pose,loop,joint")),
        "{lines:?}"
    );
    run_calibration(&mut a, &fx);
    // 1 and 2 drop the explicit and pose stages; the order stays the paper's.
    let fx = send(&mut a, [ch('1'), ch('2')]);
    assert_eq!(a.calib.stages, Some(vec![Stage::Loop, Stage::Joint]));
    assert!(journaled(&fx).contains(&"wizard.stages loop,joint".to_owned()));
    send(&mut a, [ch('1')]);
    assert_eq!(
        a.calib.stages,
        Some(vec![Stage::Explicit, Stage::Loop, Stage::Joint])
    );
    let fx = send(&mut a, [ch('1'), ch('r')]);
    let Some(Effect::StartCalibration { options, .. }) = fx
        .iter()
        .find(|e| matches!(e, Effect::StartCalibration { .. }))
    else {
        panic!("{fx:?}")
    };
    assert_eq!(options.stages, vec![Stage::Loop, Stage::Joint]);
    assert!(
        journaled(&fx)
            .iter()
            .any(|l| l.ends_with(" stages=loop,joint"))
    );
    run_calibration(&mut a, &fx);
    let ran: Vec<Stage> = a.calib.finished.iter().map(|r| r.stage).collect();
    assert_eq!(ran, vec![Stage::Loop, Stage::Joint]);
    // Not every stage may go.
    send(&mut a, [ch('3'), ch('4')]);
    assert_eq!(a.calib.stages, Some(vec![Stage::Joint]));
    assert!(a.notice.as_deref().unwrap().contains("at least one stage"));
    // The explicit stage without any external pose is refused before it starts.
    let mut b = app_on_poses();
    let mut samples = true_samples(&b, 24);
    for s in &mut samples {
        s.external = None;
    }
    capture_all(&mut b, samples);
    let fx = send(&mut b, [key(KeyCode::Tab)]);
    assert!(
        journaled(&fx)
            .iter()
            .any(|l| l.ends_with(" stages=loop,joint"))
    );
    run_calibration(&mut b, &fx);
    let fx = send(&mut b, [ch('1'), ch('r')]);
    assert!(!has(&fx, |e| matches!(e, Effect::StartCalibration { .. })));
    assert!(
        b.calib
            .error
            .as_deref()
            .unwrap()
            .contains("explicit start from external poses and none was captured: 1 drops explicit"),
        "{:?}",
        b.calib.error
    );
    // The earlier run's result is gone: nothing to accept in its place.
    assert!(b.calib.result.is_none());
    send(&mut b, [ch('a')]);
    assert_eq!(b.step, Step::Calibration);
}

#[test]
fn a_silent_winch_holds_the_capture_and_is_journaled() {
    let mut a = app_on_poses();
    let plan_pose = a.plan.ready().unwrap().poses[0];
    let mut t = 0.2;
    send(&mut a, [ch('g'), key(KeyCode::Enter)]);
    while a.poses.motion == Motion::Jogging {
        t += 0.05;
        rig_at(&mut a, &plan_pose, 50.0, Mode::Tension);
        send(&mut a, [Msg::Tick(t)]);
        assert!(t < 60.0);
    }
    // Every winch but w3 reports; w3 falls silent.
    let mut fx = Vec::new();
    let silent_from = t;
    let truth = scenario().truth;
    let lengths = wirecal::model::cable_lengths(&truth, &plan_pose).unwrap();
    while t < silent_from + 3.0 * DWELL {
        t += 0.05;
        for (i, l) in lengths.iter().enumerate().filter(|(i, _)| *i != 2) {
            update(
                &mut a,
                telemetry(i, l + truth.wires[i].offset, 0.0, 50.0, Mode::Tension),
            );
        }
        update(&mut a, pose_reading(&plan_pose));
        fx.extend(send(&mut a, [Msg::Tick(t)]));
    }
    assert!(a.wires[2].silent);
    assert!(a.poses.captured.is_empty(), "captured with a stale reading");
    let lines = journaled(&fx);
    assert_eq!(
        lines
            .iter()
            .filter(|l| *l == "wizard.wire-silent w3")
            .count(),
        1,
        "{lines:?}"
    );
    // It comes back: the capture goes on.
    let mut fx = send(
        &mut a,
        [telemetry(
            2,
            lengths[2] + truth.wires[2].offset,
            0.0,
            50.0,
            Mode::Tension,
        )],
    );
    while a.poses.captured.is_empty() {
        t += 0.05;
        rig_at(&mut a, &plan_pose, 50.0, Mode::Tension);
        fx.extend(send(&mut a, [Msg::Tick(t)]));
        assert!(t < silent_from + 20.0, "never captured");
    }
    assert!(!a.wires[2].silent);
    let lines = journaled(&fx);
    assert!(
        lines
            .iter()
            .any(|l| l.starts_with("wizard.wire-back w3 after=")),
        "{lines:?}"
    );
}

/// A winch left holding a length (a stale position command carried out after the hold's
/// tension, a drive that fell back to holding) reads the nominal model's length, not the
/// true geometry's: no capture until every winch is under tension control.
#[test]
fn a_winch_not_under_tension_control_holds_the_capture() {
    let mut a = app_on_poses();
    let plan_pose = a.plan.ready().unwrap().poses[0];
    let mut t = 0.2;
    send(&mut a, [ch('g'), key(KeyCode::Enter)]);
    while a.poses.motion == Motion::Jogging {
        t += 0.05;
        rig_at(&mut a, &plan_pose, 50.0, Mode::Tension);
        send(&mut a, [Msg::Tick(t)]);
        assert!(t < 60.0);
    }
    assert_eq!(a.poses.motion, Motion::Settling);
    let truth = scenario().truth;
    let lengths = wirecal::model::cable_lengths(&truth, &plan_pose).unwrap();
    let held_from = t;
    while t < held_from + 3.0 * DWELL {
        t += 0.05;
        rig_at(&mut a, &plan_pose, 50.0, Mode::Tension);
        // w4 still, quiet, but in position mode.
        update(
            &mut a,
            telemetry(
                3,
                lengths[3] + truth.wires[3].offset,
                0.0,
                50.0,
                Mode::Position,
            ),
        );
        send(&mut a, [Msg::Tick(t)]);
    }
    assert!(
        a.poses.captured.is_empty(),
        "captured with w4 in position mode"
    );
    while a.poses.captured.is_empty() {
        t += 0.05;
        rig_at(&mut a, &plan_pose, 50.0, Mode::Tension);
        send(&mut a, [Msg::Tick(t)]);
        assert!(t < held_from + 20.0, "never captured under tension control");
    }
}

#[test]
fn bad_frames_are_journaled_as_they_grow_but_not_on_every_report() {
    use wirecal::link::protocol::LinkCounters;
    use wirecal::link::{LinkEvent, LinkHealth};
    let mut a = app();
    let health = |bad: u64| {
        Msg::Link(LinkEvent::Health(LinkHealth {
            port: 0,
            counters: LinkCounters {
                frames_ok: 1000,
                checksum_errors: bad,
                ..LinkCounters::default()
            },
            frames_per_second: 250.0,
            watchdog_fired: Vec::new(),
            connected: true,
        }))
    };
    let mut lines = Vec::new();
    for k in 0..20u64 {
        // One report a second; the count grows by 3 each time from the third on.
        lines.extend(journaled(&send(
            &mut a,
            [Msg::Tick(k as f64), health(k.saturating_sub(2) * 3)],
        )));
    }
    let bad: Vec<&String> = lines
        .iter()
        .filter(|l| l.starts_with("wizard.bad-frames"))
        .collect();
    // Seconds 3, 8, 13, 18.
    assert_eq!(bad.len(), 4, "{bad:?}");
    assert!(bad[0].contains("port=0 total=3 checksum=3"), "{}", bad[0]);
    assert!(bad[3].contains("total=48"), "{}", bad[3]);
}

/// An app on the poses step with the platform at `from` and `to` the next planned pose.
fn jogging_from(from: &Pose, to: &Pose) -> wirecal::wizard::App {
    let mut app = app_on_poses();
    app.poses.base = Some((app.wires.iter().map(|w| w.reading).collect(), *from));
    app.poses.commanded = *from;
    app.poses.target = *from;
    let index = app.poses.index;
    app.plan.ready_mut().unwrap().poses[index] = *to;
    app
}

/// The jog ramps along a straight line in pose space and the wrench-feasible workspace is
/// not convex: a way that leaves it is found and named, and the wizard goes round by a
/// pose that is clear instead of taking it.
#[test]
fn a_jog_whose_way_leaves_the_workspace_goes_round() {
    use wirecal::wizard::motion::{check_path, check_target};
    let robot = scenario().nominal.robot;
    let (lo, hi) = robot.anchor_bounds();
    let mut rng = wirecal::rng::Rng::new(5);
    let random_pose = |rng: &mut wirecal::rng::Rng| {
        Pose::from_array([
            rng.uniform(lo.x, hi.x),
            rng.uniform(lo.y, hi.y),
            rng.uniform(lo.z, hi.z),
            rng.uniform(-0.6, 0.6),
            rng.uniform(-0.6, 0.6),
            rng.uniform(-0.6, 0.6),
        ])
    };
    let mut blocked = Vec::new();
    let mut fine = 0;
    for _ in 0..40_000 {
        let a = random_pose(&mut rng);
        let b = random_pose(&mut rng);
        if check_target(&robot, &a).is_err() || check_target(&robot, &b).is_err() {
            continue;
        }
        match check_path(&robot, &a, &b) {
            Ok(()) => fine += 1,
            Err(e) => blocked.push((a, b, e.to_string())),
        }
        if blocked.len() == 20 {
            break;
        }
    }
    assert!(fine > 0, "every way refused");
    eprintln!(
        "{} of {} straight ways between random feasible poses leave the workspace",
        blocked.len(),
        blocked.len() + fine
    );
    let (a, b, e) = blocked
        .first()
        .cloned()
        .expect("no pair of feasible poses with an infeasible way between");
    assert!(e.contains("the way there leaves the workspace"), "{e}");
    // The share it names is a pose that is indeed outside.
    let share: f64 = e
        .split(" % along")
        .next()
        .and_then(|s| s.rsplit(' ').next())
        .and_then(|s| s.parse().ok())
        .unwrap_or_else(|| panic!("{e}"));
    let d = a.difference(&b);
    let outside = (-1..=1).any(|k| {
        let p = a.perturbed(&(d * ((share + k as f64) / 100.0)));
        check_target(&robot, &p).is_err()
    });
    assert!(outside, "{e}: but the pose there is inside");
    // The wizard goes round instead, where a clear via pose exists; every pose it commands
    // on the way is inside.
    let mut went_round = 0;
    for (from, to, _) in &blocked {
        let mut app = jogging_from(from, to);
        send(&mut app, [ch('g'), key(KeyCode::Enter)]);
        if app.poses.motion != Motion::Jogging {
            assert!(
                app.notice
                    .as_deref()
                    .is_some_and(|n| n.starts_with("refused")),
                "{:?}",
                app.notice
            );
            continue;
        }
        assert_eq!(app.poses.then, Some(*to));
        assert!(app.notice.as_deref().unwrap().contains("going round"));
        let mut t = 1.0;
        let mut via_reached = false;
        while app.poses.motion == Motion::Jogging {
            t += 0.05;
            send(&mut app, [Msg::Tick(t)]);
            check_target(&robot, &app.poses.commanded).unwrap_or_else(|e| panic!("at {t} s: {e}"));
            via_reached |= app.poses.then.is_none();
            assert!(t < 300.0);
        }
        assert!(via_reached);
        assert_eq!(
            app.poses.motion,
            Motion::Settling,
            "held at the real target"
        );
        assert!(app.poses.commanded.difference(to).norm() < 1e-9);
        went_round += 1;
    }
    assert!(
        went_round > 0,
        "no way round any of {} blocked ways",
        blocked.len()
    );
    // A nudge during a detour moves the real target, not the via pose.
    let mut nudged = false;
    for (from, to, _) in &blocked {
        let mut app = jogging_from(from, to);
        send(&mut app, [ch('g')]);
        if app.poses.then.is_none() {
            continue;
        }
        send(&mut app, [key(KeyCode::Right)]);
        if app.poses.motion != Motion::Jogging {
            // The nudged target is out of reach: refused, with the reason.
            assert!(app.notice.as_deref().unwrap().starts_with("refused"));
            continue;
        }
        let goal = app.poses.then.unwrap_or(app.poses.target);
        let (dt, _) = wirecal::wizard::app::JOG_STEPS[app.poses.speed_step];
        let expected = to.perturbed(&nalgebra::Vector6::new(dt, 0.0, 0.0, 0.0, 0.0, 0.0));
        assert!(
            goal.difference(&expected).norm() < 1e-12,
            "{:?}",
            app.notice
        );
        nudged = true;
        break;
    }
    assert!(nudged, "no detour took a nudge");
    let to = blocked[0].1;
    // A target that cannot be reached at all is still refused, with the reason.
    let mut app = app_on_poses();
    let index = app.poses.index;
    let mut outside = to;
    outside.position.z = 100.0;
    app.plan.ready_mut().unwrap().poses[index] = outside;
    send(&mut app, [ch('g')]);
    assert_eq!(app.poses.motion, Motion::Idle);
    assert!(
        app.notice
            .as_deref()
            .is_some_and(|n| n.starts_with("refused")),
        "{:?}",
        app.notice
    );
}

/// The jog ramp stays within what the winches can follow: the slowest winch's `speed.max`
/// halves into the ramp's limit; the limits are asked again when a port comes back; a read
/// that times out is not the operator's business.
#[test]
fn the_jog_ramp_follows_the_slowest_winch() {
    use wirecal::link::LinkEvent;
    use wirecal::link::protocol::{Address, Frame, Token};
    use wirecal::wizard::motion::{JOG_SPEED, jog_speed};
    let mut a = app();
    assert_eq!(jog_speed(&a.nominal.robot, a.winch_speed_max), JOG_SPEED);
    let mut limits = vec![Some(0.5); 8];
    limits[3] = Some(0.2);
    limits[5] = None;
    send(&mut a, [Msg::WinchLimits(limits)]);
    assert_eq!(a.winch_speed_max, Some(0.2));
    let (linear, angular) = jog_speed(&a.nominal.robot, a.winch_speed_max);
    assert!((linear - 0.1).abs() < 1e-12, "{linear}");
    assert_eq!(angular, JOG_SPEED.1);
    let fx = send(&mut a, [Msg::Link(LinkEvent::PortReconnected { port: 0 })]);
    assert!(has(&fx, |e| matches!(e, Effect::QueryWinchLimits(8))));
    a.notice = None;
    send(
        &mut a,
        [Msg::Link(LinkEvent::Timeout {
            request: Frame::request(
                Address(1),
                7,
                Message::Get {
                    key: Token::new("speed.max").unwrap(),
                },
            ),
        })],
    );
    assert_eq!(a.notice, None);
}

/// The jog check asked for among `fx`.
fn jog_request(fx: &[Effect]) -> wirecal::wizard::motion::JogRequest {
    fx.iter()
        .find_map(|e| match e {
            Effect::CheckJog(r) => Some((**r).clone()),
            _ => None,
        })
        .unwrap_or_else(|| panic!("no jog check asked for: {fx:?}"))
}

/// The jog's checks run on a worker: until the answer comes the ramp holds, the operator's
/// further keys wait their turn (so they do what they would have done had the check taken
/// no time), and the E-stop does not wait; an answer after an E-stop is void.
#[test]
fn keys_wait_for_a_jog_being_checked_but_the_estop_does_not() {
    use wirecal::wizard::motion::check_jog;
    let mut a = app_on_poses();
    let request = jog_request(&update(&mut a, ch('g')));
    assert_eq!(a.poses.motion, Motion::Idle);
    // Enter waits: were it taken now it would hold where the platform is.
    assert!(update(&mut a, key(KeyCode::Enter)).is_empty());
    assert!(!a.poses.capture_armed);
    let fx = update(&mut a, Msg::Tick(0.3));
    assert!(!has(&fx, |e| matches!(e, Effect::Positions(_))), "{fx:?}");
    // The answer: the jog starts, then the Enter that waited arms the capture.
    update(&mut a, Msg::JogChecked(check_jog(&request)));
    assert_eq!(a.poses.motion, Motion::Jogging);
    assert!(a.poses.capture_armed);
    assert_eq!(a.poses.target, a.plan.ready().unwrap().poses[0]);
    // The same through `send`, which answers at once.
    let mut b = app_on_poses();
    send(&mut b, [ch('g'), key(KeyCode::Enter)]);
    assert_eq!(
        (b.poses.motion, b.poses.capture_armed),
        (Motion::Jogging, true)
    );
    assert_eq!(b.poses.target, a.poses.target);
    // The E-stop is taken at once; the answer that comes after it does nothing.
    let mut c = app_on_poses();
    let request = jog_request(&update(&mut c, ch('g')));
    update(&mut c, key(KeyCode::Right));
    let fx = update(&mut c, ch(' '));
    assert!(has(&fx, |e| matches!(e, Effect::Estop)));
    assert!(c.estop.engaged && c.deferred.is_empty() && c.awaiting.is_none());
    let fx = update(&mut c, Msg::JogChecked(check_jog(&request)));
    assert!(fx.is_empty(), "{fx:?}");
    assert_eq!(c.poses.motion, Motion::Idle);
}

fn jog_refused(a: &mut wirecal::wizard::App, t: f64) -> bool {
    let fx = send(a, [key(KeyCode::Right), Msg::Tick(t)]);
    let moved = has(&fx, |e| {
        matches!(e, Effect::Positions(_) | Effect::CheckJog(_))
    });
    !moved && a.poses.motion != Motion::Jogging
}

/// `g` (the script's `goto`) does not jog, and says why.
fn go_refused(a: &mut wirecal::wizard::App, why: &str) {
    send(a, [ch('g')]);
    assert_ne!(a.poses.motion, Motion::Jogging);
    let notice = a.notice.clone().unwrap_or_default();
    assert!(notice.starts_with(why), "{notice}");
}

fn wizard_step4_journal() -> JournalContents {
    JournalContents {
        records: vec![
            record(
                0.0,
                Entry::Action {
                    text: "wizard.step 3".into(),
                },
            ),
            record(
                0.1,
                Entry::Action {
                    text: "wizard.pretensioned".into(),
                },
            ),
            record(
                0.2,
                Entry::Action {
                    text: "wizard.step 4".into(),
                },
            ),
        ],
        cut: None,
    }
}

/// Resumed at step 4, the journal says "pretensioned" but every winch reports IDLE at
/// about 50 N: no jog until `t` re-tensions them and every winch reports holding.
#[test]
fn after_resume_the_rig_not_the_journal_says_whether_the_wires_hold() {
    let mut a = app();
    let fx = resume::restore(&mut a, resume::read(&wizard_step4_journal()));
    plan_now(&mut a, &fx);
    assert_eq!(a.step, Step::Poses);
    assert!(a.notice.as_deref().unwrap().contains("t re-tensions"));
    let centre = scenario().start_pose;
    rig_at(&mut a, &centre, 50.0, Mode::Idle);
    send(&mut a, [Msg::Tick(0.1)]);
    assert_eq!(a.not_holding().len(), 8);
    assert!(jog_refused(&mut a, 0.15));
    let n = a.notice.clone().unwrap();
    assert!(
        n.starts_with("refused: re-tension the wires first (t)"),
        "{n}"
    );
    assert!(n.contains("w1 (IDLE 50 N)"), "{n}");
    // Enter does not hold (and so tension) the platform either.
    let fx = send(&mut a, [key(KeyCode::Enter)]);
    assert!(!has(&fx, |e| matches!(e, Effect::SolveHold(_))));
    // t re-tensions every wire from step 4 …
    let fx = send(&mut a, [ch('t')]);
    assert!(has(&fx, |e| matches!(
        e,
        Effect::Mode {
            mode: Message::Tension { .. },
            ..
        }
    )));
    assert!(a.attach.pretensioned);
    // … but until the winches report holding, the jog is still refused.
    assert!(jog_refused(&mut a, 0.2));
    rig_at(&mut a, &centre, 50.0, Mode::Tension);
    let fx = send(&mut a, [key(KeyCode::Right)]);
    assert!(
        has(&fx, |e| matches!(e, Effect::CheckJog(_))),
        "{:?}",
        a.notice
    );
    assert_eq!(a.poses.motion, Motion::Jogging);
}

/// After an E-stop, staying in step 4: no jog (nor `goto`'s next pose) until the wires are
/// re-tensioned and hold again; during the E-stop it is refused outright.
#[test]
fn after_an_estop_step_4_jogs_only_once_every_wire_holds_again() {
    let mut a = app_on_poses();
    send(&mut a, [key(KeyCode::F(12))]);
    assert!(a.estop.engaged);
    // The script's `goto pose` is the wizard's `g`: refused with a reason.
    go_refused(&mut a, "refused: the emergency stop");
    send(&mut a, [ch('R'), ch('y')]);
    assert!(!a.estop.engaged);
    assert!(a.notice.as_deref().unwrap().contains("t re-tensions"));
    // The controllers went IDLE; even reporting tension, nothing moves before t.
    let centre = scenario().start_pose;
    rig_at(&mut a, &centre, 50.0, Mode::Idle);
    assert!(jog_refused(&mut a, 0.2));
    go_refused(&mut a, "refused: re-tension");
    // A rig that still says Tension (telemetry in flight) does not stand in for t.
    rig_at(&mut a, &centre, 50.0, Mode::Tension);
    assert!(jog_refused(&mut a, 0.3));
    send(&mut a, [ch('t')]);
    assert!(a.attach.pretensioned);
    let fx = send(&mut a, [ch('g')]);
    assert!(
        has(&fx, |e| matches!(e, Effect::CheckJog(_))),
        "{:?}",
        a.notice
    );
    // And a wire that stops holding mid-session stops the next jog again.
    a.poses.motion = Motion::Idle;
    let r4 = a.wires[4].reading;
    send(&mut a, [telemetry(4, r4, 0.0, 2.0, Mode::Tension)]);
    assert!(jog_refused(&mut a, 0.4));
    assert!(
        a.notice.as_deref().unwrap().contains("w5 (TEN 2 N)"),
        "{:?}",
        a.notice
    );
}

/// A winch whose own watchdog stopped it while its wire was being attached (a moteus or an
/// ODrive on a host that stalled) is named, with how to go on; `i` puts it under impedance
/// again.
#[test]
fn a_watchdog_during_an_attachment_says_how_to_go_on() {
    let mut a = app();
    a.step = Step::Attachment;
    rig_at(&mut a, &scenario().start_pose, 50.0, Mode::Idle);
    let r0 = a.wires[0].reading;
    send(&mut a, [ch('i')]);
    assert_eq!(a.attach.phase[0], AttachPhase::Impedance);
    send(
        &mut a,
        [telemetry_faulted(
            0,
            r0,
            0.0,
            0.0,
            Mode::Idle,
            wirecal::link::protocol::Faults::WATCHDOG,
        )],
    );
    let notice = a.notice.clone().unwrap_or_default();
    assert!(
        notice.contains("watchdog of w1 fired during its attachment")
            && notice.contains("i puts it under impedance again"),
        "{notice}"
    );
    let fx = send(&mut a, [ch('i')]);
    assert!(has(&fx, |e| matches!(
        e,
        Effect::Mode {
            wire: 0,
            mode: Message::Impedance { .. }
        }
    )));
}

/// A watchdog that fired or a port that came back: the wizard no longer knows what the
/// winches hold, and asks for `t` again.
#[test]
fn a_watchdog_or_a_reconnect_asks_for_re_tensioning() {
    for event in ["watchdog", "reconnect"] {
        let mut a = app_on_poses();
        let msg = match event {
            "watchdog" => Msg::Link(wirecal::link::LinkEvent::Telemetry {
                port: 0,
                node: wirecal::link::protocol::Address(2),
                seq: 1,
                telemetry: wirecal::link::protocol::Telemetry {
                    time_us: 0,
                    length: a.wires[1].reading,
                    speed: 0.0,
                    tension: Some(50.0),
                    mode: Mode::Hold,
                    faults: wirecal::link::protocol::Faults::WATCHDOG,
                },
            }),
            _ => Msg::Link(wirecal::link::LinkEvent::PortReconnected { port: 0 }),
        };
        send(&mut a, [msg]);
        assert!(!a.attach.pretensioned, "{event}");
        assert!(
            a.notice.as_deref().unwrap().contains("t re-tensions"),
            "{event}"
        );
        assert!(jog_refused(&mut a, 0.3), "{event}");
    }
}

/// Resuming a session that was exported and pushed: nothing is "not exported yet".
#[test]
fn a_resumed_session_that_was_exported_and_pushed_quits_without_asking() {
    let a0 = app();
    let samples = true_samples(&a0, 2);
    let mut records = wizard_step4_journal().records;
    for s in &samples {
        records.push(record(
            1.0,
            Entry::Sample {
                id: s.id.clone(),
                readings: s.readings.clone(),
                tensions: None,
                external: None,
            },
        ));
    }
    let exported = |t: &str| record(2.0, Entry::Action { text: t.to_owned() });
    records.push(exported("wizard.step 6"));
    records.push(exported(
        "wizard.exported profiles/lab-8x4m/20261213T120000Z-recommissioning.yaml",
    ));
    records.push(exported("wizard.pushed ok=true"));
    let contents = JournalContents {
        records: records.clone(),
        cut: None,
    };
    let mut a = app();
    let fx = resume::restore(&mut a, resume::read(&contents));
    plan_now(&mut a, &fx);
    assert_eq!(a.poses.captured.len(), 2);
    assert!(!a.has_unexported());
    send(&mut a, [ch('q')]);
    assert!(a.quit, "asked: {:?}", a.overlay);
    // A sample captured after the export is unexported again.
    records.push(record(
        3.0,
        Entry::Sample {
            id: "p9".into(),
            readings: samples[0].readings.clone(),
            tensions: None,
            external: None,
        },
    ));
    let mut a = app();
    let fx = resume::restore(
        &mut a,
        resume::read(&JournalContents { records, cut: None }),
    );
    plan_now(&mut a, &fx);
    assert!(a.has_unexported());
}

/// A label with a space: the space is typed, no E-stop; F12 stops while typing.
#[test]
fn a_text_field_takes_spaces_and_f12_still_stops() {
    let mut a = app();
    a.input = Some(TextInput {
        target: Editing::Label,
        text: String::new(),
    });
    let fx = send(&mut a, "newcomer 80x24".chars().map(ch));
    assert!(!has(&fx, |e| matches!(e, Effect::Estop)));
    assert!(!a.estop.engaged);
    let fx = send(&mut a, [key(KeyCode::Enter)]);
    // It names the file: the space is typed, and the file name has `-` for it.
    assert_eq!(a.reconfig.label, "newcomer-80x24");
    assert!(has(
        &fx,
        |e| matches!(e, Effect::Journal(t) if t.to_string() == "wizard.label newcomer-80x24")
    ));
    assert!(a.notice.as_deref().unwrap().contains("a space becomes -"));
    a.input = Some(TextInput {
        target: Editing::Label,
        text: "x".into(),
    });
    let fx = send(&mut a, [key(KeyCode::F(12))]);
    assert!(has(&fx, |e| matches!(e, Effect::Estop)));
    assert!(a.estop.engaged);
    // The key bar and the help name both keys.
    assert!(
        wirecal::wizard::steps::global_rows()
            .iter()
            .any(|(k, what)| *k == "Space/F12" && *what == "EMERGENCY STOP")
    );
}

/// A jog that arrives says so; Enter pressed on the way says the capture is queued, and
/// nothing is said captured until it is.
#[test]
fn arrival_is_announced_and_an_early_enter_is_queued() {
    let mut a = app_on_poses();
    send(&mut a, [ch('g')]);
    assert_eq!(a.poses.motion, Motion::Jogging);
    send(&mut a, [Msg::Tick(0.15)]);
    assert!(!a.poses.arrived());
    send(&mut a, [key(KeyCode::Enter)]);
    let n = a.notice.clone().unwrap();
    assert!(n.starts_with("capture queued"), "{n}");
    assert!(a.poses.captured.is_empty());
    // Without Enter: arrived, and the status says what to do.
    let mut b = app_on_poses();
    send(&mut b, [ch('g')]);
    let mut t = 0.1;
    while !b.poses.arrived() && t < 60.0 {
        t += 0.1;
        send(&mut b, [Msg::Tick(t)]);
    }
    assert!(b.poses.arrived());
    assert_eq!(b.notice.as_deref(), Some("arrived — Enter captures"));
    assert_eq!(b.poses.motion, Motion::Jogging);
}

/// `i` on a pretensioned wire asks before making it slack; y does and says the wires are no
/// longer pretensioned.
#[test]
fn impedance_on_a_pretensioned_wire_asks_first() {
    let mut a = app_on_poses();
    a.step = Step::Attachment;
    a.notice = Some("pretensioned: Tab goes on to the poses".into());
    let fx = send(&mut a, [ch('i')]);
    assert!(fx.is_empty(), "{fx:?}");
    assert!(a.notice.as_deref().unwrap().contains("w1 is pretensioned"));
    send(&mut a, [ch('n')]);
    assert!(a.attach.pretensioned);
    assert_eq!(a.attach.phase[0], AttachPhase::Attached);
    assert_eq!(a.notice.as_deref(), Some("w1 stays pretensioned"));
    send(&mut a, [ch('i')]);
    let fx = send(&mut a, [ch('y')]);
    assert!(has(&fx, |e| matches!(
        e,
        Effect::Mode {
            wire: 0,
            mode: Message::Impedance { .. }
        }
    )));
    assert!(!a.attach.pretensioned);
    assert_eq!(a.attach.phase[0], AttachPhase::Impedance);
    assert!(
        a.notice
            .as_deref()
            .unwrap()
            .contains("no longer pretensioned")
    );
    // An E-stop voids a question: R then y clears the stop, not the question.
    let mut b = app_on_poses();
    b.step = Step::Attachment;
    send(&mut b, [ch('i'), ch(' '), ch('R'), ch('y')]);
    assert!(!b.estop.engaged);
    assert_eq!(b.attach.phase[0], AttachPhase::Attached);
}

/// Faults are named, not a hex number.
#[test]
fn faults_are_decoded_by_name() {
    use wirecal::link::protocol::Faults;
    use wirecal::wizard::app::fault_names;
    assert_eq!(fault_names(Faults::ESTOP), "ESTOP");
    assert_eq!(fault_names(Faults::ESTOP | Faults::SLACK), "ESTOP+SLACK");
    assert_eq!(fault_names(Faults(0x8001)), "ESTOP+0x8000");
    let mut a = app_on_poses();
    send(
        &mut a,
        [Msg::Link(wirecal::link::LinkEvent::Faults {
            node: wirecal::link::protocol::Address(3),
            faults: Faults::ESTOP | Faults::OVERTENSION,
            previous: Faults::NONE,
        })],
    );
    assert_eq!(a.notice.as_deref(), Some("w3: faults ESTOP+OVERTENSION"));
}

/// While the platform moves every tick sends setpoints; once it has arrived, unchanged
/// setpoints go out once a second only (a held platform does not fill the journal).
#[test]
fn unchanged_setpoints_are_repeated_once_a_second() {
    let mut a = app_on_poses();
    send(&mut a, [ch('g')]);
    assert_eq!(a.poses.motion, Motion::Jogging);
    let mut t = a.now;
    let (mut moving, mut ticks) = (0, 0);
    while !a.poses.arrived() {
        t += 0.05;
        ticks += 1;
        assert!(ticks < 2000, "never arrived");
        let fx = send(&mut a, [Msg::Tick(t)]);
        moving += fx
            .iter()
            .filter(|e| matches!(e, Effect::Positions(_)))
            .count();
    }
    assert!(ticks > 5, "{ticks}");
    assert_eq!(moving, ticks, "one set of setpoints per tick while moving");
    let mut held = Vec::new();
    for _ in 0..60 {
        t += 0.05;
        if has(&send(&mut a, [Msg::Tick(t)]), |e| {
            matches!(e, Effect::Positions(_))
        }) {
            held.push(t);
        }
    }
    assert!((2..=4).contains(&held.len()), "3 s held: {held:?}");
    assert!(held.windows(2).all(|w| w[1] - w[0] >= 0.99), "{held:?}");
}

/// Step 1 plans with the reading noise the robot's last calibration estimated (from the
/// profile store), and says so; without one, with the profile's own assumption.
#[test]
fn step_1_plans_with_the_noise_the_last_calibration_estimated() {
    let mut a = app();
    let plan_profile = |fx: Effect| match fx {
        Effect::Plan(r) => r.profile,
        other => panic!("{other:?}"),
    };
    let assumed = plan_profile(a.request_plan());
    assert!(
        assumed
            .uncertainty
            .iter()
            .all(|u| u.length_sigma() == 0.001),
        "{:?}",
        assumed.uncertainty
    );
    let estimated = vec![4e-5; a.wire_count()];
    a.planning_noise = Some((
        "profiles/lab-8x4m/20261214T101010Z-field.yaml".into(),
        estimated.clone(),
    ));
    let p = plan_profile(a.request_plan());
    let used: Vec<f64> = p.uncertainty.iter().map(|u| u.length_sigma()).collect();
    assert_eq!(used, estimated);
    // The nominal itself is not changed (it is what the calibration starts from).
    assert!(
        a.nominal
            .uncertainty
            .iter()
            .all(|u| u.length.is_none() || u.length == Some(0.001))
    );
}

/// Ticking a box replans from the same start while the pose sensor only jitters (so the
/// planner can reuse its candidates), and from where the platform is once it has moved.
#[test]
fn replans_start_where_the_last_did_while_the_sensed_pose_only_jitters() {
    let mut a = app();
    let sensed = |a: &mut wirecal::wizard::App, x: f64| {
        a.pose_sensor = Some(wirecal::wizard::app::SensedPose {
            at: 0.0,
            pose: [x, 0.1, 1.2, 0.0, 0.0, 0.0],
            sigma: [5e-4, 5e-4, 5e-4, 1e-3, 1e-3, 1e-3],
        });
    };
    let start = |e: &Effect| match e {
        Effect::Plan(req) => req.start,
        other => panic!("not a plan request: {other:?}"),
    };
    sensed(&mut a, 0.2);
    let first = start(&a.request_plan());
    assert_eq!(first, Pose::from_array([0.2, 0.1, 1.2, 0.0, 0.0, 0.0]));
    // Half a millimetre of sensor noise: the same start.
    sensed(&mut a, 0.2005);
    assert_eq!(start(&a.request_plan()), first);
    // Moved by 10 cm: the plan starts where the platform is.
    sensed(&mut a, 0.3);
    assert_eq!(
        start(&a.request_plan()),
        Pose::from_array([0.3, 0.1, 1.2, 0.0, 0.0, 0.0])
    );
}
