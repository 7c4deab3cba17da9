//! The moteus adapter: moteus controllers on a CAN-FD bus behind one fdcanusb (see
//! [`super::moteus_protocol`] for the protocols and their documentation), each seen by the
//! host as a wirecal winch node at the address the rig gives it.
//!
//! One file of about 1100 lines because it is one translation: the modes, the telemetry
//! poll, the watchdog heartbeat, the configuration through the diagnostic stream, the
//! output frame (sign and offset) and the load cell all read and write the same per-axis
//! state; the bytes on the wire (register
//! and tunnel encodings) are apart, in [`super::moteus_protocol`].
//!
//! Every mode is position mode with the gains scaled, as moteus intends:
//!
//! | wirecal | moteus |
//! |---|---|
//! | IDLE, ESTOP | mode stopped (no torque) |
//! | HOLD, POS | position mode, full gains, at the position held or asked |
//! | VEL | position mode with `kp_scale` 0, the velocity command |
//! | TEN | position mode with both scales 0 and the feed-forward torque |
//! | IMP | position mode with the scales that make the stiffness and damping asked |
//!
//! Impedance is native here: `kp_scale`/`kd_scale` scale the controller's own gains
//! ([`DRIVE_KP`], [`DRIVE_KD`]: moteus' defaults; a controller tuned otherwise gives a
//! proportionally different spring). A position-mode command must be repeated within the
//! controller's watchdog timeout or it enters timeout mode by itself: the host's heartbeat
//! repeats each axis' last command, so a host that goes silent leaves the controller to
//! stop.
//!
//! What a moteus keeps is its configuration, reached through the diagnostic stream tunnelled
//! in the same CAN frames (`conf get`/`conf set`, `conf write` to flash): the tension limit
//! as its phase current limit `servo.max_current_A`, the speed limit as
//! `servo.max_velocity`, the watchdog timeout as `servo.default_timeout_s`, in cable units
//! through the winch mechanics; and the direction and position reference as
//! `motor_position.output.sign` and `.offset` ([`OutputFrame`]). Every write is read back.
//! The geometry and names stay in the profile (`NAK 6`).
//!
//! The rig file's `direction`, `gear_ratio` and `drum_radius` describe the winch against
//! the controller's raw output position: the one it would report with sign 1 and offset 0.
//! The adapter reads each controller's sign and offset when it connects (`HELLO`) and maps
//! every position, velocity and torque it reads back into that raw frame, and every one it
//! commands out of it, so that what wirecal reads and commands, and the profile's encoder
//! offset, do not depend on how the controller is configured. `export` writes
//! `drive.direction` (sign = direction × it) and `encoder.offset` (offset = −offset /
//! metres per raw revolution, so that the controller reports the calibrated cable length in
//! output revolutions); writing either makes moteus restart its position tracking, which
//! the adapter puts back where it was with `d nearest`, and it is refused while the
//! controller is armed (`wirecal-rig(5)`).
//!
//! A winch with a load cell on an aux port analog input ([`TensionSensor`]) reports the
//! load cell's tension instead of the one from the motor torque: the input's register is
//! read in the same query as position and torque, so it costs no extra round trip.

use std::time::{Duration, Instant};

use super::WinchMechanics;
use super::moteus_protocol::{self as proto, Line, Subframe, mode, reg};
use crate::link::protocol::{
    Address, Faults, Frame, Message, Mode, NakCode, PROTOCOL_VERSION, Telemetry, Token, WinchInfo,
    keys,
};
use crate::link::transport::{SerialConfig, SerialTransport, Transport, TransportError};

/// The position gains `kp_scale`/`kd_scale` scale: moteus' defaults, N·m/rev and N·m·s/rev.
pub const DRIVE_KP: f64 = 4.0;
pub const DRIVE_KD: f64 = 0.05;
/// The watchdog timeout the adapter asks for, s: twice the host's heartbeat period and more.
pub const WATCHDOG_TIMEOUT: f64 = 0.25;
/// How long an answer is waited for by default: an fdcanusb answers within a millisecond,
/// so this only bounds the wait for a controller that is not there.
pub const ANSWER_TIMEOUT: Duration = Duration::from_millis(60);
/// The highest telemetry rate the adapter polls a controller at, Hz.
pub const RATE_MAX: u16 = 200;
/// How far, in output revolutions, the position put back after a write of the output frame
/// may be from where it was: more, and the controller could not find it again (an output
/// source that is not absolute over a revolution; `d nearest` then does nothing).
const RESTORE_TOLERANCE: f64 = 0.1;
/// How many polls of a diagnostic stream may bring a stale answer before a command is sent.
const STALE_POLLS: usize = 8;

/// How a controller's output position relates to the raw one (sign 1, offset 0), from its
/// `motor_position.output.sign` and `.offset` (reference.md "motor_position.output.offset/
/// sign"; the firmware applies them as position = sign × (raw + offset), `fw/motor_position.h`
/// `ISR_UpdateOutput`). Velocity and torque, reported and commanded, carry the sign alone
/// (`fw/bldc_servo.h`: the PID's torque and the measured q current are multiplied by it).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OutputFrame {
    /// ±1.
    pub sign: f64,
    /// Output revolutions.
    pub offset: f64,
}

