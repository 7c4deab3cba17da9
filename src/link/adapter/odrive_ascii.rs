//! The ODrive ASCII protocol, firmware 0.5.x, as its public documentation describes it:
//! <https://docs.odriverobotics.com/v/0.5.6/ascii-protocol.html> (the property names are
//! those of the 0.5.6 API reference, <https://docs.odriverobotics.com/v/0.5.6/fibre_types/com_odriverobotics_ODrive.html>).
//! Both the adapter (host side) and the simulated ODrive use this codec.
//!
//! A command is one line, `command *CS ; comment`, ended by a new-line character. `*CS` is
//! the GCode checksum: the XOR of every byte before the `*` (the space before it included), in decimal. If and only if a
//! command carries a checksum, the answer carries one too. The commands used here:
//!
//! | command | answer | what |
//! |---|---|---|
//! | `p AXIS POS [VEL_FF [TORQUE_FF]]` | none | position setpoint, turns (and turns/s, N·m) |
//! | `v AXIS VEL [TORQUE_FF]` | none | velocity setpoint, turns/s |
//! | `c AXIS TORQUE` | none | torque setpoint, N·m |
//! | `f AXIS` | `POS VEL` | feedback: position (turns) and velocity (turns/s) estimates |
//! | `r PROPERTY` | the value | read a property |
//! | `w PROPERTY VALUE` | none | write a property (booleans as 0 or 1) |
//! | `u AXIS` | none | feed the axis' watchdog |
//! | `i` | several lines | board info, with the full serial number |
//! | `ss` / `sc` | none | save the configuration / clear the errors |
//!
//! What differs in firmware 0.6 (not spoken here): `es AXIS POS` sets the absolute position
//! (0.5 has none: the position reference stays with the host), `axisN.pos_estimate`
//! replaces `axisN.encoder.pos_estimate`, errors are read from `axisN.active_errors` and
//! `axisN.disarm_reason` instead of the per-component `error` fields, and `r` answers are not
//! cut short.
//!
//! Traps of 0.5.x the adapter avoids: an `r` answer is cut to [`READ_REPLY_MAX`] characters
//! (a 12-digit `serial_number` comes back as a prefix: the serial is read from `i`); a CR
//! before the LF is a second, empty line, answered `unknown command` (so lines end in LF
//! only); `w` and the motion commands are not acknowledged (what matters is read back); `ss`
//! does nothing while an axis is armed; a watchdog enabled before it was fed trips at once.

use std::fmt::Write as _;

/// An `r` answer of firmware 0.5.x holds at most this many characters.
pub const READ_REPLY_MAX: usize = 9;

/// The answer to a command the firmware does not know (and to an empty line).
pub const UNKNOWN_COMMAND: &str = "unknown command";

/// The answer to `r`/`w` of a property the firmware does not have.
pub const INVALID_PROPERTY: &str = "invalid property";

/// `requested_state` / `current_state` values used here (`AxisState`).
pub mod state {
    pub const IDLE: u32 = 1;
    pub const CLOSED_LOOP_CONTROL: u32 = 8;

    /// The state's name, as odrivetool prints it.
    pub fn name(state: u32) -> &'static str {
        match state {
            0 => "UNDEFINED",
            1 => "IDLE",
            2 => "STARTUP_SEQUENCE",
            3 => "FULL_CALIBRATION_SEQUENCE",
            4 => "MOTOR_CALIBRATION",
            6 => "ENCODER_INDEX_SEARCH",
            7 => "ENCODER_OFFSET_CALIBRATION",
            8 => "CLOSED_LOOP_CONTROL",
            9 => "LOCKIN_SPIN",
            10 => "ENCODER_DIR_FIND",
            11 => "HOMING",
            12 => "ENCODER_HALL_POLARITY_CALIBRATION",
            13 => "ENCODER_HALL_PHASE_CALIBRATION",
            _ => "UNKNOWN_STATE",
        }
    }
}

/// `controller.config.control_mode` values (`ControlMode`).
pub mod control_mode {
    pub const VOLTAGE: u32 = 0;
    pub const TORQUE: u32 = 1;
    pub const VELOCITY: u32 = 2;
    pub const POSITION: u32 = 3;
}

/// Which component an error field belongs to: each has its own bit names.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Component {
    Axis,
    Motor,
    Encoder,
    Controller,
}

impl Component {
    pub const ALL: [Component; 4] = [
        Component::Axis,
        Component::Motor,
        Component::Encoder,
        Component::Controller,
    ];

    /// The error property of axis `axis`.
    pub fn error_property(self, axis: u32) -> String {
        match self {
            Component::Axis => format!("axis{axis}.error"),
            Component::Motor => format!("axis{axis}.motor.error"),
            Component::Encoder => format!("axis{axis}.encoder.error"),
            Component::Controller => format!("axis{axis}.controller.error"),
        }
    }

