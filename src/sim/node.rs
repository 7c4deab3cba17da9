//! The nodes' firmware: what a simulated winch controller and the pose-sensor node hold
//! (mode, parameters, telemetry schedule) and how they answer the protocol: the handshake,
//! mode commands, `GET`/`SET`/`SAVE`, polls, streamed telemetry and pose readings. The
//! physics they drive and what their sensors read is [`super::rig`]'s.

use std::collections::BTreeMap;

use super::rig::SimRig;
use super::scenario::PoseSensorSpec;
use crate::link::protocol::{
    self, Address, Decoder, Faults, Frame, FrameError, Malformed, Message, Mode, NakCode,
    PROTOCOL_VERSION, SensorInfo, Token, WinchInfo, keys,
};
use crate::model::Wire;

const DRUM_RADIUS: f64 = 0.0625;

/// The highest telemetry rate a simulated winch streams, Hz (in its `HELLO` answer).
pub const WINCH_RATE_MAX: u16 = 1000;
/// The highest rate the simulated pose sensor streams, Hz.
pub const SENSOR_RATE_MAX: u16 = 500;
/// The longest watchdog timeout a controller takes, s (`watchdog.timeout`).
pub const WATCHDOG_TIMEOUT_MAX: f64 = 10.0;
/// The largest magnitude of a position-like parameter (anchor, attachment, offset), m.
pub const POSITION_MAX: f64 = 1e6;

#[derive(Debug, Clone)]
pub(super) struct Winch {
    pub(super) address: Address,
    pub(super) mode: Mode,
    /// Paid-out cable length, m (the true geometric length while attached).
    pub(super) length: f64,
    pub(super) speed: f64,
    /// The length HOLD keeps, POS goes to, or IMP springs about (l₀).
    pub(super) target: f64,
    pub(super) velocity: f64,
    pub(super) tension_setpoint: f64,
    pub(super) stiffness: f64,
    pub(super) damping: f64,
    pub(super) pretension: f64,
    pub(super) faults: Faults,
    pub(super) attached: bool,
    pub(super) params: BTreeMap<String, f64>,
    pub(super) saved: BTreeMap<String, f64>,
    /// The word-valued parameters ([`keys::WORDS`]), `None` when not set.
    pub(super) words: BTreeMap<&'static str, Option<Token>>,
    pub(super) saved_words: BTreeMap<&'static str, Option<Token>>,
    /// The controller's serial number, as `HELLO` reports it.
    pub(super) serial: String,
    pub(super) rate_hz: u16,
    pub(super) next_tlm: f64,
    pub(super) tlm_seq: u16,
    pub(super) last_host: f64,
    pub(super) tension_range: (f64, f64),
}

impl Winch {
    pub(super) fn param(&self, key: &str) -> f64 {
        self.params.get(key).copied().unwrap_or(0.0)
    }

    /// Whether `value` may be written to `key`, given what the controller holds now: the
    /// checks `wirecal-protocol(7)` lists under PARAMETERS.
    fn accepts(&self, key: &str, value: f64) -> bool {
        let axis = |k: &str| if k == key { value } else { self.param(k) };
        match key {
            keys::WATCHDOG_TIMEOUT => (0.02..=WATCHDOG_TIMEOUT_MAX).contains(&value),
            keys::ADDRESS => (1.0..=254.0).contains(&value) && value.fract() == 0.0,
            keys::SPEED_MAX | keys::DRUM_RADIUS => value > 0.0,
            keys::PULLEY_RADIUS => value >= 0.0,
            keys::TENSION_MIN => value >= 0.0 && value <= self.param(keys::TENSION_MAX),
            keys::TENSION_MAX => value >= self.param(keys::TENSION_MIN),
            keys::AXIS_X | keys::AXIS_Y | keys::AXIS_Z => {
                let norm = [keys::AXIS_X, keys::AXIS_Y, keys::AXIS_Z]
                    .map(axis)
                    .iter()
                    .map(|c| c * c)
                    .sum::<f64>()
                    .sqrt();
                value.abs() <= 1.0 && norm >= 0.5
            }
            _ => value.abs() <= POSITION_MAX,
        }
    }

