//! The last half minute of every wire's tension and cable reading, for the live plots of
//! steps 3 and 4. Filled on the clock's ticks (not per telemetry frame: 32 winches at
//! 250 Hz would be 240 000 points), at most one row per [`SPACING`], so that a frame draws
//! at most 300 points per wire.

use std::collections::VecDeque;

use super::app::WinchLive;

/// How far back the plots look, s.
pub const SPAN: f64 = 30.0;
/// The closest two rows are, s.
pub const SPACING: f64 = 0.1;

/// One row per tick: the time and each wire's tension (NaN: not reported) and reading.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct History {
    rows: VecDeque<Row>,
}

#[derive(Debug, Clone, PartialEq)]
struct Row {
    t: f64,
    tension: Vec<f64>,
    reading: Vec<f64>,
}

/// Which quantity a series is of.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Quantity {
    /// N.
    Tension,
    /// Cable reading, m.
    Reading,
}

impl History {
    /// Record the wires as they are at `now` (unless the last row is younger than
    /// [`SPACING`]); rows older than [`SPAN`] go. A clock that went back (a new session
    /// time base) starts afresh.
    pub fn record(&mut self, now: f64, wires: &[WinchLive]) {
        if let Some(last) = self.rows.back() {
            if now < last.t {
                self.rows.clear();
            } else if now - last.t < SPACING * 0.9 {
                // (0.9: ticks 50 ms apart on a jittery clock still give a row every other.)
                return;
            }
        }
        self.rows.push_back(Row {
            t: now,
            tension: wires
                .iter()
                .map(|w| w.tension.unwrap_or(f64::NAN))
                .collect(),
            reading: wires.iter().map(|w| w.reading).collect(),
        });
        while self.rows.front().is_some_and(|r| r.t < now - SPAN) {
            self.rows.pop_front();
        }
    }

    pub fn is_empty(&self) -> bool {
        self.rows.is_empty()
    }

    /// Wire `wire`'s series as (seconds before `now` — negative —, value), oldest first;
    /// values not reported are left out.
    pub fn series(&self, wire: usize, what: Quantity, now: f64) -> Vec<(f64, f64)> {
        self.rows
            .iter()
            .filter_map(|r| {
                let v = match what {
                    Quantity::Tension => r.tension.get(wire),
                    Quantity::Reading => r.reading.get(wire),
                }
                .copied()?;
                v.is_finite().then_some((r.t - now, v))
            })
            .collect()
    }

    /// The smallest and largest value of `what` over every wire, if any.
    pub fn range(&self, what: Quantity) -> Option<(f64, f64)> {
        let mut lo = f64::INFINITY;
        let mut hi = f64::NEG_INFINITY;
        for r in &self.rows {
            let v = match what {
                Quantity::Tension => &r.tension,
                Quantity::Reading => &r.reading,
            };
            for x in v.iter().filter(|x| x.is_finite()) {
                lo = lo.min(*x);
                hi = hi.max(*x);
            }
        }
        (lo <= hi).then_some((lo, hi))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn wires(tension: Option<f64>, reading: f64) -> Vec<WinchLive> {
        vec![WinchLive {
            tension,
            reading,
            ..WinchLive::default()
        }]
    }

    #[test]
    fn keeps_half_a_minute_at_most_ten_rows_a_second() {
        let mut h = History::default();
        for k in 0..1000 {
            let t = k as f64 * 0.05;
            h.record(t, &wires(Some(t), 2.0 * t));
        }
        let end = 999.0 * 0.05;
        let s = h.series(0, Quantity::Tension, end);
        // 0.05 s ticks, 0.1 s spacing: every other tick, over the last 30 s (the row at
        // exactly 30 s back stays or goes with the rounding of the tick times).
        assert!((300..=301).contains(&s.len()), "{} rows", s.len());
        let (age, last) = *s.last().unwrap();
        assert!(s[0].0 >= -SPAN && age > -SPACING && age <= 0.0, "{s:?}");
        assert_eq!(last, end + age);
        let r = h.series(0, Quantity::Reading, end);
        assert_eq!(r.last().unwrap().1, 2.0 * last);
        assert_eq!(
            h.range(Quantity::Reading).map(|(_, hi)| hi),
            Some(2.0 * last)
        );
    }

    #[test]
    fn unreported_tensions_are_gaps_and_a_clock_going_back_starts_afresh() {
        let mut h = History::default();
        h.record(1.0, &wires(None, 1.0));
        h.record(2.0, &wires(Some(5.0), 1.0));
        assert_eq!(h.series(0, Quantity::Tension, 2.0), vec![(0.0, 5.0)]);
        h.record(0.5, &wires(Some(7.0), 1.0));
        assert_eq!(h.series(0, Quantity::Tension, 0.5), vec![(0.0, 7.0)]);
        assert!(h.series(3, Quantity::Tension, 0.5).is_empty());
    }
}
