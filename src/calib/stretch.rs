//! Elastic cables: map readings taken under tension to the geometric readings the
//! calibration model expects.
//!
//! A winch's encoder counts the cable it has paid out: the unstretched (material) length
//! `l₀` plus the encoder zero, `m = l₀ + c`. Under tension `T` a cable of stiffness `EA`
//! spans `s = l₀ (1 + T/EA)`. The geometric reading is therefore
//! `m' = s + c = m + (m − c) T/EA`. The offset `c` is taken from the nominal profile; an
//! error `δc` in it changes the correction by `δc · T/EA`, far below the reading noise for any
//! realistic cable (`T/EA` of order 10⁻³).

use crate::model::Robot;
use crate::model::Sample;

/// The geometric reading of wire `wire` for reading `m` under tension `t`.
pub fn geometric_reading(wire: &crate::model::Wire, m: f64, t: f64) -> f64 {
    match wire.stiffness {
        Some(ea) => m + (m - wire.offset) * t / ea,
        None => m,
    }
}

/// Correct every sample that carries tensions for cable stretch, in place. Returns how many
/// samples were corrected (those without tensions, and wires without `ea`, are unchanged).
pub fn correct_samples(robot: &Robot, samples: &mut [Sample]) -> usize {
    let mut corrected = 0;
    for s in samples.iter_mut() {
        let Some(t) = &s.tensions else { continue };
        let mut any = false;
        for ((m, t), w) in s.readings.iter_mut().zip(t).zip(&robot.wires) {
            // A sagging cable's model reads unstretched cable (DESIGN.md §7).
            if w.stiffness.is_some() && w.mass_per_length == 0.0 {
                *m = geometric_reading(w, *m, *t);
                any = true;
            }
        }
        corrected += usize::from(any);
    }
    corrected
}