    /// The pulley axis as held, if it is a unit vector (what `SAVE` requires).
    fn axis_is_unit(&self) -> bool {
        let norm = [keys::AXIS_X, keys::AXIS_Y, keys::AXIS_Z]
            .map(|k| self.param(k))
            .iter()
            .map(|c| c * c)
            .sum::<f64>()
            .sqrt();
        (norm - 1.0).abs() <= 1e-6
    }
}

#[derive(Debug, Clone)]
pub(super) struct Sensor {
    pub(super) spec: PoseSensorSpec,
    pub(super) rate_hz: u16,
    pub(super) next: f64,
    pub(super) seq: u16,
}

impl Winch {
    /// Winch `index` (0-based, address `index + 1`) at power-on: idle, parameters from the
    /// nominal wire `w`, the cable paid out to `length` and attached.
    pub(super) fn power_on(
        index: usize,
        robot: &str,
        w: &Wire,
        speed_max: f64,
        length: f64,
    ) -> Winch {
        let mut params = BTreeMap::new();
        let a = w.anchor;
        let e = w.axis.into_inner();
        let b = w.attachment;
        for (k, v) in [
            (keys::ENCODER_OFFSET, w.offset),
            (keys::DRUM_RADIUS, DRUM_RADIUS),
            (keys::SPEED_MAX, speed_max),
            (keys::TENSION_MIN, w.tension.min),
            (keys::TENSION_MAX, w.tension.max),
            (keys::WATCHDOG_TIMEOUT, protocol::DEFAULT_WATCHDOG_TIMEOUT),
            (keys::ANCHOR_X, a.x),
            (keys::ANCHOR_Y, a.y),
            (keys::ANCHOR_Z, a.z),
            (keys::AXIS_X, e.x),
            (keys::AXIS_Y, e.y),
            (keys::AXIS_Z, e.z),
            (keys::PULLEY_RADIUS, w.radius),
            (keys::ATTACHMENT_X, b.x),
            (keys::ATTACHMENT_Y, b.y),
            (keys::ATTACHMENT_Z, b.z),
            (keys::ADDRESS, (index + 1) as f64),
        ] {
            params.insert(k.to_owned(), v);
        }
        // The rig was commissioned with its nominal profile: each controller knows its robot
        // and its wire.
        let words = BTreeMap::from([
            (keys::ROBOT_NAME, Token::new(robot).ok()),
            (keys::WIRE_NAME, Token::new(&w.name).ok()),
        ]);
        Winch {
            address: Address((index + 1) as u8),
            mode: Mode::Idle,
            length,
            speed: 0.0,
            target: length,
            velocity: 0.0,
            tension_setpoint: 0.0,
            stiffness: 0.0,
            damping: 0.0,
            pretension: 0.0,
            faults: Faults::NONE,
            attached: true,
            saved: params.clone(),
            params,
            saved_words: words.clone(),
            words,
            serial: format!("SIM-{:04}", index + 1),
            rate_hz: 0,
            next_tlm: 0.0,
            tlm_seq: 0,
            last_host: 0.0,
            tension_range: (w.tension.min, w.tension.max),
        }
    }
}

impl Sensor {
    pub(super) fn power_on(spec: PoseSensorSpec) -> Sensor {
        Sensor {
            spec,
            rate_hz: 0,
            next: 0.0,
            seq: 0,
        }
    }
}

impl SimRig {
    /// Bytes from the host, on a rig whose nodes all share one bus.
    pub fn receive(&mut self, bytes: &[u8]) {
        self.receive_on(0, bytes, None);
    }

