//! Simulated moteus controllers behind one simulated fdcanusb, in front of the simulated rig:
//! the controller with CAN id i + 1 moves wire i, and the fdcanusb speaks its text protocol
//! (`can send` / `OK` / `rcv`) carrying the moteus register protocol
//! (`link::adapter::moteus_protocol`, after mjbots' reference documentation).
//!
//! One file of about 760 lines and its tests because it is one simulated controller: the
//! modes, the watchdog, the configuration in RAM and flash, the output frame and the load
//! cell all act on the same per-controller state that each CAN frame reads and writes.
//!
//! The physics is the rig's, as for the simulated ODrive boards: position mode with full
//! gains holds or goes to a position, with `kp_scale` 0 it follows a velocity, with both
//! scales 0 it holds the feed-forward torque (a tension), and with scales between it is a
//! spring and damper (moteus has impedance natively). A controller whose position-mode
//! commands stop for longer than its watchdog timeout enters timeout mode (latched until a
//! stop), as the firmware does. Each controller also has a configuration ([`SIM_CONFIG`]),
//! in RAM and in flash, reached through the diagnostic stream tunnelled in the CAN frames
//! (`conf get`/`conf set`/`conf write`/`conf load`, answered on the stream when polled);
//! `servo.default_timeout_s` is the watchdog timeout of a command that gives none.
//!
//! A controller given a load cell ([`SimMoteus::set_tension_sensor`]) serves, on that aux
//! analog input's register, the cable's true tension through the load cell's scale and
//! offset, with a load cell's own noise ([`SIM_LOAD_CELL_NOISE`]) and clamped to the ADC's
//! range 0–1 as the real input is.
//!
//! The reported output position follows `motor_position.output.sign` and `.offset` as the
//! firmware applies them (mjbots' moteus `fw/motor_position.h`, `ISR_UpdateOutput`; the
//! reference's "motor_position.output.offset/sign"): position = sign × (raw + offset), where
//! raw is the output position with sign 1 and offset 0; velocity and torque (reported and
//! commanded) are signed the same way (`fw/bldc_servo.h`: the PID's torque and the measured
//! q current are multiplied by the sign). Writing either value (`conf set`, `conf load`)
//! resets the position tracking as the firmware's `HandleConfigUpdate` does: the position
//! starts again from the absolute encoder, within half an output revolution, losing whole
//! turns. `d exact`, `d nearest` and `d cfg-set-output` (the reference's diagnostic
//! protocol, "d exact", "d nearest", "d cfg-set-output"; `fw/board_debug.cc`) set it again.
//! A simulated controller powers on as though referenced: its position is the raw one.

use std::sync::{Arc, Mutex, MutexGuard};

use super::rig::SimRig;
use crate::link::adapter::WinchMechanics;
use crate::link::adapter::moteus::TensionSensor;
use crate::link::adapter::moteus_protocol::{self as proto, Line, Subframe, mode, reg};
use crate::link::protocol::{Address, Frame, Message};

/// The position-loop gains of the simulated controllers (moteus' defaults), N·m per
/// revolution and N·m·s per revolution: `kp_scale`/`kd_scale` scale these.
pub const SIM_KP: f64 = 4.0;
pub const SIM_KD: f64 = 0.05;
/// The watchdog timeout of a position-mode command, s (moteus' default).
pub const SIM_WATCHDOG_TIMEOUT: f64 = 0.1;
/// The firmware version the simulated controllers report (register 0x101).
pub const SIM_FIRMWARE: i32 = 0x0000_0108;

/// The noise of a simulated load cell, N (1σ): a strain-gauge cell and amplifier on a 12-bit
/// ADC are good to a few tenths of a newton on a lab winch's range.
pub const SIM_LOAD_CELL_NOISE: f64 = 0.3;
/// The seed of the load cells' noise: their own stream, so that a load cell changes none of
/// the rig's readings.
const LOAD_CELL_SEED: u64 = 0x10ad_ce11;

/// The configurable values the simulated controllers have (reference.md "C. Configurable
/// values") and their factory values: the phase current limit (A), the velocity above which
/// output power is limited (rev/s) and the watchdog timeout of a position command that does
/// not give its own (s).
pub const SIM_CONFIG: [(&str, f64); 3] = [
    ("servo.max_current_A", 20.0),
    ("servo.max_velocity", 50.0),
    ("servo.default_timeout_s", SIM_WATCHDOG_TIMEOUT),
];

