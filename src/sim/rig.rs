//! The rig's physics (quasi-static, deliberately simple) and what its sensors read: the
//! winches' cable lengths and speeds, the platform pose, the wires attached or hanging, the
//! readings and tensions the controllers measure and the pose the tracker sees; also the
//! simulated operator's hands and the fault injection. [`SimRig`] is the whole rig; what
//! its nodes' firmware does with the protocol is [`super::node`]'s.
//!
//! Each winch has a paid-out cable length `l` with first-order dynamics (time constant
//! [`LENGTH_TIME_CONSTANT`]) towards what its mode asks, limited by `speed.max`. A wire is
//! either *attached* to the platform (taut) or hanging free. While every wire is attached
//! the platform pose is the forward kinematics of the *true* robot at the paid-out lengths,
//! warm-started from the last pose; otherwise the platform rests where it is. A reading is
//! `l + encoder re-homing + encoder.offset` plus noise.
//!
//! Straight cables (no wire of the true robot has `mass_per_length`): tensions are
//! approximated, as they were before the repository had statics, so that a straight rig
//! behaves exactly as it did when the sessions under `fixtures/sessions/` were recorded: an
//! attached wire under length control reads a fixed pretension ([`PRETENSION`], within the
//! wire's range) plus noise; a free wire reads ≈ 0, except in impedance mode, where it reads
//! the spring force `pretension + stiffness·(l − l₀)` as the operator pulls it out
//! ([`SimRig::pull`]); in tension mode it reads the setpoint. Tension control keeps a cable
//! taut: while every wire is attached, a winch in tension mode pays out exactly the true
//! geometric length to the platform, so readings held under tension control are consistent
//! with the true robot (lengths commanded from a wrong model are not).
//!
//! Sagging cables (some wire of the true robot has `mass_per_length`): each span hangs as
//! the elastic catenary of [`crate::model::catenary`], the model the calibration uses. A
//! winch's length is then the *unstretched* cable it paid out (what a real winch's encoder
//! counts), [`synth::paid_out`] of the true wire at the pose and its tension; straight wires
//! of such a rig stretch by their `ea`. An attached wire under length control reads the
//! tension the true robot's statics with the cables' weight give at the pose
//! ([`sagging_distribution`], within the wires' ranges); the platform pose is the forward
//! kinematics of the paid-out cable under the tensions the wires hold
//! ([`forward_kinematics_under_tension`]); a winch in tension mode pays out the sagging
//! span's cable at its setpoint.

use super::node::{Sensor, Winch};
use super::scenario::Scenario;
use crate::calib::synth;
use crate::link::protocol::{Address, Decoder, Faults, Frame, Mode, PoseReading, Telemetry, keys};
use crate::model::statics::{platform_wrench, sagging_distribution};
use crate::model::{
    ForwardOptions, Pose, Robot, TensionRange, cable_lengths, forward_kinematics,
    forward_kinematics_under_tension,
};
use crate::rng::Rng;

/// Time constant of the winches' length and speed loops, s.
pub const LENGTH_TIME_CONSTANT: f64 = 0.05;
/// The tension an attached wire of a rig with straight cables reads under length control, N
/// (approximated, not the statics: see the module documentation).
pub const PRETENSION: f64 = 50.0;

/// Fault injection on the link side of the whole rig.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Injection {
    /// Probability that an outgoing frame gets one byte changed (its checksum fails).
    pub(super) corrupt_rate: f64,
    /// Until this sim time the rig neither hears nor answers.
    pub(super) silent_until: f64,
}

/// What [`SimRig::winch_state`] shows of a simulated winch (truth, for tests).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WinchState {
    pub mode: Mode,
    pub length: f64,
    pub speed: f64,
    pub faults: Faults,
    pub attached: bool,
}