impl OutputFrame {
    /// The raw frame: what the rig file's mechanics describe.
    pub const RAW: OutputFrame = OutputFrame {
        sign: 1.0,
        offset: 0.0,
    };

    /// The controller's position, rev, for a raw one.
    pub fn position(&self, raw: f64) -> f64 {
        self.sign * (raw + self.offset)
    }

    /// The raw position, rev, for one the controller reports.
    pub fn raw_position(&self, position: f64) -> f64 {
        self.sign * position - self.offset
    }

    /// A velocity or torque (either way between the frames).
    pub fn signed(&self, value: f64) -> f64 {
        self.sign * value
    }
}

/// The configuration items behind [`OutputFrame`].
pub const OUTPUT_SIGN: &str = "motor_position.output.sign";
pub const OUTPUT_OFFSET: &str = "motor_position.output.offset";

/// Why a controller's output frame could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum OutputFrameError {
    #[error("{key}: no answer to conf get")]
    NoAnswer { key: &'static str },
    #[error("{key}: conf get answers `{answer}`, not a number (a firmware without it?)")]
    NotANumber { key: &'static str, answer: String },
    #[error("{key} is {value}, not 1 or -1")]
    BadSign { key: &'static str, value: f64 },
    #[error("the port failed: {0}")]
    Port(String),
}

/// One moteus controller as a wirecal node.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MoteusAxis {
    pub address: Address,
    /// The controller's CAN id, 1–127.
    pub can_id: u8,
    pub mechanics: WinchMechanics,
    /// A load cell on one of the controller's aux analog inputs, if the winch has one.
    pub tension_sensor: Option<TensionSensor>,
}

/// An analog input pin on a moteus aux port: `aux2.0` is pin 0 of aux2, numbered as the
/// configuration numbers it (`aux2.pins.0.mode`; the connector's pin A). moteus reads all
/// five pins of both ports as a fraction 0–1 of its ADC range in registers 0x060–0x064 (aux1)
/// and 0x068–0x06c (aux2), once the pin is configured as an analog input
/// (`aux[12].pins.X.mode` 16; mjbots' moteus reference.md, "0x060/0x064 - Aux1 Analog
/// Inputs" and "aux[12].pins.X.mode").
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct AuxAnalogInput {
    /// 1 or 2.
    pub port: u8,
    /// 0–4.
    pub pin: u8,
}

impl AuxAnalogInput {
    /// Parse `auxP.N` (P 1 or 2, N 0–4); `None` otherwise.
    pub fn parse(text: &str) -> Option<AuxAnalogInput> {
        let (port, pin) = text.trim().strip_prefix("aux")?.split_once('.')?;
        let (port, pin) = (port.parse::<u8>().ok()?, pin.parse::<u8>().ok()?);
        ((1..=2).contains(&port) && pin <= 4).then_some(AuxAnalogInput { port, pin })
    }

    /// The query register of this pin's reading.
    pub fn register(self) -> u16 {
        let first = if self.port == 1 {
            reg::AUX1_ANALOG_IN
        } else {
            reg::AUX2_ANALOG_IN
        };
        first + u16::from(self.pin)
    }
}

impl std::fmt::Display for AuxAnalogInput {
    fn fmt(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
        write!(f, "aux{}.{}", self.port, self.pin)
    }
}

/// A load cell whose amplifier drives an aux analog input: tension = `offset` + `scale` ×
/// reading, the reading being the register's fraction 0–1 of the ADC range. Built from a
/// validated rig file: `scale` finite and non-zero, `offset` finite.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TensionSensor {
    pub input: AuxAnalogInput,
    /// N per unit of reading (the whole ADC range).
    pub scale: f64,
    /// N at a reading of zero.
    pub offset: f64,
}

impl TensionSensor {
    /// Cable tension, N, for a reading of the input (0–1).
    pub fn tension(&self, reading: f64) -> f64 {
        self.offset + self.scale * reading
    }

    /// The reading (0–1 when in range) of a cable tension `tension` N.
    pub fn reading_for(&self, tension: f64) -> f64 {
        (tension - self.offset) / self.scale
    }
}

struct AxisState {
    spec: MoteusAxis,
    mode: Mode,
    latched: Faults,
    /// The last command frame (without the query), repeated on each heartbeat.
    command: Option<Vec<u8>>,
    rate_hz: u16,
    next_tlm: Instant,
    tlm_seq: u16,
    last_position: f64,
    /// The watchdog timeout each position-mode command asks for, s.
    watchdog_timeout: f64,
    /// The controller's output frame as last read (at `HELLO`); `None`: not read yet.
    output: Option<Result<OutputFrame, OutputFrameError>>,
}

/// What a query of one controller read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Reading {
    pub mode: i8,
    /// rev, rev/s, N·m, A.
    pub position: f64,
    pub velocity: f64,
    pub torque: f64,
    pub q_current: f64,
    pub fault: i8,
    /// The tension sensor's input (0–1), when the axis has one and it answered.
    pub sensor: Option<f64>,
}

/// An fdcanusb with moteus controllers behind it, as a [`Transport`] that speaks wirecal
/// frames.
pub struct MoteusAdapter {
    port: Box<dyn Transport>,
    name: String,
    axes: Vec<AxisState>,
    host: super::HostSide,
    pending: Vec<u8>,
    start: Instant,
    /// How long an answer is waited for.
    pub timeout: Duration,
}

