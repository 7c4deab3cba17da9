//! Every step rendered into ratatui's TestBackend at 80 × 24 and 160 × 48, compared with the
//! insta snapshots under tests/snapshots/ (review changes with `cargo insta review`, or
//! accept them with `INSTA_UPDATE=always`). NO_COLOR leaves every cell uncoloured.

use crate::wizard_util::*;
use crossterm::event::KeyCode;
use ratatui::Terminal;
use ratatui::backend::TestBackend;
use ratatui::style::Color;
use wirecal::link::protocol::{Faults, Mode};
use wirecal::wizard::app::{AttachPhase, Overlay};
use wirecal::wizard::msg::Msg;
use wirecal::wizard::{App, Step, view};

const SIZES: [(u16, u16); 2] = [(80, 24), (160, 48)];

fn render(app: &App, w: u16, h: u16) -> (String, ratatui::buffer::Buffer) {
    let mut terminal = Terminal::new(TestBackend::new(w, h)).unwrap();
    terminal.draw(|f| view::draw(f, app)).unwrap();
    let buffer = terminal.backend().buffer().clone();
    let mut text = String::new();
    for y in 0..h {
        for x in 0..w {
            text.push_str(buffer[(x, y)].symbol());
        }
        text.push('\n');
    }
    (text, buffer)
}

/// The app in each step, in a state worth seeing.
fn app_at(step: Step, color: bool) -> App {
    let mut a = app_on_poses();
    a.session.color = color;
    match step {
        Step::Reconfiguration | Step::Placement => {
            a.attach.phase = vec![AttachPhase::Waiting; 8];
            a.attach.pretensioned = false;
        }
        Step::Attachment => {
            a.attach.phase = vec![
                AttachPhase::Attached,
                AttachPhase::Attached,
                AttachPhase::Detected,
                AttachPhase::Impedance,
                AttachPhase::Waiting,
                AttachPhase::Waiting,
                AttachPhase::Waiting,
                AttachPhase::Waiting,
            ];
            a.attach.selected = 2;
            a.attach.pretensioned = false;
            update_all(&mut a, [telemetry(3, 3.1, 0.0, 21.0, Mode::Impedance)]);
            // Half a minute of w3 being pulled out and hooked on, for the live plots.
            let start = a.now;
            for k in 0..300 {
                let s = k as f64 * 0.1;
                let tension = if s < 20.0 { 5.0 } else { 50.0 };
                let reading = 2.4 + 0.3 * (s / 20.0).min(1.0);
                update_all(
                    &mut a,
                    [
                        telemetry(2, reading, 0.0, tension, Mode::Tension),
                        Msg::Tick(start + s),
                    ],
                );
            }
        }
        Step::Poses => {
            let samples = true_samples(&a, 3);
            capture_all(&mut a, samples);
        }
        Step::Calibration | Step::Export => {
            let samples = true_samples(&a, 12);
            capture_all(&mut a, samples);
            let fx = send(&mut a, [key(KeyCode::Tab)]);
            run_calibration(&mut a, &fx);
            if step == Step::Export {
                send(&mut a, [ch('a')]);
                send(
                    &mut a,
                    [Msg::Exported(Ok(
                        "profiles/lab-8x4m/20261213T120000Z-recommissioning.yaml".into(),
                    ))],
                );
            }
        }
    }
    a.step = step;
    a.notice = None;
    a
}

fn update_all(a: &mut App, msgs: impl IntoIterator<Item = Msg>) {
    send(a, msgs);
}

fn name(step: Step) -> &'static str {
    match step {
        Step::Reconfiguration => "1-reconfiguration",
        Step::Placement => "2-placement",
        Step::Attachment => "3-attachment",
        Step::Poses => "4-poses",
        Step::Calibration => "5-calibration",
        Step::Export => "6-export",
    }
}

#[test]
fn every_step_at_both_sizes() {
    for step in Step::ALL {
        let a = app_at(step, true);
        for (w, h) in SIZES {
            let (text, _) = render(&a, w, h);
            insta::assert_snapshot!(format!("{}-{w}x{h}", name(step)), text);
        }
    }
}