/// The simulated rig. See the module documentation.
pub struct SimRig {
    pub(super) truth: Robot,
    /// Reading minus true cable length, per wire: the nominal offset plus the re-homing.
    /// Fixed by the hardware: `encoder.offset` is what the controller *knows* of it (it
    /// converts with it), writing it does not move the readings.
    pub(super) true_offset: Vec<f64>,
    pub(super) winches: Vec<Winch>,
    pub(super) sensor: Option<Sensor>,
    pub(super) pose: Pose,
    pub(super) time: f64,
    pub(super) rng: Rng,
    pub(super) length_noise: f64,
    pub(super) tension_noise: f64,
    /// One per port the rig is served on: each bus has its own line stream.
    pub(super) decoders: Vec<Decoder>,
    /// What the rig sent, frame by frame, with the node that sent it (`None`: line noise).
    pub(super) out: Vec<(Option<Address>, Vec<u8>)>,
    pub(super) injection: Injection,
    /// Per winch: until this sim time it sends nothing (a node dropped off the bus).
    pub(super) winch_silent_until: Vec<f64>,
    /// Until this sim time the pose sensor reports this offset on top of the truth (a
    /// disturbed tracker: an outlier pose).
    pub(super) sensor_bias: Option<(f64, [f64; 6])>,
    /// Some wire of the true robot has `mass_per_length`: the cables hang as catenaries.
    pub(super) sagging: bool,
    /// A sagging rig's winch tensions that hold the platform at the pose they were solved
    /// for (`None` inside: the statics found none), kept until the platform moves.
    pub(super) held: Option<(Pose, Option<Vec<f64>>)>,
}

impl SimRig {
    pub fn new(scenario: &Scenario) -> SimRig {
        let lengths = cable_lengths(&scenario.truth, &scenario.start_pose)
            .unwrap_or_else(|_| vec![1.0; scenario.truth.wire_count()]);
        let winches = scenario
            .nominal
            .robot
            .wires
            .iter()
            .zip(&lengths)
            .enumerate()
            .map(|(i, (w, &l))| {
                Winch::power_on(
                    i,
                    &scenario.nominal.robot_name,
                    w,
                    scenario.winch_speed_max,
                    l,
                )
            })
            .collect();
        let mut rig = SimRig {
            truth: scenario.truth.clone(),
            true_offset: scenario
                .nominal
                .robot
                .wires
                .iter()
                .zip(&scenario.rehoming)
                .map(|(w, h)| w.offset + h)
                .collect(),
            winches,
            sensor: scenario.pose_sensor.map(Sensor::power_on),
            pose: scenario.start_pose,
            time: 0.0,
            rng: Rng::new(scenario.seed),
            length_noise: scenario.length_noise,
            tension_noise: scenario.tension_noise,
            decoders: Vec::new(),
            out: Vec::new(),
            injection: Injection::default(),
            winch_silent_until: Vec::new(),
            sensor_bias: None,
            sagging: scenario.truth.wires.iter().any(|w| w.mass_per_length > 0.0),
            held: None,
        };
        rig.hang_at_power_on();
        rig
    }

    /// A sagging rig powers on with its wires attached (as every rig does) and holding the
    /// platform at the start pose: each has paid out the sagging span's cable at the
    /// tension the statics give there, so that the platform stays where it is.
    fn hang_at_power_on(&mut self) {
        let Some(tensions) = self.holding_tensions().map(<[f64]>::to_vec) else {
            return;
        };
        let pose = self.pose;
        for (i, t) in tensions.into_iter().enumerate() {
            if let Some(l) = self.sagging_length(i, &pose, t) {
                let w = &mut self.winches[i];
                w.length = l;
                w.target = l;
            }
        }
    }

    /// Whether the rig's cables sag (some true wire has `mass_per_length`).
    pub fn sagging(&self) -> bool {
        self.sagging
    }

    /// A sagging rig's winch tensions that hold the platform at its present pose: the true
    /// robot's statics with the cables' weight, within the wires' ranges; `None` where no
    /// distribution holds it (or the cables are straight). Solved again only after the
    /// platform moved.
    pub fn holding_tensions(&mut self) -> Option<&[f64]> {
        if !self.sagging {
            return None;
        }
        if !matches!(&self.held, Some((p, _)) if *p == self.pose) {
            let limits: Vec<TensionRange> = self.truth.wires.iter().map(|w| w.tension).collect();
            let wrench = platform_wrench(&self.truth, &self.pose, None);
            let tensions = sagging_distribution(&self.truth, &self.pose, &wrench, &limits)
                .ok()
                .map(|d| d.winch);
            self.held = Some((self.pose, tensions));
        }
        self.held.as_ref().and_then(|(_, t)| t.as_deref())
    }