impl MoteusAdapter {
    pub fn new(port: Box<dyn Transport>, axes: &[MoteusAxis]) -> MoteusAdapter {
        let name = port.name();
        MoteusAdapter {
            port,
            name,
            axes: axes
                .iter()
                .map(|&spec| AxisState {
                    spec,
                    mode: Mode::Idle,
                    latched: Faults::NONE,
                    command: None,
                    rate_hz: 0,
                    next_tlm: Instant::now(),
                    tlm_seq: 0,
                    last_position: 0.0,
                    watchdog_timeout: WATCHDOG_TIMEOUT,
                    output: None,
                })
                .collect(),
            host: super::HostSide::new(),
            pending: Vec::new(),
            start: Instant::now(),
            timeout: ANSWER_TIMEOUT,
        }
    }

    pub fn open(
        config: &SerialConfig,
        axes: &[MoteusAxis],
    ) -> Result<MoteusAdapter, TransportError> {
        Ok(MoteusAdapter::new(
            Box::new(SerialTransport::open(config)?),
            axes,
        ))
    }

    fn lines(
        &mut self,
        deadline: Instant,
        mut want: impl FnMut(&Line) -> bool,
    ) -> Result<Option<Line>, TransportError> {
        loop {
            if let Some(nl) = self.pending.iter().position(|&b| b == b'\n' || b == b'\r') {
                let raw: Vec<u8> = self.pending.drain(..=nl).collect();
                let text = String::from_utf8_lossy(&raw);
                if let Some(line) = proto::parse_line(text.trim())
                    && want(&line)
                {
                    return Ok(Some(line));
                }
                continue;
            }
            let now = Instant::now();
            if now >= deadline {
                return Ok(None);
            }
            let mut buf = [0u8; 1024];
            let n = self.port.read(&mut buf, deadline - now)?;
            self.pending.extend_from_slice(&buf[..n]);
            if self.pending.len() > 1 << 16 {
                self.pending.clear();
            }
        }
    }

    /// Send a frame to controller `i`; with `query`, wait for its answer and return it.
    fn exchange(
        &mut self,
        i: usize,
        data: &[u8],
        query: bool,
    ) -> Result<Option<Vec<Subframe>>, TransportError> {
        let id = u16::from(self.axes[i].spec.can_id);
        let can = if query { 0x8000 | id } else { id };
        self.pending.clear();
        self.port
            .write_all(proto::send_line(can, data).as_bytes())?;
        let deadline = Instant::now() + self.timeout;
        let ok = self.lines(deadline, |l| matches!(l, Line::Ok | Line::Err(_)))?;
        if !matches!(ok, Some(Line::Ok)) || !query {
            return Ok(None);
        }
        let from = id << 8;
        let reply = self.lines(
            deadline,
            |l| matches!(l, Line::Rcv { id, .. } if *id == from),
        )?;
        Ok(match reply {
            Some(Line::Rcv { data, .. }) => proto::decode(&data),
            _ => None,
        })
    }

    /// The query of mode, position, velocity, torque, q current and fault, and of the
    /// tension sensor's input if there is one.
    fn query_data(sensor: Option<TensionSensor>) -> Vec<u8> {
        let mut data = Vec::new();
        proto::read_int8(&mut data, reg::MODE, 1);
        proto::read_floats(&mut data, reg::POSITION, 4);
        proto::read_int8(&mut data, reg::FAULT, 1);
        if let Some(s) = sensor {
            proto::read_floats(&mut data, s.input.register(), 1);
        }
        data
    }

    fn reading_from(subs: Vec<Subframe>, sensor: Option<TensionSensor>) -> Option<Reading> {
        let sensor_reg = sensor.map(|s| s.input.register());
        let mut r = Reading {
            mode: 0,
            position: f64::NAN,
            velocity: 0.0,
            torque: 0.0,
            q_current: 0.0,
            fault: 0,
            sensor: None,
        };
        for sub in subs {
            if let Subframe::Reply(values) = sub {
                for (k, v) in values {
                    match k {
                        reg::MODE => r.mode = v as i8,
                        reg::POSITION => r.position = v,
                        reg::VELOCITY => r.velocity = v,
                        reg::TORQUE => r.torque = v,
                        reg::Q_CURRENT => r.q_current = v,
                        reg::FAULT => r.fault = v as i8,
                        k if Some(k) == sensor_reg => r.sensor = Some(v),
                        _ => {}
                    }
                }
            }
        }
        r.position.is_finite().then_some(r)
    }

    /// Query mode, position, velocity, torque, q current and fault of controller `i`, as
    /// it reports them (its own output frame).
    pub fn query_controller(&mut self, i: usize) -> Result<Option<Reading>, TransportError> {
        let sensor = self.axes[i].spec.tension_sensor;
        let data = Self::query_data(sensor);
        Ok(self
            .exchange(i, &data, true)?
            .and_then(|subs| Self::reading_from(subs, sensor)))
    }

    /// [`MoteusAdapter::query_controller`] in the raw frame the rig file describes; `None`
    /// also when the controller's output frame cannot be read.
    pub fn query(&mut self, i: usize) -> Result<Option<Reading>, TransportError> {
        let Some(frame) = self.frame(i)? else {
            return Ok(None);
        };
        Ok(self.query_controller(i)?.map(|r| Self::to_raw(frame, r)))
    }