#[test]
fn overlays_and_the_emergency_stop() {
    let mut a = app_at(Step::Poses, true);
    a.overlay = Overlay::Help;
    insta::assert_snapshot!("help-160x48", render(&a, 160, 48).0);
    a.overlay = Overlay::QuitConfirm;
    insta::assert_snapshot!("quit-confirm-80x24", render(&a, 80, 24).0);
    a.overlay = Overlay::Help;
    insta::assert_snapshot!("help-80x24", render(&a, 80, 24).0);
    a.overlay = Overlay::None;
    send(&mut a, [ch(' ')]);
    insta::assert_snapshot!("estop-80x24", render(&a, 80, 24).0);
    // The controllers report the stop: every stopped node with its faults by name, how to
    // clear it, and the platform is not "idle (holding)".
    let faults = (0..8).map(|i| {
        let f = if i == 2 {
            Faults::ESTOP | Faults::SLACK
        } else {
            Faults::ESTOP
        };
        winch_faults(i, f)
    });
    send(&mut a, faults);
    let text = render(&a, 80, 24).0;
    assert!(text.contains("R then y clears it"), "{text}");
    assert!(
        a.estop_banner()
            .ends_with("w1,w2,w4,w5,w6,w7,w8: ESTOP; w3: ESTOP+SLACK"),
        "{}",
        a.estop_banner()
    );
    assert!(text.contains("w3: ESTOP+SLACK"), "{text}");
    assert!(!text.contains("idle (holding)"), "{text}");
    assert!(!text.contains("0x0001"), "{text}");
    insta::assert_snapshot!("estop-faults-80x24", text);
    insta::assert_snapshot!("estop-faults-160x48", render(&a, 160, 48).0);
}

fn winch_faults(wire: usize, faults: Faults) -> Msg {
    telemetry_faulted(wire, 3.0, 0.0, 48.0, Mode::Idle, faults)
}

/// After a resume (or an E-stop cleared) the winches report IDLE: step 4 shows each one's
/// mode and tension and says the wires must be re-tensioned.
#[test]
fn step_4_shows_each_winch_mode_and_tension() {
    let mut a = app_at(Step::Poses, true);
    a.attach.pretensioned = false;
    send(&mut a, (0..8).map(|i| winch_faults(i, Faults::NONE)));
    for (w, h) in SIZES {
        let text = render(&a, w, h).0;
        for i in 1..=8 {
            assert!(text.contains(&format!("w{i} IDLE 48")), "{w}x{h}: {text}");
        }
        assert!(text.contains("not holding: t re-tensions"), "{text}");
        assert!(!text.contains("idle (holding)"), "{text}");
    }
    insta::assert_snapshot!("4-poses-not-holding-80x24", render(&a, 80, 24).0);
}

/// Holding a pose: the plots highlight the wire furthest from settled (w5 still swings),
/// draw its hold target and name the settle test's figures, and the motion line says what settled means.
#[test]
fn step_4_while_settling_shows_the_settle_band() {
    let mut a = app_at(Step::Poses, true);
    // Twenty seconds of the platform coming to rest: w5 swings about its 60 N target
    // longest, the others sit on theirs.
    let start = a.now;
    for k in 0..200 {
        let s = k as f64 * 0.1;
        for (i, w) in a.wires.iter_mut().enumerate() {
            let swing = if i == 4 { 40.0 * (-s / 8.0).exp() } else { 0.0 };
            w.tension = Some(60.0 + swing * (s * 3.0).sin());
            w.reading = 2.5 + 0.01 * i as f64;
        }
        a.history.record(start + s, &a.wires);
    }
    a.now = start + 19.9;
    a.wires[4].tension = Some(75.0);
    a.poses.hold_target = Some(vec![60.0; 8]);
    a.poses.motion = wirecal::wizard::app::Motion::Settling;
    let text = render(&a, 160, 48).0;
    assert!(text.contains("w5 thick"), "{text}");
    assert!(text.contains("• target 60"), "{text}");
    assert!(text.contains("/7.5 N over 1 s"), "{text}");
    assert!(text.contains("every winch < 2 mm/s"), "{text}");
    insta::assert_snapshot!("4-poses-settling-160x48", text);
}

/// Typing a label: the key bar says F12 is the E-stop (Space is a space).
#[test]
fn the_key_bar_names_the_estop_key_while_typing() {
    let mut a = app_at(Step::Reconfiguration, true);
    send(&mut a, [ch('l')]);
    assert!(a.input.is_some());
    let text = render(&a, 80, 24).0;
    let bar = text.lines().nth(22).unwrap();
    assert!(bar.contains("F12 E-STOP"), "{bar}");
}

#[test]
fn no_color_means_no_colour_in_any_cell() {
    for step in Step::ALL {
        let mut a = app_at(step, false);
        send(&mut a, [ch(' ')]);
        for (w, h) in SIZES {
            let (_, buf) = render(&a, w, h);
            for cell in buf.content() {
                assert_eq!(cell.fg, Color::Reset, "{step:?} {w}x{h}: {cell:?}");
                assert_eq!(cell.bg, Color::Reset, "{step:?} {w}x{h}: {cell:?}");
            }
        }
        // With colour, something is coloured (the test is not vacuous).
        let a = app_at(step, true);
        let (_, buf) = render(&a, 80, 24);
        assert!(buf.content().iter().any(|c| c.fg != Color::Reset));
    }
}

#[test]
fn tiny_and_resized_terminals_do_not_panic() {
    for step in Step::ALL {
        let a = app_at(step, true);
        for (w, h) in [(1, 1), (20, 5), (40, 10), (79, 23), (200, 60)] {
            render(&a, w, h);
        }
    }
}