    fn prefix(self) -> &'static str {
        match self {
            Component::Axis => "AXIS_ERROR_",
            Component::Motor => "MOTOR_ERROR_",
            Component::Encoder => "ENCODER_ERROR_",
            Component::Controller => "CONTROLLER_ERROR_",
        }
    }

    /// The bits of this component's error field, firmware 0.5.x.
    fn bits(self) -> &'static [(u64, &'static str)] {
        match self {
            Component::Axis => &[
                (0x1, "INVALID_STATE"),
                (0x40, "MOTOR_FAILED"),
                (0x80, "SENSORLESS_ESTIMATOR_FAILED"),
                (0x100, "ENCODER_FAILED"),
                (0x200, "CONTROLLER_FAILED"),
                (0x800, "WATCHDOG_TIMER_EXPIRED"),
                (0x1000, "MIN_ENDSTOP_PRESSED"),
                (0x2000, "MAX_ENDSTOP_PRESSED"),
                (0x4000, "ESTOP_REQUESTED"),
                (0x20000, "HOMING_WITHOUT_ENDSTOP"),
                (0x40000, "OVER_TEMP"),
                (0x80000, "UNKNOWN_POSITION"),
            ],
            Component::Motor => &[
                (0x1, "PHASE_RESISTANCE_OUT_OF_RANGE"),
                (0x2, "PHASE_INDUCTANCE_OUT_OF_RANGE"),
                (0x8, "DRV_FAULT"),
                (0x10, "CONTROL_DEADLINE_MISSED"),
                (0x80, "MODULATION_MAGNITUDE"),
                (0x400, "CURRENT_SENSE_SATURATION"),
                (0x1000, "CURRENT_LIMIT_VIOLATION"),
                (0x10000, "MODULATION_IS_NAN"),
                (0x20000, "MOTOR_THERMISTOR_OVER_TEMP"),
                (0x40000, "FET_THERMISTOR_OVER_TEMP"),
                (0x80000, "TIMER_UPDATE_MISSED"),
                (0x100000, "CURRENT_MEASUREMENT_UNAVAILABLE"),
                (0x200000, "CONTROLLER_FAILED"),
                (0x400000, "I_BUS_OUT_OF_RANGE"),
                (0x800000, "BRAKE_RESISTOR_DISARMED"),
                (0x1000000, "SYSTEM_LEVEL"),
                (0x2000000, "BAD_TIMING"),
                (0x4000000, "UNKNOWN_PHASE_ESTIMATE"),
                (0x8000000, "UNKNOWN_PHASE_VEL"),
                (0x10000000, "UNKNOWN_TORQUE"),
                (0x20000000, "UNKNOWN_CURRENT_COMMAND"),
                (0x40000000, "UNKNOWN_CURRENT_MEASUREMENT"),
                (0x80000000, "UNKNOWN_VBUS_VOLTAGE"),
                (0x100000000, "UNKNOWN_VOLTAGE_COMMAND"),
                (0x200000000, "UNKNOWN_GAINS"),
                (0x400000000, "CONTROLLER_INITIALIZING"),
                (0x800000000, "UNBALANCED_PHASES"),
            ],
            Component::Encoder => &[
                (0x1, "UNSTABLE_GAIN"),
                (0x2, "CPR_POLEPAIRS_MISMATCH"),
                (0x4, "NO_RESPONSE"),
                (0x8, "UNSUPPORTED_ENCODER_MODE"),
                (0x10, "ILLEGAL_HALL_STATE"),
                (0x20, "INDEX_NOT_FOUND_YET"),
                (0x40, "ABS_SPI_TIMEOUT"),
                (0x80, "ABS_SPI_COM_FAIL"),
                (0x100, "ABS_SPI_NOT_READY"),
                (0x200, "HALL_NOT_CALIBRATED_YET"),
            ],
            Component::Controller => &[
                (0x1, "OVERSPEED"),
                (0x2, "INVALID_INPUT_MODE"),
                (0x4, "UNSTABLE_GAIN"),
                (0x8, "INVALID_MIRROR_AXIS"),
                (0x10, "INVALID_LOAD_ENCODER"),
                (0x20, "INVALID_ESTIMATE"),
                (0x40, "INVALID_CIRCULAR_RANGE"),
                (0x80, "SPINOUT_DETECTED"),
            ],
        }
    }

    /// The names of the bits set in `mask`, as odrivetool's `dump_errors` prints them
    /// (`MOTOR_ERROR_DRV_FAULT`); a bit without a name is given in hex.
    pub fn names(self, mask: u64) -> Vec<String> {
        let mut out = Vec::new();
        let mut rest = mask;
        for &(bit, name) in self.bits() {
            if mask & bit != 0 {
                out.push(format!("{}{name}", self.prefix()));
                rest &= !bit;
            }
        }
        if rest != 0 {
            out.push(format!("{}0x{rest:X}", self.prefix()));
        }
        out
    }
}

/// The GCode checksum: XOR of every byte.
pub fn checksum(bytes: &[u8]) -> u8 {
    bytes.iter().fold(0, |a, b| a ^ b)
}