    /// Wire `i`'s cable length reading, m, without the reading's noise and without drawing
    /// from the noise stream (what a drive's own encoder has exactly, for the simulated
    /// moteus' position resets: they must not change the rig's random draws).
    pub(super) fn true_reading(&self, i: usize) -> f64 {
        self.winches[i].length + self.true_offset[i]
    }

    /// The tension in wire `i`'s cable, N, before any sensor's noise (what a load cell on
    /// the cable measures).
    pub(super) fn true_tension(&mut self, i: usize) -> f64 {
        let all_attached = self.winches.iter().all(|w| w.attached);
        let w = &self.winches[i];
        match w.mode {
            Mode::Tension => w.tension_setpoint,
            Mode::Impedance if !w.attached => {
                w.pretension + w.stiffness * (w.length - w.target).max(0.0) + w.damping * w.speed
            }
            Mode::Impedance => w.pretension.max(PRETENSION),
            _ if w.attached && all_attached => {
                let pretension = PRETENSION.clamp(w.tension_range.0, w.tension_range.1);
                match self.holding_tensions() {
                    Some(t) => t[i],
                    None => pretension,
                }
            }
            _ if w.attached => PRETENSION * 0.2,
            _ => 0.0,
        }
    }

    /// The unstretched cable wire `i` of a sagging rig pays out to the platform at `pose`
    /// under `tension`; `None` where the span has no solution (a tension too low for its
    /// weight).
    fn sagging_length(&self, i: usize, pose: &Pose, tension: f64) -> Option<f64> {
        synth::paid_out(
            &self.truth.wires[i],
            pose,
            tension,
            &self.truth.platform.gravity,
        )
        .ok()
    }

    /// Sim time, s since start.
    pub fn time(&self) -> f64 {
        self.time
    }

    /// The platform's true pose.
    pub fn pose(&self) -> Pose {
        self.pose
    }

    pub fn wire_count(&self) -> usize {
        self.winches.len()
    }

    /// The true state of winch `wire` (0-based), or `None` past the last wire.
    pub fn winch_state(&self, wire: usize) -> Option<WinchState> {
        self.winches.get(wire).map(|w| WinchState {
            mode: w.mode,
            length: w.length,
            speed: w.speed,
            faults: w.faults,
            attached: w.attached,
        })
    }

    /// A parameter as the controller holds it in non-volatile memory (after `SAVE`).
    pub fn saved_parameter(&self, wire: usize, key: &str) -> Option<f64> {
        self.winches.get(wire)?.saved.get(key).copied()
    }

    /// A word-valued parameter (`robot.name`, `wire.name`) as the controller holds it in
    /// non-volatile memory; `Some(None)` when it is not set.
    pub fn saved_word(&self, wire: usize, key: &str) -> Option<Option<String>> {
        let w = self.winches.get(wire)?;
        w.saved_words
            .get(key)
            .map(|t| t.map(|t| t.as_str().to_owned()))
    }

    /// Replace winch `wire`'s controller by another unit with serial number `serial` that
    /// holds the same parameters (a swapped board): `HELLO` reports the new serial.
    pub fn swap_controller(&mut self, wire: usize, serial: &str) {
        if let Some(w) = self.winches.get_mut(wire) {
            w.serial = serial.to_owned();
        }
    }

    /// The pose sensor's address, if the rig has one.
    pub fn sensor_address(&self) -> Option<Address> {
        self.sensor.as_ref().map(|s| s.spec.address)
    }

    /// Bytes from the host on a port of the pose sensor's own (when the winches are drives
    /// behind adapters, the sensor still speaks wirecal-protocol).
    pub fn receive_sensor(&mut self, bytes: &[u8]) {
        if let Some(a) = self.sensor_address() {
            self.receive_on(1, bytes, Some(&[a]));
        }
    }