    fn to_raw(frame: OutputFrame, r: Reading) -> Reading {
        Reading {
            position: frame.raw_position(r.position),
            velocity: frame.signed(r.velocity),
            torque: frame.signed(r.torque),
            q_current: frame.signed(r.q_current),
            ..r
        }
    }

    /// `conf get` of a number, for the output frame.
    fn conf_number(&mut self, i: usize, key: &'static str) -> Result<f64, OutputFrameError> {
        let answer = self
            .diagnostic(i, &format!("conf get {key}"))
            .map_err(|e| OutputFrameError::Port(e.0))?
            .ok_or(OutputFrameError::NoAnswer { key })?;
        answer
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or(OutputFrameError::NotANumber { key, answer })
    }

    /// Read controller `i`'s output sign and offset (and keep them for the mapping).
    pub fn read_output_frame(&mut self, i: usize) -> Result<OutputFrame, OutputFrameError> {
        let read = (|| {
            let sign = self.conf_number(i, OUTPUT_SIGN)?;
            if sign != 1.0 && sign != -1.0 {
                return Err(OutputFrameError::BadSign {
                    key: OUTPUT_SIGN,
                    value: sign,
                });
            }
            let offset = self.conf_number(i, OUTPUT_OFFSET)?;
            Ok(OutputFrame { sign, offset })
        })();
        self.axes[i].output = Some(read.clone());
        read
    }

    /// Controller `i`'s output frame, read once; `None`: it cannot be read.
    fn frame(&mut self, i: usize) -> Result<Option<OutputFrame>, TransportError> {
        if self.axes[i].output.is_none()
            && let Err(OutputFrameError::Port(e)) = self.read_output_frame(i)
        {
            return Err(TransportError(e));
        }
        Ok(self.axes[i].output.clone().and_then(Result::ok))
    }

    /// Cable tension, N, of controller `i` from a reading: from its tension sensor when it
    /// has one, from the motor torque through the winch mechanics otherwise; `None`: the
    /// sensor's register was not in the answer.
    pub fn tension(&self, i: usize, r: &Reading) -> Option<f64> {
        let spec = &self.axes[i].spec;
        match spec.tension_sensor {
            Some(s) => r.sensor.map(|v| s.tension(v)),
            None => {
                let m = spec.mechanics;
                Some(m.tension_from_torque(r.torque, m.speed_from_turns(r.velocity)))
            }
        }
    }

    /// Query the controllers `due` at once: every query goes out before the first answer is
    /// waited for, so that a poll of the whole bus costs one round trip, not one per
    /// controller.
    fn query_many(&mut self, due: &[usize]) -> Result<Vec<Option<Reading>>, TransportError> {
        self.pending.clear();
        for &i in due {
            let id = 0x8000 | u16::from(self.axes[i].spec.can_id);
            let data = Self::query_data(self.axes[i].spec.tension_sensor);
            self.port
                .write_all(proto::send_line(id, &data).as_bytes())?;
        }
        let deadline = Instant::now() + self.timeout;
        let mut got: Vec<Option<Reading>> = vec![None; due.len()];
        let mut left = due.len();
        while left > 0 {
            let Some(Line::Rcv { id, data }) =
                self.lines(deadline, |l| matches!(l, Line::Rcv { .. }))?
            else {
                break;
            };
            if let Some(k) = due
                .iter()
                .position(|&i| u16::from(self.axes[i].spec.can_id) << 8 == id)
                && got[k].is_none()
            {
                let sensor = self.axes[due[k]].spec.tension_sensor;
                // An axis whose output frame is not known gives no reading (its HELLO failed).
                let frame = self.axes[due[k]].output.clone().and_then(Result::ok);
                got[k] = proto::decode(&data)
                    .and_then(|subs| Self::reading_from(subs, sensor))
                    .zip(frame)
                    .map(|(r, f)| Self::to_raw(f, r));
                left -= 1;
            }
        }
        Ok(got)
    }

    /// Controller `i`'s serial number (hex, as three 32-bit words) and firmware version, read
    /// from its registers; `None`: no answer.
    pub fn identity(&mut self, i: usize) -> Result<Option<(String, String)>, TransportError> {
        let mut data = Vec::new();
        proto::read_int32(&mut data, reg::FIRMWARE_VERSION, 1);
        proto::read_int32(&mut data, reg::SERIAL_NUMBER, 3);
        let Some(subs) = self.exchange(i, &data, true)? else {
            return Ok(None);
        };
        let mut firmware = 0i64;
        let mut serial = [0u32; 3];
        for sub in subs {
            if let Subframe::Reply(values) = sub {
                for (k, v) in values {
                    if k == reg::FIRMWARE_VERSION {
                        firmware = v as i64;
                    } else if (reg::SERIAL_NUMBER..reg::SERIAL_NUMBER + 3).contains(&k) {
                        serial[usize::from(k - reg::SERIAL_NUMBER)] = v as i64 as u32;
                    }
                }
            }
        }
        Ok(Some((
            format!("{:08X}{:08X}{:08X}", serial[0], serial[1], serial[2]),
            format!("{firmware:#06x}"),
        )))
    }