/// One command line, LF-terminated, with its checksum when `with_checksum`.
pub fn command_line(command: &str, with_checksum: bool) -> Vec<u8> {
    let mut out = String::with_capacity(command.len() + 8);
    out.push_str(command);
    if with_checksum {
        // Over every byte before the `*`, the separating space included.
        out.push(' ');
        let cs = checksum(out.as_bytes());
        let _ = write!(out, "*{cs}");
    }
    out.push('\n');
    out.into_bytes()
}

/// Why a received line is not a good answer.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum LineError {
    #[error("checksum {received} but the line's is {computed}")]
    Checksum { received: u8, computed: u8 },
    #[error("no checksum on a line that must carry one")]
    NoChecksum,
    #[error("not ASCII text")]
    NotText,
}

/// Split a received (or sent) line, without its line ending, into its text and whether it
/// carried a checksum, checking it. A `; comment` is dropped.
pub fn parse_line(line: &[u8]) -> Result<(&str, bool), LineError> {
    let text = std::str::from_utf8(line).map_err(|_| LineError::NotText)?;
    let text = text.split(';').next().unwrap_or("");
    match text.rfind('*') {
        Some(star) => {
            let body = &text[..star];
            let received: u8 = text[star + 1..]
                .trim()
                .parse()
                .map_err(|_| LineError::NoChecksum)?;
            let computed = checksum(body.as_bytes());
            if received != computed {
                return Err(LineError::Checksum { received, computed });
            }
            Ok((body.trim(), true))
        }
        None => Ok((text.trim(), false)),
    }
}

/// A number as the firmware prints it (`%f`-like, six decimals): what `f` answers carry.
pub fn format_float(v: f64) -> String {
    format!("{v:.6}")
}

/// Cut an `r` answer as firmware 0.5.x does.
pub fn cut_read_reply(text: &str) -> &str {
    let end = text
        .char_indices()
        .nth(READ_REPLY_MAX)
        .map_or(text.len(), |(i, _)| i);
    &text[..end]
}

/// The board's answer to `i`: one `key: value` per line. Only the serial number and the
/// firmware version are used.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct BoardInfo {
    pub serial: String,
    pub firmware: String,
}

/// Lines of the `i` answer, in the order the firmware prints them.
pub fn board_info_lines(info: &BoardInfo, hardware: &str) -> Vec<String> {
    vec![
        format!("Hardware version: {hardware}"),
        format!("Firmware version: {}", info.firmware),
        format!("Serial number: {}", info.serial),
    ]
}

/// Read the serial number and firmware version out of the `i` answer's lines.
pub fn parse_board_info<'a>(lines: impl IntoIterator<Item = &'a str>) -> Option<BoardInfo> {
    let (mut serial, mut firmware) = (None, None);
    for line in lines {
        if let Some((key, value)) = line.split_once(':') {
            match key.trim().to_ascii_lowercase().as_str() {
                "serial number" => serial = Some(value.trim().to_owned()),
                "firmware version" => firmware = Some(value.trim().to_owned()),
                _ => {}
            }
        }
    }
    Some(BoardInfo {
        serial: serial?,
        firmware: firmware?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checksum_is_the_xor_of_the_command_and_is_verified() {
        let line = command_line("r vbus_voltage", true);
        let text = std::str::from_utf8(&line).unwrap();
        let expected = b"r vbus_voltage ".iter().fold(0u8, |a, b| a ^ b);
        assert_eq!(text, format!("r vbus_voltage *{expected}\n"));
        assert_eq!(
            parse_line(text.trim_end().as_bytes()),
            Ok(("r vbus_voltage", true))
        );
        let bad = format!("r vbus_voltage *{}", expected ^ 1);
        assert!(matches!(
            parse_line(bad.as_bytes()),
            Err(LineError::Checksum { .. })
        ));
        assert_eq!(parse_line(b"24.087744 ; volts"), Ok(("24.087744", false)));
        assert_eq!(command_line("u 0", false), b"u 0\n");
    }

    #[test]
    fn errors_are_decoded_by_name() {
        assert_eq!(
            Component::Motor.names(0x8 | 0x1000),
            [
                "MOTOR_ERROR_DRV_FAULT",
                "MOTOR_ERROR_CURRENT_LIMIT_VIOLATION"
            ]
        );
        assert_eq!(
            Component::Axis.names(0x800 | 0x4),
            ["AXIS_ERROR_WATCHDOG_TIMER_EXPIRED", "AXIS_ERROR_0x4"]
        );
        assert!(Component::Encoder.names(0).is_empty());
        assert_eq!(state::name(8), "CLOSED_LOOP_CONTROL");
    }

    #[test]
    fn read_replies_are_cut_like_the_firmware_and_the_serial_comes_from_i() {
        assert_eq!(cut_read_reply("208737853548"), "208737853");
        assert_eq!(cut_read_reply("-1.25"), "-1.25");
        let info = BoardInfo {
            serial: "208737853548".into(),
            firmware: "0.5.6".into(),
        };
        let lines = board_info_lines(&info, "3.6-56V");
        assert_eq!(
            parse_board_info(lines.iter().map(String::as_str)),
            Some(info)
        );
    }
}