/// The output position's sign and offset (reference.md "motor_position.output.offset/sign":
/// the offset in output revolutions, the sign −1 or 1), as they leave the factory.
pub const OUTPUT_SIGN: &str = "motor_position.output.sign";
pub const OUTPUT_OFFSET: &str = "motor_position.output.offset";

/// The mode of each aux pin (`aux[12].pins.X.mode`, reference.md "C. Configurable values"):
/// 0, not connected, from the factory; 16 (analog input) on the pin of a load cell.
pub const SIM_AUX_PIN_MODES: [&str; 10] = [
    "aux1.pins.0.mode",
    "aux1.pins.1.mode",
    "aux1.pins.2.mode",
    "aux1.pins.3.mode",
    "aux1.pins.4.mode",
    "aux2.pins.0.mode",
    "aux2.pins.1.mode",
    "aux2.pins.2.mode",
    "aux2.pins.3.mode",
    "aux2.pins.4.mode",
];

/// `aux[12].pins.X.mode` of an analog input.
pub const AUX_PIN_ANALOG_IN: f64 = 16.0;

/// The factory configuration: [`SIM_CONFIG`] and every aux pin not connected.
fn factory_config() -> Vec<(&'static str, f64)> {
    let mut config = SIM_CONFIG.to_vec();
    config.extend([(OUTPUT_SIGN, 1.0), (OUTPUT_OFFSET, 0.0)]);
    config.extend(SIM_AUX_PIN_MODES.iter().map(|&k| (k, 0.0)));
    config
}