    /// Bytes from the host on port `port`, which only the nodes in `hears` are wired to
    /// (`None`: all of them).
    pub fn receive_on(&mut self, port: usize, bytes: &[u8], hears: Option<&[Address]>) {
        if self.time < self.injection.silent_until || port > 255 {
            return;
        }
        if self.decoders.len() <= port {
            self.decoders.resize_with(port + 1, Decoder::new);
        }
        self.decoders[port].feed(bytes);
        while let Some(result) = self.decoders[port].next_frame() {
            match result {
                Ok(frame) => self.handle(&frame, hears),
                Err(FrameError::Malformed(why)) => {
                    if let Some(header) = self.decoders[port].rejected_header() {
                        self.refuse_unreadable(header, why, hears);
                    }
                }
                Err(_) => {}
            }
        }
    }

    /// Send what is due at sim time `now`: each winch's streamed telemetry and the pose
    /// sensor's readings, at their rates.
    pub(super) fn stream(&mut self, now: f64) {
        for i in 0..self.winches.len() {
            let w = &self.winches[i];
            if w.rate_hz > 0 && now >= w.next_tlm && now >= self.injection.silent_until {
                let period = 1.0 / f64::from(w.rate_hz);
                let next = (w.next_tlm + period).max(now);
                let seq = w.tlm_seq;
                self.winches[i].next_tlm = next;
                self.winches[i].tlm_seq = seq.wrapping_add(1);
                self.send_telemetry(i, seq);
            }
        }
        if let Some(s) = &self.sensor
            && s.rate_hz > 0
            && now >= s.next
            && now >= self.injection.silent_until
        {
            let period = 1.0 / f64::from(s.rate_hz);
            let seq = s.seq;
            if let Some(s) = &mut self.sensor {
                s.next = (s.next + period).max(now);
                s.seq = seq.wrapping_add(1);
            }
            self.send_pose(seq);
        }
    }

    pub(super) fn send_telemetry(&mut self, i: usize, seq: u16) {
        let body = Message::Telemetry(self.telemetry(i));
        let frame = Frame {
            dst: Address::HOST,
            src: self.winches[i].address,
            seq,
            body,
        };
        self.send(&frame);
    }

    pub(super) fn send_pose(&mut self, seq: u16) {
        let (Some(reading), Some(s)) = (self.pose_reading(), &self.sensor) else {
            return;
        };
        let frame = Frame {
            dst: Address::HOST,
            src: s.spec.address,
            seq,
            body: Message::Pose(reading),
        };
        self.send(&frame);
    }

    fn reply(&mut self, request: &Frame, body: Message) {
        if let Some(frame) = request.reply(body) {
            self.send(&frame);
        }
    }

    // ---- protocol ----

    /// A frame with a good checksum whose message did not parse: the node it was sent to
    /// answers NAK 1 (unknown type), 3 (an integer wider than its field) or 2 (anything
    /// else); a broadcast, or a frame not from the host, is not answered.
    fn refuse_unreadable(
        &mut self,
        (dst, src, seq): (Address, Address, u16),
        why: Malformed,
        hears: Option<&[Address]>,
    ) {
        let wired = hears.is_none_or(|list| list.contains(&dst));
        let known = self.winches.iter().any(|w| w.address == dst)
            || self.sensor.as_ref().is_some_and(|s| s.spec.address == dst);
        if dst.is_broadcast() || src != Address::HOST || !wired || !known {
            return;
        }
        if let Some(i) = self.winches.iter().position(|w| w.address == dst) {
            self.winches[i].last_host = self.time;
        }
        let code = match why {
            Malformed::UnknownMessage => NakCode::UnknownMessage,
            Malformed::OutOfRange => NakCode::OutOfRange,
            _ => NakCode::BadArguments,
        };
        self.send(&Frame {
            dst: src,
            src: dst,
            seq,
            body: Message::Nak { code },
        });
    }