    /// What the pose sensor sent since the last call; the winches' frames are dropped (their
    /// drives talk to them, not the host).
    pub fn take_sensor_output(&mut self) -> Vec<u8> {
        let sensor = self.sensor_address();
        let split = self.take_output_split(&[Some(sensor.into_iter().collect())]);
        match sensor {
            Some(_) => split.into_iter().next().unwrap_or_default(),
            None => Vec::new(),
        }
    }

    /// Everything the rig has sent since the last call, as one stream.
    pub fn take_output(&mut self) -> Vec<u8> {
        self.out.drain(..).flat_map(|(_, bytes)| bytes).collect()
    }

    /// What the rig has sent since the last call, split over ports: port `k` carries the
    /// frames of the nodes in `ports[k]` (`None`: every node) and all line noise.
    pub fn take_output_split(&mut self, ports: &[Option<Vec<Address>>]) -> Vec<Vec<u8>> {
        let mut split = vec![Vec::new(); ports.len()];
        for (src, bytes) in self.out.drain(..) {
            for (k, nodes) in ports.iter().enumerate() {
                let wired = match (src, nodes) {
                    (None, _) | (_, None) => true,
                    (Some(a), Some(list)) => list.contains(&a),
                };
                if wired {
                    split[k].extend_from_slice(&bytes);
                }
            }
        }
        split
    }

    // ---- operator and fault injection ----

    /// The operator pulls `extra` metres of cable out of winch `wire` by hand. A winch in
    /// impedance mode yields (the cable pays out, the tension reads the spring force); in
    /// any other mode the drive or brake holds and nothing moves. Detaches the wire.
    pub fn pull(&mut self, wire: usize, extra: f64) {
        if let Some(w) = self.winches.get_mut(wire) {
            w.attached = false;
            if w.mode == Mode::Impedance && extra.is_finite() {
                w.length = (w.length + extra).max(0.0);
            }
        }
    }

    /// The operator hooks wire `wire` onto the platform: the cable becomes taut at the true
    /// length to its attachment at the present pose.
    pub fn attach(&mut self, wire: usize) {
        let Ok(lengths) = cable_lengths(&self.truth, &self.pose) else {
            return;
        };
        let Some(&geometric) = lengths.get(wire) else {
            return;
        };
        let mut l = geometric;
        if self.sagging {
            // The cable hooked on hangs at the tension it then holds (or, where that cannot
            // hold its weight, at the least of its range).
            self.winches[wire].attached = true;
            let pose = self.pose;
            let held = self.true_tension(wire);
            l = self
                .sagging_length(wire, &pose, held)
                .or_else(|| self.sagging_length(wire, &pose, self.truth.wires[wire].tension.min))
                .unwrap_or(geometric);
        }
        if let Some(w) = self.winches.get_mut(wire) {
            w.attached = true;
            w.length = l;
            if matches!(w.mode, Mode::Hold | Mode::Impedance | Mode::Position) {
                w.target = l;
            }
        }
    }

    /// Detach wire `wire` from the platform (it hangs free).
    pub fn detach(&mut self, wire: usize) {
        if let Some(w) = self.winches.get_mut(wire) {
            w.attached = false;
        }
    }

    /// Change one byte of each outgoing frame with this probability (0 to 1).
    pub fn set_corruption(&mut self, rate: f64) {
        self.injection.corrupt_rate = if rate.is_finite() {
            rate.clamp(0.0, 1.0)
        } else {
            0.0
        };
    }

    /// Send these bytes as they are (line noise).
    pub fn inject_bytes(&mut self, bytes: &[u8]) {
        self.out.push((None, bytes.to_vec()));
    }

    /// For `seconds` of sim time, hear nothing and answer nothing (a cut line, a hung
    /// controller board). The winches' own control goes on, and so do their watchdogs.
    pub fn go_silent(&mut self, seconds: f64) {
        if seconds.is_finite() && seconds > 0.0 {
            self.injection.silent_until = self.time + seconds;
        }
    }