    fn hello(&mut self, i: usize) -> Result<Option<Message>, TransportError> {
        let Some((serial, firmware)) = self.identity(i)? else {
            return Ok(None);
        };
        // Connecting reads the output frame afresh: the controller may have been configured
        // since. Without it nothing read or commanded could be mapped.
        match self.read_output_frame(i) {
            Ok(_) => {}
            Err(OutputFrameError::Port(e)) => return Err(TransportError(e)),
            Err(_) => {
                return Ok(Some(Message::Nak {
                    code: NakCode::Unsupported,
                }));
            }
        }
        let (Ok(firmware), Ok(serial)) = (
            Token::new(&format!("moteus-{firmware}")),
            Token::new(&serial),
        ) else {
            return Ok(Some(Message::Nak {
                code: NakCode::Unsupported,
            }));
        };
        let m = self.axes[i].spec.mechanics;
        Ok(Some(Message::WinchInfo(WinchInfo {
            protocol: PROTOCOL_VERSION,
            firmware,
            serial,
            drum_radius: m.drum_radius,
            // Not readable through the register protocol: the winch's limit stays in the
            // profile; this says only what the drum can do at a sane motor speed.
            speed_max: m.speed_from_turns(20.0).abs(),
            tension_min: 0.0,
            tension_max: m
                .tension_from_torque(m.torque_for_tension(1.0) * 1e3, 0.0)
                .abs(),
            tension_sensor: true,
            rate_max: Some(RATE_MAX),
        })))
    }

    fn mode_command(
        &mut self,
        i: usize,
        body: &Message,
    ) -> Result<Option<Message>, TransportError> {
        let nak = |code| Ok(Some(Message::Nak { code }));
        if *body != Message::Idle && self.axes[i].latched.contains(Faults::ESTOP) {
            return nak(NakCode::Faulted);
        }
        let m = self.axes[i].spec.mechanics;
        // Stopping needs no output frame: it must work however the controller is configured.
        let frame = match self.frame(i)? {
            Some(f) => f,
            None if *body == Message::Idle => OutputFrame::RAW,
            None => return nak(NakCode::Unsupported),
        };
        let Some(now) = self.query_controller(i)?.map(|r| Self::to_raw(frame, r)) else {
            return Ok(None);
        };
        if now.mode == mode::FAULT && *body != Message::Idle {
            return nak(NakCode::Faulted);
        }
        if now.mode == mode::TIMEOUT {
            // Timeout mode is left through stop.
            let mut stop = Vec::new();
            proto::write_int8(&mut stop, reg::MODE, &[mode::STOPPED]);
            self.exchange(i, &stop, false)?;
        }
        let per = std::f64::consts::TAU * m.drum_radius.powi(2) / m.gear_ratio.powi(2);
        let mut data = Vec::new();
        let new_mode = match *body {
            Message::Idle => {
                proto::write_int8(&mut data, reg::MODE, &[mode::STOPPED]);
                Mode::Idle
            }
            Message::Hold | Message::Position { .. } => {
                let turns = match *body {
                    Message::Position { length } => m.turns_from_length(length),
                    _ => now.position,
                };
                proto::write_int8(&mut data, reg::MODE, &[mode::POSITION]);
                proto::write_floats(
                    &mut data,
                    reg::COMMAND_POSITION,
                    &[frame.position(turns) as f32, 0.0],
                );
                if *body == Message::Hold {
                    Mode::Hold
                } else {
                    Mode::Position
                }
            }
            Message::Velocity { speed } => {
                proto::write_int8(&mut data, reg::MODE, &[mode::POSITION]);
                let v = frame.signed(m.turns_from_speed(speed)) as f32;
                proto::write_floats(
                    &mut data,
                    reg::COMMAND_POSITION,
                    &[f32::NAN, v, 0.0, 0.0, 1.0],
                );
                Mode::Velocity
            }
            Message::Tension { setpoint } => {
                if !(setpoint.is_finite() && setpoint >= 0.0) {
                    return nak(NakCode::OutOfRange);
                }
                proto::write_int8(&mut data, reg::MODE, &[mode::POSITION]);
                let torque = frame.signed(m.torque_for_tension(setpoint)) as f32;
                proto::write_floats(
                    &mut data,
                    reg::COMMAND_POSITION,
                    &[f32::NAN, 0.0, torque, 0.0, 0.0],
                );
                Mode::Tension
            }
            Message::Impedance {
                stiffness,
                damping,
                pretension,
            } => {
                if !(stiffness > 0.0 && damping >= 0.0 && pretension >= 0.0) {
                    return nak(NakCode::OutOfRange);
                }
                let kp_scale = (stiffness * per / DRIVE_KP) as f32;
                let kd_scale = (damping * per / DRIVE_KD) as f32;
                let torque = frame.signed(m.torque_for_tension(pretension)) as f32;
                proto::write_int8(&mut data, reg::MODE, &[mode::POSITION]);
                proto::write_floats(
                    &mut data,
                    reg::COMMAND_POSITION,
                    &[
                        frame.position(now.position) as f32,
                        0.0,
                        torque,
                        kp_scale,
                        kd_scale,
                    ],
                );
                Mode::Impedance
            }
            _ => return nak(NakCode::UnknownMessage),
        };
        if new_mode != Mode::Idle {
            proto::write_floats(
                &mut data,
                reg::COMMAND_WATCHDOG_TIMEOUT,
                &[self.axes[i].watchdog_timeout as f32],
            );
        }
        self.exchange(i, &data, false)?;
        let a = &mut self.axes[i];
        a.mode = new_mode;
        a.command = (new_mode != Mode::Idle).then_some(data);
        Ok(Some(Message::Ack))
    }