    pub(super) fn handle(&mut self, frame: &Frame, hears: Option<&[Address]>) {
        let wired = |a: Address| hears.is_none_or(|list| list.contains(&a));
        let targets: Vec<usize> = (0..self.winches.len())
            .filter(|&i| {
                let a = self.winches[i].address;
                wired(a) && (frame.dst.is_broadcast() || frame.dst == a)
            })
            .collect();
        let to_sensor = self.sensor.as_ref().is_some_and(|s| {
            wired(s.spec.address) && (frame.dst.is_broadcast() || frame.dst == s.spec.address)
        });
        if frame.body == Message::Estop {
            for &i in &targets {
                let w = &mut self.winches[i];
                w.mode = Mode::Idle;
                w.speed = 0.0;
                w.faults = w.faults | Faults::ESTOP;
            }
            if !targets.is_empty() || to_sensor {
                self.reply(frame, Message::Ack);
            }
            return;
        }
        if frame.src != Address::HOST {
            return;
        }
        for i in targets {
            self.winches[i].last_host = self.time;
            let answer = self.winch_command(i, frame);
            if let Some(body) = answer {
                self.reply(frame, body);
            }
        }
        if to_sensor {
            let answer = self.sensor_command(frame);
            if let Some(body) = answer {
                self.reply(frame, body);
            }
        }
    }

    fn nak(code: NakCode) -> Option<Message> {
        Some(Message::Nak { code })
    }

    fn winch_command(&mut self, i: usize, frame: &Frame) -> Option<Message> {
        let time = self.time;
        match frame.body {
            Message::Hello { protocol } => {
                if protocol != PROTOCOL_VERSION {
                    return Self::nak(NakCode::UnsupportedVersion);
                }
                let w = &self.winches[i];
                let serial = Token::new(&w.serial).ok()?;
                Some(Message::WinchInfo(WinchInfo {
                    protocol: PROTOCOL_VERSION,
                    firmware: Token::new(concat!("wirecal-sim-", env!("CARGO_PKG_VERSION")))
                        .ok()?,
                    serial,
                    drum_radius: w.param(keys::DRUM_RADIUS),
                    speed_max: w.param(keys::SPEED_MAX),
                    tension_min: w.param(keys::TENSION_MIN),
                    tension_max: w.param(keys::TENSION_MAX),
                    tension_sensor: true,
                    rate_max: Some(WINCH_RATE_MAX),
                }))
            }
            Message::Idle
            | Message::Hold
            | Message::Impedance { .. }
            | Message::Tension { .. }
            | Message::Velocity { .. }
            | Message::Position { .. } => self.mode_command(i, &frame.body),
            Message::Rate { hz } => {
                if hz > WINCH_RATE_MAX {
                    return Self::nak(NakCode::OutOfRange);
                }
                let w = &mut self.winches[i];
                w.rate_hz = hz;
                w.next_tlm = time;
                Some(Message::Ack)
            }
            Message::Poll => {
                let body = Message::Telemetry(self.telemetry(i));
                if let Some(reply) = frame.reply(body) {
                    self.send(&reply);
                }
                None
            }
            Message::Heartbeat => None,
            Message::ClearFaults { mask } => {
                let w = &mut self.winches[i];
                w.faults = Faults(w.faults.0 & !mask.0);
                Some(Message::Ack)
            }
            Message::Get { key } => {
                let w = &self.winches[i];
                if let Some(&word) = w.words.get(key.as_str()) {
                    return Some(Message::Word { key, word });
                }
                match w.params.get(key.as_str()) {
                    Some(&value) => Some(Message::Value { key, value }),
                    None => Self::nak(NakCode::UnknownKey),
                }
            }
            Message::Set { key, value } => {
                let w = &mut self.winches[i];
                if !w.params.contains_key(key.as_str()) {
                    return Self::nak(NakCode::UnknownKey);
                }
                if !w.accepts(key.as_str(), value) {
                    return Self::nak(NakCode::OutOfRange);
                }
                w.params.insert(key.as_str().to_owned(), value);
                Some(Message::Ack)
            }
            Message::SetWord { key, word } => {
                let w = &mut self.winches[i];
                match w.words.get_mut(key.as_str()) {
                    Some(slot) => {
                        *slot = word;
                        Some(Message::Ack)
                    }
                    None => Self::nak(NakCode::UnknownKey),
                }
            }
            Message::Save => {
                let w = &mut self.winches[i];
                if !w.axis_is_unit() {
                    return Self::nak(NakCode::OutOfRange);
                }
                w.saved = w.params.clone();
                w.saved_words = w.words.clone();
                Some(Message::Ack)
            }
            _ => Self::nak(NakCode::UnknownMessage),
        }
    }