    /// Winch `wire` sends nothing for `seconds` (it dropped off the bus and comes back).
    pub fn silence_winch(&mut self, wire: usize, seconds: f64) {
        if wire < self.winches.len() && seconds.is_finite() && seconds > 0.0 {
            if self.winch_silent_until.len() < self.winches.len() {
                self.winch_silent_until.resize(self.winches.len(), 0.0);
            }
            self.winch_silent_until[wire] = self.time + seconds;
        }
    }

    /// For `seconds`, the pose sensor reports the true pose plus `offset` (x y z m, rotation
    /// vector rad): an outlier pose for whatever is captured meanwhile.
    pub fn bias_sensor(&mut self, offset: [f64; 6], seconds: f64) {
        if seconds.is_finite() && seconds > 0.0 && offset.iter().all(|v| v.is_finite()) {
            self.sensor_bias = Some((self.time + seconds, offset));
        }
    }

    /// The pose sensor reports the truth again.
    pub fn clear_sensor_bias(&mut self) {
        self.sensor_bias = None;
    }

    /// Raise fault bits on winch `wire`, as its firmware would. Drive, encoder and brake
    /// faults put it in IDLE, the others in HOLD (as `wirecal-protocol(7)` says).
    pub fn raise_fault(&mut self, wire: usize, faults: Faults) {
        if let Some(w) = self.winches.get_mut(wire) {
            w.faults = w.faults | faults;
            if faults.0 & (Faults::DRIVE.0 | Faults::ENCODER.0 | Faults::BRAKE.0) != 0 {
                w.mode = Mode::Idle;
            } else if w.mode != Mode::Idle {
                w.mode = Mode::Hold;
                w.target = w.length;
            }
        }
    }

    // ---- time ----

    /// Advance sim time by `dt` seconds: control loops, watchdogs, platform, telemetry.
    pub fn step(&mut self, dt: f64) {
        if !(dt.is_finite() && dt > 0.0) {
            return;
        }
        // The watchdog is judged at the time the step starts: frames read just before it
        // were stamped with that time, though they came in while the server's thread was
        // held up (a loaded machine); a stall of the simulator's own thread is then not
        // blamed on the host. A host that is really silent trips it one step later.
        let before = self.time;
        self.time += dt;
        let alpha = (dt / LENGTH_TIME_CONSTANT).min(1.0);
        for w in &mut self.winches {
            let timeout = w.param(keys::WATCHDOG_TIMEOUT);
            let guarded = matches!(
                w.mode,
                Mode::Impedance | Mode::Tension | Mode::Velocity | Mode::Position
            );
            if guarded && before - w.last_host > timeout {
                w.mode = Mode::Hold;
                w.target = w.length;
                w.faults = w.faults | Faults::WATCHDOG;
            }
            let speed_max = w.param(keys::SPEED_MAX).abs();
            let wanted = match w.mode {
                Mode::Idle | Mode::Impedance | Mode::Tension => 0.0,
                Mode::Hold | Mode::Position => {
                    ((w.target - w.length) / LENGTH_TIME_CONSTANT).clamp(-speed_max, speed_max)
                }
                Mode::Velocity => w.velocity,
            };
            w.speed = if w.mode == Mode::Idle {
                0.0
            } else {
                w.speed + (wanted - w.speed) * alpha
            };
            w.length = (w.length + w.speed * dt).max(0.0);
        }
        if self.sagging && self.winches.iter().all(|w| w.attached) && self.winches.len() >= 6 {
            self.hang();
        } else if self.winches.iter().all(|w| w.attached) && self.winches.len() >= 6 {
            let lengths: Vec<f64> = self.winches.iter().map(|w| w.length).collect();
            if let Ok(sol) = forward_kinematics(
                &self.truth,
                &lengths,
                Some(&self.pose),
                &ForwardOptions {
                    max_iterations: 20,
                    ..ForwardOptions::default()
                },
            ) && sol.pose.is_finite()
            {
                self.pose = sol.pose;
            }
            // A winch under tension control keeps its cable taut: it reels in or pays out
            // until the cable runs straight to the platform, so its length is the true
            // geometric one at the pose (the other winches' lengths, when they disagree
            // with the true geometry, only decide where the platform is).
            if self.winches.iter().any(|w| w.mode == Mode::Tension)
                && let Ok(geometric) = cable_lengths(&self.truth, &self.pose)
            {
                for (w, l) in self.winches.iter_mut().zip(geometric) {
                    if w.mode == Mode::Tension {
                        w.length = l;
                        w.target = l;
                    }
                }
            }
        }
        self.stream(self.time);
    }