    /// Send controller `i` a command of its diagnostic stream and return the line it
    /// answers (`None`: no whole line within the answer timeout's few polls).
    pub fn diagnostic(
        &mut self,
        i: usize,
        command: &str,
    ) -> Result<Option<String>, TransportError> {
        // A late answer to an earlier command (one whose wait ran out) must not be taken
        // for this one's: empty the stream first. Bounded, so a chattering controller
        // cannot keep us here.
        for _ in 0..STALE_POLLS {
            if self.poll_stream(i)?.is_empty() {
                break;
            }
        }
        let text = format!("{command}\n");
        for chunk in text.as_bytes().chunks(proto::TUNNEL_MAX) {
            let mut data = Vec::new();
            proto::tunnel_write(&mut data, proto::DIAGNOSTIC_CHANNEL, chunk);
            self.exchange(i, &data, false)?;
        }
        let deadline = Instant::now() + 4 * self.timeout;
        let mut heard = Vec::new();
        loop {
            heard.extend(self.poll_stream(i)?);
            if let Some(nl) = heard.iter().position(|&b| b == b'\n') {
                return Ok(Some(
                    String::from_utf8_lossy(&heard[..nl]).trim().to_owned(),
                ));
            }
            if Instant::now() >= deadline {
                return Ok(None);
            }
        }
    }

    /// One poll of controller `i`'s diagnostic stream: the bytes it had for us.
    fn poll_stream(&mut self, i: usize) -> Result<Vec<u8>, TransportError> {
        let mut poll = Vec::new();
        proto::tunnel_poll(
            &mut poll,
            proto::DIAGNOSTIC_CHANNEL,
            proto::TUNNEL_MAX as u8,
        );
        let mut heard = Vec::new();
        for sub in self.exchange(i, &poll, true)?.unwrap_or_default() {
            if let Subframe::Tunnel {
                to_controller: false,
                text,
                ..
            } = sub
            {
                heard.extend_from_slice(&text);
            }
        }
        Ok(heard)
    }

    /// The configurable value behind a wirecal key, with the factor from its units to cable
    /// units (positive: the limits are magnitudes).
    fn config_item(&self, i: usize, key: &str) -> Option<(&'static str, f64)> {
        let m = self.axes[i].spec.mechanics;
        match key {
            keys::TENSION_MAX => Some((
                "servo.max_current_A",
                m.tension_from_current(1.0, 0.0).abs(),
            )),
            keys::SPEED_MAX => Some(("servo.max_velocity", m.speed_from_turns(1.0).abs())),
            keys::WATCHDOG_TIMEOUT => Some(("servo.default_timeout_s", 1.0)),
            _ => None,
        }
    }

    /// `conf get` of a configurable value, in its own units; `Err(code)`: the NAK to answer.
    fn conf_get(
        &mut self,
        i: usize,
        item: &str,
    ) -> Result<Option<Result<f64, NakCode>>, TransportError> {
        Ok(self
            .diagnostic(i, &format!("conf get {item}"))?
            .map(|line| line.parse::<f64>().map_err(|_| NakCode::UnknownKey)))
    }

    /// The output frame, freshly read, for a `GET` or `SET`: `Err(answer)` when it cannot be.
    fn frame_now(
        &mut self,
        i: usize,
    ) -> Result<Result<OutputFrame, Option<Message>>, TransportError> {
        Ok(match self.read_output_frame(i) {
            Ok(f) => Ok(f),
            Err(OutputFrameError::Port(e)) => return Err(TransportError(e)),
            Err(OutputFrameError::NoAnswer { .. }) => Err(None),
            // A firmware without the items does not keep them.
            Err(_) => Err(Some(Message::Nak {
                code: NakCode::UnknownKey,
            })),
        })
    }

    fn get(&mut self, i: usize, key: Token) -> Result<Option<Message>, TransportError> {
        if [keys::ENCODER_OFFSET, keys::DRIVE_DIRECTION].contains(&key.as_str()) {
            let frame = match self.frame_now(i)? {
                Ok(f) => f,
                Err(answer) => return Ok(answer),
            };
            let m = self.axes[i].spec.mechanics;
            // `+ 0.0`: no negative zero.
            let value = if key.as_str() == keys::ENCODER_OFFSET {
                -frame.offset * m.length_from_turns(1.0) + 0.0
            } else {
                frame.sign * m.direction
            };
            return Ok(Some(Message::Value { key, value }));
        }
        if key.as_str() == keys::DRUM_RADIUS {
            return Ok(Some(Message::Value {
                key,
                value: self.axes[i].spec.mechanics.drum_radius,
            }));
        }
        let Some((item, factor)) = self.config_item(i, key.as_str()) else {
            return Ok(Some(Message::Nak {
                code: NakCode::UnknownKey,
            }));
        };
        Ok(self.conf_get(i, item)?.map(|r| match r {
            Ok(v) => Message::Value {
                key,
                value: v * factor,
            },
            Err(code) => Message::Nak { code },
        }))
    }