#[derive(Debug, Clone)]
struct Controller {
    wire: usize,
    mechanics: WinchMechanics,
    mode: i8,
    fault: i8,
    position: f64,
    velocity: f64,
    torque: f64,
    kp_scale: f64,
    kd_scale: f64,
    watchdog_timeout: f64,
    last_command: f64,
    /// The configuration in RAM and in flash (`conf write` copies one to the other).
    config: Vec<(&'static str, f64)>,
    stored: Vec<(&'static str, f64)>,
    /// The diagnostic stream: host text not yet a whole line, answers not yet polled.
    diagnostic_in: Vec<u8>,
    diagnostic_out: Vec<u8>,
    /// A load cell on an aux analog input.
    tension_sensor: Option<TensionSensor>,
    /// Output revolutions added to sign × (raw + offset) by the position tracking: 0 at
    /// power-on, set by a reset and by `d exact`/`d nearest` (RAM only, as in the firmware).
    shift: f64,
}

impl Controller {
    fn value(&self, item: &str) -> Option<f64> {
        self.config
            .iter()
            .find(|(k, _)| *k == item)
            .map(|(_, v)| *v)
    }

    /// The output sign and offset in force: the firmware takes any sign ≥ 0 as 1 and any
    /// other as −1 (`HandleConfigUpdate`).
    fn output(&self) -> (f64, f64) {
        let sign = match self.value(OUTPUT_SIGN) {
            Some(s) if s < 0.0 => -1.0,
            _ => 1.0,
        };
        (sign, self.value(OUTPUT_OFFSET).unwrap_or(0.0))
    }

    /// The reported output position, rev, for the raw one.
    fn reported(&self, raw: f64) -> f64 {
        let (sign, offset) = self.output();
        sign * (raw + offset) + self.shift
    }

    /// The raw output position, rev, of a position in the controller's own frame.
    fn raw_of(&self, position: f64) -> f64 {
        let (sign, offset) = self.output();
        sign * (position - self.shift) - offset
    }

    /// The position tracking starts again (a configuration change): from the absolute
    /// encoder, within half an output revolution (`WrapBalancedCpr` over one revolution,
    /// `rotor_to_output_ratio` 1).
    fn reset_position(&mut self, raw: f64) {
        self.shift = 0.0;
        let p = self.reported(raw);
        self.shift = wrap_balanced(p) - p;
    }

    /// `d nearest`: the position consistent with the absolute encoder nearest `value`.
    fn nearest(&mut self, raw: f64, value: f64) {
        self.shift = 0.0;
        let p = self.reported(raw);
        let w = wrap_balanced(p);
        self.shift = w + (value - w).round() - p;
    }
}

/// `value` wrapped into [−0.5, 0.5) revolutions.
fn wrap_balanced(value: f64) -> f64 {
    value - (value + 0.5).floor()
}

/// The simulated fdcanusb and its controllers: a pure state machine like [`SimRig`].
pub struct SimMoteus {
    rig: Arc<Mutex<SimRig>>,
    controllers: Vec<Controller>,
    line: Vec<u8>,
    out: Vec<u8>,
    seq: u16,
    next_heartbeat: f64,
    silent_until: f64,
    /// The pose sensor's frames (it speaks wirecal-protocol on a port of its own).
    sensor_out: Vec<u8>,
    load_cell_noise: crate::rng::Rng,
}

fn lock<T>(m: &Mutex<T>) -> MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl SimMoteus {
    pub fn new_shared(
        rig: Arc<Mutex<SimRig>>,
        mechanics: impl Fn(usize) -> WinchMechanics,
    ) -> SimMoteus {
        let n = lock(&rig).wire_count();
        SimMoteus {
            controllers: (0..n)
                .map(|wire| Controller {
                    wire,
                    mechanics: mechanics(wire),
                    mode: mode::STOPPED,
                    fault: 0,
                    position: f64::NAN,
                    velocity: 0.0,
                    torque: 0.0,
                    kp_scale: 1.0,
                    kd_scale: 1.0,
                    watchdog_timeout: SIM_WATCHDOG_TIMEOUT,
                    last_command: 0.0,
                    config: factory_config(),
                    stored: factory_config(),
                    diagnostic_in: Vec::new(),
                    diagnostic_out: Vec::new(),
                    tension_sensor: None,
                    shift: 0.0,
                })
                .collect(),
            rig,
            line: Vec::new(),
            out: Vec::new(),
            seq: 0,
            next_heartbeat: 0.0,
            silent_until: f64::NEG_INFINITY,
            sensor_out: Vec::new(),
            load_cell_noise: crate::rng::Rng::new(LOAD_CELL_SEED),
        }
    }

    /// Give wire `wire`'s controller a load cell on `sensor.input`, read through
    /// `sensor.scale` and `sensor.offset` (as a rig file's `tension_sensor:` describes it).
    /// The pin is configured as an analog input, in RAM and in flash.
    pub fn set_tension_sensor(&mut self, wire: usize, sensor: TensionSensor) {
        let mode = format!("aux{}.pins.{}.mode", sensor.input.port, sensor.input.pin);
        if let Some(c) = self.controllers.iter_mut().find(|c| c.wire == wire) {
            c.tension_sensor = Some(sensor);
            for table in [&mut c.config, &mut c.stored] {
                for (k, v) in table.iter_mut() {
                    if *k == mode {
                        *v = AUX_PIN_ANALOG_IN;
                    }
                }
            }
        }
    }

    /// Set a configurable value of wire `wire`'s controller in RAM and flash as it is, or
    /// remove it (`None`: a firmware without that item, which answers `conf get` with an
    /// error): a controller configured by other software, or an older firmware.
    pub fn set_config_raw(&mut self, wire: usize, item: &'static str, value: Option<f64>) {
        let Some(c) = self.controllers.iter_mut().find(|c| c.wire == wire) else {
            return;
        };
        for table in [&mut c.config, &mut c.stored] {
            table.retain(|(k, _)| *k != item);
            if let Some(v) = value {
                table.push((item, v));
            }
        }
    }

    /// The output position wire `wire`'s controller reports, rev, without the reading's
    /// noise (truth, for tests).
    pub fn reported_position(&self, wire: usize) -> Option<f64> {
        let c = self.controllers.iter().find(|c| c.wire == wire)?;
        let raw = c
            .mechanics
            .turns_from_length(lock(&self.rig).true_reading(wire));
        Some(c.reported(raw))
    }

    /// Wire `wire`'s cable length reading, m, without the reading's noise (truth, for
    /// tests).
    pub fn true_reading(&self, wire: usize) -> f64 {
        lock(&self.rig).true_reading(wire)
    }

    pub fn rig(&self) -> MutexGuard<'_, SimRig> {
        lock(&self.rig)
    }

    /// The CAN id of wire `wire`'s controller.
    pub fn can_id(wire: usize) -> u32 {
        wire as u32 + 1
    }

    /// The serial number of wire `wire`'s controller, as three 32-bit words.
    pub fn serial(wire: usize) -> [i32; 3] {
        [0x0031_4d42, 0x5030_3251, 0x4000 + wire as i32]
    }

    /// The mode register of wire `wire`'s controller (truth, for tests).
    pub fn mode_of(&self, wire: usize) -> Option<i8> {
        self.controllers.get(wire).map(|c| c.mode)
    }

    /// A configurable value of wire `wire`'s controller, in RAM (`stored`: false) or in flash.
    pub fn config_of(&self, wire: usize, item: &str, stored: bool) -> Option<f64> {
        let c = self.controllers.get(wire)?;
        let table = if stored { &c.stored } else { &c.config };
        table.iter().find(|(k, _)| *k == item).map(|(_, v)| *v)
    }

    /// A fault (e.g. 33, motor driver fault) on wire `wire`'s controller: it enters fault mode.
    pub fn raise_fault(&mut self, wire: usize, code: i8) {
        if let Some(c) = self.controllers.get_mut(wire) {
            c.mode = mode::FAULT;
            c.fault = code;
        }
        self.command_winch(wire, Message::Idle);
    }

    /// The fdcanusb hears nothing and answers nothing for `seconds`.
    pub fn go_silent(&mut self, seconds: f64) {
        self.silent_until = lock(&self.rig).time() + seconds.max(0.0);
    }

    fn command_winch(&mut self, wire: usize, body: Message) {
        self.seq = self.seq.wrapping_add(1);
        let frame = Frame::request(Address(wire as u8 + 1), self.seq, body);
        lock(&self.rig).handle(&frame, None);
    }

    /// Bytes from the host.
    pub fn receive(&mut self, bytes: &[u8]) {
        if lock(&self.rig).time() < self.silent_until {
            return;
        }
        for &b in bytes {
            if b == b'\n' || b == b'\r' {
                let line = std::mem::take(&mut self.line);
                if !line.is_empty() {
                    self.command(&String::from_utf8_lossy(&line));
                }
            } else if self.line.len() < 512 {
                self.line.push(b);
            }
        }
    }

    pub fn take_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.out)
    }

    pub fn step(&mut self, dt: f64) {
        let now = lock(&self.rig).time();
        if now >= self.next_heartbeat {
            self.next_heartbeat = now + 0.05;
            self.seq = self.seq.wrapping_add(1);
            let frame = Frame::request(Address::BROADCAST, self.seq, Message::Heartbeat);
            lock(&self.rig).handle(&frame, None);
        }
        for i in 0..self.controllers.len() {
            let c = &mut self.controllers[i];
            if c.mode == mode::POSITION && now - c.last_command > c.watchdog_timeout {
                c.mode = mode::TIMEOUT;
                let wire = c.wire;
                // Timeout mode holds the motor with damping: the winch holds.
                self.command_winch(wire, Message::Hold);
            }
        }
        let mut rig = lock(&self.rig);
        rig.step(dt);
        // The winches' answers stay on the bus; the pose sensor's go out on its port.
        let bytes = rig.take_sensor_output();
        self.sensor_out.extend_from_slice(&bytes);
    }

    /// The pose sensor's address, if the scenario has one.
    pub fn sensor_address(&self) -> Option<Address> {
        lock(&self.rig).sensor_address()
    }

    /// Bytes from the host on the pose sensor's port (wirecal-protocol).
    pub fn receive_sensor(&mut self, bytes: &[u8]) {
        lock(&self.rig).receive_sensor(bytes);
    }

    /// What the pose sensor sent since the last call.
    pub fn take_sensor_output(&mut self) -> Vec<u8> {
        std::mem::take(&mut self.sensor_out)
    }

    fn command(&mut self, text: &str) {
        let Some(Line::Send { id, data }) = proto::parse_line(text) else {
            self.out.extend_from_slice(b"ERR unknown command\n");
            return;
        };
        self.out.extend_from_slice(b"OK\n");
        let dest = u32::from(id & 0x7f);
        let reply_wanted = id & 0x8000 != 0;
        let Some(i) = self
            .controllers
            .iter()
            .position(|c| Self::can_id(c.wire) == dest)
        else {
            return;
        };
        let Some(subframes) = proto::decode(&data) else {
            return;
        };
        let mut reply = Vec::new();
        let mut wrote_mode = false;
        for sub in subframes {
            match sub {
                Subframe::Write(values) => {
                    for (r, v) in values {
                        wrote_mode |= r == reg::MODE;
                        self.write(i, r, v);
                    }
                }
                Subframe::Read { start, count, kind } => {
                    self.read(i, start, count, kind, &mut reply)
                }
                Subframe::Tunnel {
                    channel: proto::DIAGNOSTIC_CHANNEL,
                    to_controller: true,
                    text,
                } => self.diagnostic_text(i, &text),
                Subframe::TunnelPoll {
                    channel,
                    max_length,
                } => {
                    let out = &mut self.controllers[i].diagnostic_out;
                    let n = out.len().min(usize::from(max_length));
                    let text: Vec<u8> = out.drain(..n).collect();
                    proto::tunnel_reply(&mut reply, channel, &text);
                }
                _ => {}
            }
        }
        if wrote_mode {
            self.apply(i);
        }
        if reply_wanted && !reply.is_empty() {
            let src = (dest as u16) << 8;
            self.out
                .extend_from_slice(proto::rcv_line(src, &reply).as_bytes());
        }
    }

    /// Host text on the diagnostic stream: each whole line is a command, answered on the
    /// stream (reference.md "B.3 conf"; lines end in CR LF).
    fn diagnostic_text(&mut self, i: usize, text: &[u8]) {
        let (wire, m) = (self.controllers[i].wire, self.controllers[i].mechanics);
        // The raw output position now, exactly (a drive's encoder has no reading noise).
        let raw = m.turns_from_length(lock(&self.rig).true_reading(wire));
        let mut moved = false;
        let c = &mut self.controllers[i];
        c.diagnostic_in.extend_from_slice(text);
        while let Some(nl) = c.diagnostic_in.iter().position(|&b| b == b'\n') {
            let line: Vec<u8> = c.diagnostic_in.drain(..=nl).collect();
            let line = String::from_utf8_lossy(&line).trim().to_owned();
            let words: Vec<&str> = line.split_whitespace().collect();
            let item =
                |c: &mut Controller, name: &str| c.config.iter().position(|(k, _)| *k == name);
            let answer = match words.as_slice() {
                ["conf", "get", name] => match item(c, name) {
                    Some(k) => format!("{}", c.config[k].1),
                    None => "ERR unknown item".into(),
                },
                ["conf", "set", name, value] => match (item(c, name), value.parse::<f64>()) {
                    (Some(k), Ok(v)) if v.is_finite() => {
                        // The firmware keeps a sign ≥ 0 as 1, any other as −1
                        // (`HandleConfigUpdate` writes it back).
                        c.config[k].1 = match *name {
                            OUTPUT_SIGN if v >= 0.0 => 1.0,
                            OUTPUT_SIGN => -1.0,
                            _ => v,
                        };
                        if name.starts_with("motor_position.") {
                            c.reset_position(raw);
                            moved = true;
                        }
                        "OK".into()
                    }
                    (None, _) => "ERR unknown item".into(),
                    _ => "ERR bad value".into(),
                },
                ["conf", "write"] => {
                    c.stored = c.config.clone();
                    "OK".into()
                }
                ["conf", "load"] => {
                    c.config = c.stored.clone();
                    c.reset_position(raw);
                    moved = true;
                    "OK".into()
                }
                ["d", "exact", value] => match value.parse::<f64>() {
                    Ok(v) if v.is_finite() => {
                        c.shift = 0.0;
                        c.shift = v - c.reported(raw);
                        moved = true;
                        "OK".into()
                    }
                    _ => "ERR missing index value".into(),
                },
                ["d", "nearest" | "rezero", value] => match value.parse::<f64>() {
                    Ok(v) if v.is_finite() => {
                        c.nearest(raw, v);
                        moved = true;
                        "OK".into()
                    }
                    _ => "ERR bad value".into(),
                },
                ["d", "cfg-set-output", value] => match value.parse::<f64>() {
                    Ok(v) if v.is_finite() => {
                        // As fw/board_debug.cc: the offset written directly (no reset),
                        // within one revolution, then the position set nearest.
                        if let Some(k) = item(c, OUTPUT_OFFSET) {
                            c.config[k].1 = 0.0;
                            c.nearest(raw, v);
                            let error = v - c.reported(raw);
                            c.config[k].1 += error * c.output().0;
                            c.nearest(raw, v);
                            moved = true;
                            "OK".into()
                        } else {
                            "ERR unknown command".into()
                        }
                    }
                    _ => "ERR bad value".into(),
                },
                [] => continue,
                _ => "ERR unknown command".into(),
            };
            c.diagnostic_out.extend_from_slice(answer.as_bytes());
            c.diagnostic_out.extend_from_slice(b"\r\n");
        }
        if c.diagnostic_in.len() > 4096 {
            c.diagnostic_in.clear();
        }
        // A controller in position mode keeps its command in its own frame: when that frame
        // moves under it, the winch goes where the command now points (the jump `export`
        // refuses to cause).
        if moved && self.controllers[i].mode == mode::POSITION {
            self.apply(i);
        }
    }

    fn write(&mut self, i: usize, r: u16, v: f64) {
        let now = lock(&self.rig).time();
        let c = &mut self.controllers[i];
        match r {
            reg::MODE => {
                let m = v as i8;
                // Fault and timeout are left only through stop.
                if (c.mode == mode::FAULT || c.mode == mode::TIMEOUT) && m != mode::STOPPED {
                    return;
                }
                if m == mode::STOPPED {
                    c.fault = 0;
                }
                c.mode = m;
                // A new mode resets the other commands to their defaults.
                c.position = f64::NAN;
                c.velocity = 0.0;
                c.torque = 0.0;
                c.kp_scale = 1.0;
                c.kd_scale = 1.0;
                c.last_command = now;
                // Unless the command gives its own (register 0x027), the configured one.
                c.watchdog_timeout = c
                    .config
                    .iter()
                    .find(|(k, _)| *k == "servo.default_timeout_s")
                    .map_or(SIM_WATCHDOG_TIMEOUT, |(_, v)| *v);
            }
            reg::COMMAND_POSITION => c.position = v,
            reg::COMMAND_VELOCITY => c.velocity = v,
            reg::COMMAND_FEEDFORWARD_TORQUE => c.torque = v,
            reg::COMMAND_KP_SCALE => c.kp_scale = v,
            reg::COMMAND_KD_SCALE => c.kd_scale = v,
            reg::COMMAND_WATCHDOG_TIMEOUT if v.is_finite() && v > 0.0 => c.watchdog_timeout = v,
            _ => {}
        }
    }

    /// Drive the winch as the controller's mode and commands say.
    fn apply(&mut self, i: usize) {
        let c = self.controllers[i].clone();
        let m = c.mechanics;
        // Commands are in the controller's frame: velocity and torque signed by the output
        // sign, the position through sign, offset and the tracking's shift.
        let sign = c.output().0;
        let torque = sign * c.torque;
        let body = match c.mode {
            mode::POSITION if c.kp_scale == 0.0 && c.kd_scale == 0.0 => Message::Tension {
                setpoint: m.tension_from_torque(torque, 0.0).max(0.0),
            },
            mode::POSITION if c.kp_scale == 0.0 => Message::Velocity {
                speed: m.speed_from_turns(sign * c.velocity),
            },
            mode::POSITION if c.kp_scale >= 1.0 && c.position.is_nan() => Message::Hold,
            mode::POSITION if c.kp_scale >= 1.0 => Message::Position {
                length: m.length_from_turns(c.raw_of(c.position)),
            },
            mode::POSITION => {
                // torque = kp·kp_scale·Δrev + kd·kd_scale·Δrev/s + ff, in cable units.
                let per = std::f64::consts::TAU * m.drum_radius.powi(2) / m.gear_ratio.powi(2);
                Message::Impedance {
                    stiffness: SIM_KP * c.kp_scale / per,
                    damping: SIM_KD * c.kd_scale / per,
                    pretension: m.tension_from_torque(torque, 0.0).max(0.0),
                }
            }
            _ => Message::Idle,
        };
        self.command_winch(c.wire, body);
    }

    fn read(&mut self, i: usize, start: u16, count: usize, kind: u8, reply: &mut Vec<u8>) {
        let c = self.controllers[i].clone();
        let m = c.mechanics;
        let (t, true_tension) = {
            let mut rig = lock(&self.rig);
            (rig.telemetry(c.wire), rig.true_tension(c.wire))
        };
        let tension = t.tension.unwrap_or(0.0);
        let load_cell = c.tension_sensor.map(|s| {
            let measured = true_tension + SIM_LOAD_CELL_NOISE * self.load_cell_noise.normal();
            (s.input.register(), s.reading_for(measured).clamp(0.0, 1.0))
        });
        let armed = c.mode == mode::POSITION || c.mode == mode::TIMEOUT;
        let sign = c.output().0;
        let value = |r: u16| -> f64 {
            match r {
                reg::MODE => f64::from(c.mode),
                reg::POSITION => c.reported(m.turns_from_length(t.length)),
                reg::VELOCITY => sign * m.turns_from_speed(t.speed),
                reg::TORQUE if armed => sign * m.torque_for_tension(tension),
                reg::Q_CURRENT if armed => sign * m.current_for_tension(tension),
                reg::FAULT => f64::from(c.fault),
                r if let Some((at, reading)) = load_cell
                    && at == r =>
                {
                    reading
                }
                reg::FIRMWARE_VERSION => f64::from(SIM_FIRMWARE),
                r if (reg::SERIAL_NUMBER..reg::SERIAL_NUMBER + 3).contains(&r) => {
                    f64::from(Self::serial(c.wire)[usize::from(r - reg::SERIAL_NUMBER)])
                }
                _ => 0.0,
            }
        };
        let regs = (0..count as u16).map(|k| value(start + k));
        match kind {
            0 => proto::reply_int8(reply, start, &regs.map(|v| v as i8).collect::<Vec<_>>()),
            2 => proto::reply_int32(reply, start, &regs.map(|v| v as i32).collect::<Vec<_>>()),
            _ => proto::reply_floats(reply, start, &regs.map(|v| v as f32).collect::<Vec<_>>()),
        }
    }
}