    /// The platform on sagging cables, every wire attached: where the paid-out cable puts
    /// it under the tensions the wires hold; then each winch in tension mode pays out the
    /// sagging span's cable at its setpoint (as [`Self::step`] does for straight cables).
    fn hang(&mut self) {
        let lengths: Vec<f64> = self.winches.iter().map(|w| w.length).collect();
        let tensions: Vec<f64> = (0..self.winches.len())
            .map(|i| self.true_tension(i))
            .collect();
        if let Ok(sol) = forward_kinematics_under_tension(
            &self.truth,
            &lengths,
            &tensions,
            Some(&self.pose),
            &ForwardOptions {
                max_iterations: 20,
                ..ForwardOptions::default()
            },
        ) && sol.pose.is_finite()
        {
            self.pose = sol.pose;
        }
        let pose = self.pose;
        for i in 0..self.winches.len() {
            let w = &self.winches[i];
            if w.mode == Mode::Tension
                && let Some(l) = self.sagging_length(i, &pose, w.tension_setpoint)
            {
                let w = &mut self.winches[i];
                w.length = l;
                w.target = l;
            }
        }
    }

    // ---- what the sensors read ----

    fn time_us(&self) -> u64 {
        (self.time * 1e6) as u64
    }

    pub(super) fn telemetry(&mut self, i: usize) -> Telemetry {
        let noise_l = self.length_noise * self.rng.normal();
        let noise_t = self.tension_noise * self.rng.normal();
        let tension = self.true_tension(i);
        let w = &self.winches[i];
        let reading = w.length + self.true_offset[i] + noise_l;
        Telemetry {
            time_us: self.time_us(),
            length: reading,
            speed: w.speed,
            // Absurd gains from the host must not make the frame unencodable.
            tension: Some((tension + noise_t).clamp(0.0, 1e9)),
            mode: w.mode,
            faults: w.faults,
        }
    }

    pub(super) fn pose_reading(&mut self) -> Option<PoseReading> {
        let s = self.sensor.as_ref()?.spec;
        let mut pose = self.pose.to_array();
        if let Some((until, offset)) = self.sensor_bias
            && self.time < until
        {
            for (v, o) in pose.iter_mut().zip(offset) {
                *v += o;
            }
        }
        for (k, v) in pose.iter_mut().enumerate() {
            let sigma = if k < 3 {
                s.sigma_position
            } else {
                s.sigma_orientation
            };
            *v += sigma * self.rng.normal();
        }
        let (p, o) = (s.sigma_position, s.sigma_orientation);
        Some(PoseReading {
            time_us: self.time_us(),
            pose,
            sigma: [p, p, p, o, o, o],
        })
    }

    /// Put a frame on the line, unless the sender is silenced; with fault injection, maybe
    /// with one byte changed.
    pub(super) fn send(&mut self, frame: &Frame) {
        if self.time < self.injection.silent_until {
            return;
        }
        if let Some(until) = usize::from(frame.src.0)
            .checked_sub(1)
            .and_then(|w| self.winch_silent_until.get(w))
            && self.time < *until
        {
            return;
        }
        let mut bytes = Vec::with_capacity(80);
        if frame.encode(&mut bytes).is_err() {
            return;
        }
        if self.injection.corrupt_rate > 0.0 && self.rng.unit() < self.injection.corrupt_rate {
            // Flip a bit of a digit or letter after the `$`: the checksum no longer matches,
            // and no `$` or newline is created.
            let len = bytes.len();
            if len > 7 {
                let k = 1 + self.rng.index(len - 7);
                bytes[k] ^= 0x01;
                if matches!(bytes[k], b'$' | b'\n' | b'\r') {
                    bytes[k] = b'#';
                }
            }
        }
        self.out.push((Some(frame.src), bytes));
    }
}
