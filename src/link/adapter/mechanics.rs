//! The winch mechanics that turn a drive's motor units into cable units: turns of the motor
//! into metres of cable paid out, motor current into cable tension. `wirecal-rig(5)` states
//! the formulas, how accurate the current-based tension is and how to calibrate it.
//!
//! Sign conventions: cable length and speed are positive paying out (as in
//! `wirecal-protocol(7)`); `direction` is +1 when positive motor turns pay cable out.

use std::f64::consts::TAU;

/// How one winch turns motor units into cable units. Built only from a validated rig file
/// entry, so every field is in range: `drum_radius`, `gear_ratio` and `torque_constant`
/// positive, `direction` ±1, `friction` ≥ 0.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WinchMechanics {
    /// m, drum radius to the cable centreline.
    pub drum_radius: f64,
    /// Motor turns per drum turn.
    pub gear_ratio: f64,
    /// +1: positive motor turns pay cable out; −1: they reel it in.
    pub direction: f64,
    /// N·m/A, motor torque per ampere of Iq.
    pub torque_constant: f64,
    /// N, Coulomb friction of drum and gear referred to the cable: while the cable moves,
    /// the motor sees the tension less (paying out) or more (reeling in) by this much.
    pub friction: f64,
}

/// Below this cable speed (m/s) the drum counts as standing still: static friction is
/// anywhere in ±`friction`, so no friction correction is made.
pub const STANDSTILL_SPEED: f64 = 1e-3;

impl WinchMechanics {
    /// Cable metres per motor turn, signed by `direction`.
    fn metres_per_turn(&self) -> f64 {
        self.direction * TAU * self.drum_radius / self.gear_ratio
    }

    /// Cable paid out, m, for the motor's position in turns:
    /// `direction × turns / gear_ratio × 2π × drum_radius`.
    pub fn length_from_turns(&self, turns: f64) -> f64 {
        turns * self.metres_per_turn()
    }

    /// The motor position in turns that pays out `length` m of cable.
    pub fn turns_from_length(&self, length: f64) -> f64 {
        length / self.metres_per_turn()
    }

    /// Cable speed, m/s (positive paying out), for a motor speed in turns/s.
    pub fn speed_from_turns(&self, turns_per_second: f64) -> f64 {
        self.length_from_turns(turns_per_second)
    }

    /// Motor speed in turns/s for a cable speed in m/s.
    pub fn turns_from_speed(&self, speed: f64) -> f64 {
        self.turns_from_length(speed)
    }

    /// Newtons of cable tension per ampere of Iq at the motor, without friction. The cable
    /// pulls its drum toward paying out; the drive holds it with the opposite torque, so a
    /// positive tension needs current of sign `−direction`.
    fn newtons_per_amp(&self) -> f64 {
        -self.direction * self.torque_constant * self.gear_ratio / self.drum_radius
    }

    /// Cable tension, N, from the motor's measured Iq (A) while the cable moves at `speed`
    /// (m/s): `−direction × Iq × torque_constant × gear_ratio / drum_radius`, corrected by
    /// the friction the motion sees (none at a standstill).
    pub fn tension_from_current(&self, iq: f64, speed: f64) -> f64 {
        // `+ 0.0`: no negative zero from a motor at rest.
        let held = iq * self.newtons_per_amp() + 0.0;
        if speed > STANDSTILL_SPEED {
            held + self.friction
        } else if speed < -STANDSTILL_SPEED {
            held - self.friction
        } else {
            held
        }
    }

    /// The Iq (A) that holds `tension` N at a standstill (a torque-mode setpoint).
    pub fn current_for_tension(&self, tension: f64) -> f64 {
        tension / self.newtons_per_amp()
    }

    /// The motor torque (N·m) that holds `tension` N at a standstill (moteus and ODrive 0.6
    /// command torque, not current).
    pub fn torque_for_tension(&self, tension: f64) -> f64 {
        self.current_for_tension(tension) * self.torque_constant
    }

    /// Cable tension, N, from a motor torque (N·m) the drive reports, as
    /// [`WinchMechanics::tension_from_current`].
    pub fn tension_from_torque(&self, torque: f64, speed: f64) -> f64 {
        self.tension_from_current(torque / self.torque_constant, speed)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn winch(direction: f64, friction: f64) -> WinchMechanics {
        WinchMechanics {
            drum_radius: 0.03,
            gear_ratio: 5.0,
            direction,
            torque_constant: 0.083,
            friction,
        }
    }

    #[test]
    fn one_drum_turn_pays_out_its_circumference_signed_by_direction() {
        for direction in [1.0, -1.0] {
            let w = winch(direction, 0.0);
            // Five motor turns are one drum turn: 2π × 0.03 m.
            let l = w.length_from_turns(5.0);
            assert!((l - direction * TAU * 0.03).abs() < 1e-15, "{l}");
            assert!((w.turns_from_length(l) - 5.0).abs() < 1e-12);
            assert!((w.turns_from_speed(w.speed_from_turns(-2.5)) + 2.5).abs() < 1e-12);
        }
    }

    #[test]
    fn tension_from_current_balances_the_drum_torque() {
        // Torque balance on the drum: tension × r = −direction × gear × kt × Iq.
        for direction in [1.0, -1.0] {
            let w = winch(direction, 0.0);
            let iq = w.current_for_tension(100.0);
            assert!((100.0 * 0.03 + direction * 5.0 * 0.083 * iq).abs() < 1e-12);
            assert_eq!(iq.signum(), -direction);
            assert!((w.tension_from_current(iq, 0.0) - 100.0).abs() < 1e-12);
            let torque = w.torque_for_tension(100.0);
            assert!((w.tension_from_torque(torque, 0.0) - 100.0).abs() < 1e-12);
        }
    }

    #[test]
    fn friction_is_corrected_only_while_the_cable_moves() {
        let w = winch(1.0, 4.0);
        let iq = w.current_for_tension(50.0);
        assert!((w.tension_from_current(iq, 0.0) - 50.0).abs() < 1e-12);
        // Paying out, friction helps the motor hold: the cable pulls harder than it feels.
        assert!((w.tension_from_current(iq, 0.1) - 54.0).abs() < 1e-12);
        // Reeling in, the motor overcomes friction as well: the cable pulls less.
        assert!((w.tension_from_current(iq, -0.1) - 46.0).abs() < 1e-12);
    }
}