/// [`SimMoteus`] served in real time on one transport (the fdcanusb's port).
pub struct MoteusServer {
    moteus: Arc<Mutex<SimMoteus>>,
    _thread: super::server::ServerThread,
}

impl MoteusServer {
    /// Serve the fdcanusb on `transport` and the pose sensor, if any, on `sensor`.
    pub fn spawn(
        moteus: SimMoteus,
        mut transport: Box<dyn crate::link::Transport>,
        mut sensor: Option<Box<dyn crate::link::Transport>>,
    ) -> MoteusServer {
        use std::sync::atomic::Ordering;
        let moteus = Arc::new(Mutex::new(moteus));
        let shared = Arc::clone(&moteus);
        let thread = super::server::ServerThread::spawn(move |stop| {
            let mut buf = [0u8; 4096];
            let mut last = std::time::Instant::now();
            while !stop.load(Ordering::Relaxed) {
                let n = transport
                    .read(&mut buf, super::SERVER_PERIOD)
                    .unwrap_or_else(|_| {
                        std::thread::sleep(super::SERVER_PERIOD);
                        0
                    });
                let heard = match &mut sensor {
                    Some(t) => {
                        let mut b = [0u8; 1024];
                        let k = t.read(&mut b, std::time::Duration::ZERO).unwrap_or(0);
                        b[..k].to_vec()
                    }
                    None => Vec::new(),
                };
                let (out, sensor_out) = {
                    let mut m = lock(&shared);
                    if n > 0 {
                        m.receive(&buf[..n]);
                    }
                    if !heard.is_empty() {
                        m.receive_sensor(&heard);
                    }
                    let now = std::time::Instant::now();
                    m.step(now.duration_since(last).as_secs_f64());
                    last = now;
                    (m.take_output(), m.take_sensor_output())
                };
                if !out.is_empty() {
                    let _ = transport.write_all(&out);
                }
                if let Some(t) = &mut sensor
                    && !sensor_out.is_empty()
                {
                    let _ = t.write_all(&sensor_out);
                }
            }
        });
        MoteusServer {
            moteus,
            _thread: thread,
        }
    }