    fn mode_command(&mut self, i: usize, body: &Message) -> Option<Message> {
        let w = &mut self.winches[i];
        let speed_max = w.param(keys::SPEED_MAX);
        let (tmin, tmax) = (w.param(keys::TENSION_MIN), w.param(keys::TENSION_MAX));
        if w.faults.contains(Faults::ESTOP) && *body != Message::Idle {
            return Self::nak(NakCode::Faulted);
        }
        let same = w.mode.mnemonic() == body.mnemonic();
        match *body {
            Message::Idle => {
                w.mode = Mode::Idle;
                w.speed = 0.0;
            }
            Message::Hold => {
                if !same {
                    w.target = w.length;
                }
                w.mode = Mode::Hold;
            }
            Message::Impedance {
                stiffness,
                damping,
                pretension,
            } => {
                if stiffness < 0.0 || damping < 0.0 || !(0.0..=tmax).contains(&pretension) {
                    return Self::nak(NakCode::OutOfRange);
                }
                if !same {
                    w.target = w.length;
                }
                w.mode = Mode::Impedance;
                (w.stiffness, w.damping, w.pretension) = (stiffness, damping, pretension);
            }
            Message::Tension { setpoint } => {
                if !(tmin..=tmax).contains(&setpoint) {
                    return Self::nak(NakCode::OutOfRange);
                }
                w.mode = Mode::Tension;
                w.tension_setpoint = setpoint;
            }
            Message::Velocity { speed } => {
                if speed.abs() > speed_max {
                    return Self::nak(NakCode::OutOfRange);
                }
                w.mode = Mode::Velocity;
                w.velocity = speed;
            }
            Message::Position { length } => {
                // The setpoint is a reading; the drive moves the cable to the matching length.
                let cable = length - self.true_offset[i];
                if cable < 0.0 {
                    return Self::nak(NakCode::OutOfRange);
                }
                w.mode = Mode::Position;
                w.target = cable;
            }
            _ => return Self::nak(NakCode::UnknownMessage),
        }
        let w = &mut self.winches[i];
        w.faults = Faults(w.faults.0 & !Faults::WATCHDOG.0);
        Some(Message::Ack)
    }

    fn sensor_command(&mut self, frame: &Frame) -> Option<Message> {
        let time = self.time;
        let s = self.sensor.as_mut()?;
        match frame.body {
            Message::Hello { protocol } => {
                if protocol != PROTOCOL_VERSION {
                    return Self::nak(NakCode::UnsupportedVersion);
                }
                Some(Message::SensorInfo(SensorInfo {
                    protocol: PROTOCOL_VERSION,
                    firmware: Token::new("wirecal-sim-pose").ok()?,
                    serial: Token::new("SIM-POSE").ok()?,
                    rate_max: SENSOR_RATE_MAX,
                }))
            }
            Message::Rate { hz } => {
                if hz > SENSOR_RATE_MAX {
                    return Self::nak(NakCode::OutOfRange);
                }
                s.rate_hz = hz;
                s.next = time;
                Some(Message::Ack)
            }
            Message::Poll => {
                if let Some(reading) = self.pose_reading()
                    && let Some(reply) = frame.reply(Message::Pose(reading))
                {
                    self.send(&reply);
                }
                None
            }
            Message::Heartbeat => None,
            Message::ClearFaults { .. } => Some(Message::Ack),
            Message::Idle
            | Message::Hold
            | Message::Impedance { .. }
            | Message::Tension { .. }
            | Message::Velocity { .. }
            | Message::Position { .. }
            | Message::Get { .. }
            | Message::Set { .. }
            | Message::SetWord { .. }
            | Message::Save => Self::nak(NakCode::Unsupported),
            _ => Self::nak(NakCode::UnknownMessage),
        }
    }
}