    /// `conf set`, then `conf get` to read back what the controller took.
    fn set(&mut self, i: usize, key: Token, value: f64) -> Result<Option<Message>, TransportError> {
        let nak = |code| Ok(Some(Message::Nak { code }));
        if key.as_str() == keys::DRUM_RADIUS {
            return nak(NakCode::ReadOnly);
        }
        if [keys::ENCODER_OFFSET, keys::DRIVE_DIRECTION].contains(&key.as_str()) {
            return self.set_output(i, key.as_str(), value);
        }
        let Some((item, factor)) = self.config_item(i, key.as_str()) else {
            return nak(NakCode::UnknownKey);
        };
        if !(value.is_finite() && value > 0.0) {
            return nak(NakCode::OutOfRange);
        }
        let want = value / factor;
        match self.diagnostic(i, &format!("conf set {item} {want}"))? {
            None => return Ok(None),
            Some(answer) if answer != "OK" => return nak(NakCode::OutOfRange),
            Some(_) => {}
        }
        match self.conf_get(i, item)? {
            None => Ok(None),
            Some(Ok(v)) if (v - want).abs() <= 1e-6 * want.abs().max(1.0) => {
                if key.as_str() == keys::WATCHDOG_TIMEOUT {
                    self.axes[i].watchdog_timeout = value;
                }
                Ok(Some(Message::Ack))
            }
            Some(_) => nak(NakCode::StorageFailed),
        }
    }

    /// `SET` of `encoder.offset` or `drive.direction`: the output frame that makes the
    /// controller report the calibrated cable length (offset) in output revolutions growing
    /// as cable pays out (direction +1). Refused (`NAK 10`) unless the controller is stopped
    /// or in fault: moteus restarts its position tracking whenever `motor_position` changes
    /// (`HandleConfigUpdate`), so a controller in position mode would jump, and a new sign
    /// would turn a tension hold's torque around. After the write the position is put back
    /// where it was, in the new frame, with `d nearest` (the reference's "d nearest"), and
    /// checked: the raw frame, and with it the profile's offset, stays where it was.
    fn set_output(
        &mut self,
        i: usize,
        key: &str,
        value: f64,
    ) -> Result<Option<Message>, TransportError> {
        let nak = |code| Ok(Some(Message::Nak { code }));
        let m = self.axes[i].spec.mechanics;
        if !value.is_finite()
            || value.abs() > 1e6
            || (key == keys::DRIVE_DIRECTION && value != 1.0 && value != -1.0)
        {
            return nak(NakCode::OutOfRange);
        }
        let Some(now) = self.query_controller(i)? else {
            return Ok(None);
        };
        if now.mode != mode::STOPPED && now.mode != mode::FAULT {
            return nak(NakCode::Busy);
        }
        let old = match self.frame_now(i)? {
            Ok(f) => f,
            Err(answer) => return Ok(answer),
        };
        let raw = old.raw_position(now.position);
        let mut new = old;
        if key == keys::DRIVE_DIRECTION {
            new.sign = value * m.direction;
        } else {
            new.offset = -value / m.length_from_turns(1.0) + 0.0;
        }
        let mut wrote = false;
        for (item, want, have) in [
            (OUTPUT_SIGN, new.sign, old.sign),
            (OUTPUT_OFFSET, new.offset, old.offset),
        ] {
            if want == have {
                continue;
            }
            match self.diagnostic(i, &format!("conf set {item} {want}"))? {
                None => return Ok(None),
                Some(answer) if answer != "OK" => return nak(NakCode::OutOfRange),
                Some(_) => wrote = true,
            }
        }
        if !wrote {
            return Ok(Some(Message::Ack));
        }
        let back = match self.frame_now(i)? {
            Ok(f) => f,
            Err(answer) => return Ok(answer),
        };
        // moteus keeps the offset in single precision.
        if back.sign != new.sign
            || (back.offset - new.offset).abs() > 1e-6 * new.offset.abs().max(1.0)
        {
            return nak(NakCode::StorageFailed);
        }
        match self.diagnostic(i, &format!("d nearest {}", back.position(raw)))? {
            None => return Ok(None),
            Some(answer) if answer != "OK" => return nak(NakCode::Unsupported),
            Some(_) => {}
        }
        let Some(after) = self.query_controller(i)? else {
            return Ok(None);
        };
        if (back.raw_position(after.position) - raw).abs() > RESTORE_TOLERANCE {
            return nak(NakCode::Unsupported);
        }
        Ok(Some(Message::Ack))
    }

    /// `conf write`: controller `i`'s configuration from RAM to its flash.
    fn save(&mut self, i: usize) -> Result<Option<Message>, TransportError> {
        Ok(self.diagnostic(i, "conf write")?.map(|answer| {
            if answer == "OK" {
                Message::Ack
            } else {
                Message::Nak {
                    code: NakCode::StorageFailed,
                }
            }
        }))
    }

    fn telemetry(&mut self, i: usize) -> Result<Option<Telemetry>, TransportError> {
        Ok(self.query(i)?.map(|r| self.telemetry_from(i, r)))
    }