    pub fn moteus(&self) -> MutexGuard<'_, SimMoteus> {
        lock(&self.moteus)
    }

    /// Stop serving and wait for the thread.
    pub fn stop(self) {}
}

/// The rig's winches behind simulated moteus controllers with the built-in mechanics, the
/// fdcanusb on an in-memory pipe behind the moteus adapter, and the pose sensor, if any, on a
/// pipe of its own: the ports for a host link (`wizard --sim S --as moteus`, scripts).
pub fn in_process_ports(rig: &Arc<Mutex<SimRig>>) -> (Vec<crate::link::PortSpec>, MoteusServer) {
    use crate::link::adapter::moteus::{MoteusAdapter, MoteusAxis};
    use crate::link::{PortSpec, Transport, pipe_pair};
    let moteus = SimMoteus::new_shared(Arc::clone(rig), |_| super::odrive::SIM_MECHANICS);
    let wires = lock(rig).wire_count();
    let axes: Vec<MoteusAxis> = (0..wires)
        .map(|w| MoteusAxis {
            address: Address(u8::try_from(w + 1).unwrap_or(u8::MAX)),
            can_id: u8::try_from(SimMoteus::can_id(w)).unwrap_or(u8::MAX),
            mechanics: super::odrive::SIM_MECHANICS,
            tension_sensor: None,
        })
        .collect();
    let (host_end, bus_end) = pipe_pair();
    let mut ports = vec![PortSpec::Transport(Box::new(MoteusAdapter::new(
        Box::new(host_end),
        &axes,
    )))];
    let sensor = moteus.sensor_address().map(|_| {
        let (host_end, sensor_end) = pipe_pair();
        ports.push(PortSpec::Transport(Box::new(host_end)));
        Box::new(sensor_end) as Box<dyn Transport>
    });
    (
        ports,
        MoteusServer::spawn(moteus, Box::new(bus_end), sensor),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    fn moteus() -> SimMoteus {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/sim/lab-moved.yaml");
        let scenario = super::super::Scenario::load(&path).unwrap();
        let rig = Arc::new(Mutex::new(SimRig::new(&scenario)));
        SimMoteus::new_shared(rig, |_| super::super::odrive::SIM_MECHANICS)
    }

    /// Send controller `i` one diagnostic line and return its answer.
    fn say(m: &mut SimMoteus, i: usize, line: &str) -> String {
        m.diagnostic_text(i, format!("{line}\n").as_bytes());
        let out = std::mem::take(&mut m.controllers[i].diagnostic_out);
        String::from_utf8(out).unwrap().trim().to_owned()
    }

    #[test]
    fn sign_and_offset_apply_as_the_firmware_applies_them() {
        let mut m = moteus();
        let raw = m.reported_position(0).unwrap();
        assert!(
            raw.abs() > 1.0,
            "{raw}: more than a turn out, to see whole turns lost"
        );
        // A write of motor_position restarts the tracking: within half a revolution of
        // sign × (raw + offset), whole turns lost.
        assert_eq!(
            say(&mut m, 0, "conf set motor_position.output.sign -1"),
            "OK"
        );
        assert_eq!(
            say(&mut m, 0, "conf set motor_position.output.offset 2.25"),
            "OK"
        );
        let p = m.reported_position(0).unwrap();
        let unwrapped = -(raw + 2.25);
        assert!(p.abs() <= 0.5, "{p}");
        assert!(
            ((p - unwrapped) - (p - unwrapped).round()).abs() < 1e-9,
            "{p} {unwrapped}"
        );
        // `d nearest` finds the whole turns again; `d exact` sets any value.
        assert_eq!(
            say(&mut m, 0, &format!("d nearest {}", unwrapped + 0.3)),
            "OK"
        );
        assert!((m.reported_position(0).unwrap() - unwrapped).abs() < 1e-9);
        assert_eq!(say(&mut m, 0, "d exact 7.5"), "OK");
        assert!((m.reported_position(0).unwrap() - 7.5).abs() < 1e-12);
        // `d cfg-set-output` changes the offset in RAM, within a revolution, not in flash.
        assert_eq!(say(&mut m, 0, "d cfg-set-output 12.125"), "OK");
        assert!((m.reported_position(0).unwrap() - 12.125).abs() < 1e-9);
        let offset = m.config_of(0, OUTPUT_OFFSET, false).unwrap();
        assert!(offset.abs() <= 0.5 + 1e-9, "{offset}");
        assert_eq!(m.config_of(0, OUTPUT_OFFSET, true), Some(0.0));
        // A sign is kept as ±1, as the firmware keeps it.
        assert_eq!(
            say(&mut m, 1, "conf set motor_position.output.sign 0.5"),
            "OK"
        );
        assert_eq!(say(&mut m, 1, "conf get motor_position.output.sign"), "1");
    }
}