    fn telemetry_from(&mut self, i: usize, r: Reading) -> Telemetry {
        let tension = self.tension(i, &r);
        let a = &mut self.axes[i];
        let m = a.spec.mechanics;
        a.last_position = r.position;
        let mut faults = a.latched;
        let armed = r.mode == mode::POSITION;
        if r.mode == mode::TIMEOUT {
            faults = faults | Faults::WATCHDOG;
        }
        if r.mode == mode::FAULT {
            faults = faults
                | match r.fault {
                    35 | 42 | 43 => Faults::ENCODER,
                    38 => Faults::OVERTEMP,
                    _ => Faults::DRIVE,
                };
        }
        let speed = m.speed_from_turns(r.velocity);
        Telemetry {
            time_us: self.start.elapsed().as_micros() as u64,
            length: m.length_from_turns(r.position),
            speed,
            tension,
            mode: if armed { a.mode } else { Mode::Idle },
            faults,
        }
    }

    fn answer(&mut self, i: usize, frame: &Frame) -> Result<Option<Message>, TransportError> {
        Ok(match frame.body {
            Message::Hello { protocol } if protocol != PROTOCOL_VERSION => Some(Message::Nak {
                code: NakCode::UnsupportedVersion,
            }),
            Message::Hello { .. } => self.hello(i)?,
            Message::Idle
            | Message::Hold
            | Message::Impedance { .. }
            | Message::Tension { .. }
            | Message::Velocity { .. }
            | Message::Position { .. } => self.mode_command(i, &frame.body)?,
            Message::Estop => {
                let mut stop = Vec::new();
                proto::write_int8(&mut stop, reg::MODE, &[mode::STOPPED]);
                self.exchange(i, &stop, false)?;
                let a = &mut self.axes[i];
                a.mode = Mode::Idle;
                a.command = None;
                a.latched = a.latched | Faults::ESTOP;
                Some(Message::Ack)
            }
            Message::Heartbeat => {
                if let Some(cmd) = self.axes[i].command.clone() {
                    self.exchange(i, &cmd, false)?;
                }
                None
            }
            Message::Rate { hz } if hz > RATE_MAX => Some(Message::Nak {
                code: NakCode::OutOfRange,
            }),
            Message::Rate { hz } => {
                self.axes[i].rate_hz = hz;
                self.axes[i].next_tlm = Instant::now();
                Some(Message::Ack)
            }
            Message::Poll => self.telemetry(i)?.map(Message::Telemetry),
            Message::ClearFaults { mask } => {
                // Stop clears a fault or timeout mode.
                let mut stop = Vec::new();
                proto::write_int8(&mut stop, reg::MODE, &[mode::STOPPED]);
                self.exchange(i, &stop, false)?;
                let a = &mut self.axes[i];
                a.latched = Faults(a.latched.0 & !mask.0);
                a.command = None;
                a.mode = Mode::Idle;
                Some(Message::Ack)
            }
            Message::Get { key } => self.get(i, key)?,
            Message::Set { key, value } => self.set(i, key, value)?,
            Message::SetWord { .. } => Some(Message::Nak {
                code: NakCode::UnknownKey,
            }),
            Message::Save => self.save(i)?,
            _ => Some(Message::Nak {
                code: NakCode::UnknownMessage,
            }),
        })
    }

    fn stream(&mut self) -> Result<(), TransportError> {
        let now = Instant::now();
        let mut due = Vec::new();
        for i in 0..self.axes.len() {
            let a = &self.axes[i];
            if a.rate_hz == 0 || now < a.next_tlm {
                continue;
            }
            let period = Duration::from_secs_f64(1.0 / f64::from(a.rate_hz));
            self.axes[i].next_tlm = (a.next_tlm + period).max(now);
            due.push(i);
        }
        if due.is_empty() {
            return Ok(());
        }
        // An axis streaming before its HELLO: its output frame is read once, first.
        for &i in &due {
            self.frame(i)?;
        }
        let readings = self.query_many(&due)?;
        for (&i, r) in due.iter().zip(readings) {
            let Some(r) = r else { continue };
            let t = self.telemetry_from(i, r);
            let seq = self.axes[i].tlm_seq;
            self.axes[i].tlm_seq = seq.wrapping_add(1);
            let src = self.axes[i].spec.address;
            self.host.emit_telemetry(src, seq, t);
        }
        Ok(())
    }
}

impl super::Nodes for MoteusAdapter {
    fn addresses(&self) -> Vec<Address> {
        self.axes.iter().map(|a| a.spec.address).collect()
    }

    fn answer_node(&mut self, i: usize, frame: &Frame) -> Option<Message> {
        // A port error: no answer; the host's request times out.
        self.answer(i, frame).ok().flatten()
    }

    fn host(&mut self) -> &mut super::HostSide {
        &mut self.host
    }
}

impl Transport for MoteusAdapter {
    fn read(&mut self, buf: &mut [u8], timeout: Duration) -> Result<usize, TransportError> {
        if self.host.is_empty() {
            self.stream()?;
        }
        let due = self
            .axes
            .iter()
            .filter(|a| a.rate_hz > 0)
            .map(|a| a.next_tlm)
            .min();
        Ok(self.host.read(buf, due, timeout))
    }

    fn write_all(&mut self, bytes: &[u8]) -> Result<(), TransportError> {
        for frame in self.host.frames(bytes) {
            super::dispatch(self, frame);
        }
        Ok(())
    }

    fn name(&self) -> String {
        format!("fdcanusb {}", self.name)
    }
}
