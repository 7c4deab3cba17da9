//! The report's figures as inline SVG: plain text, no script, no font or image fetched.
//! Every mark that carries a meaning has a shape or a label as well as a colour, so the
//! report reads the same printed in black and white.

use std::fmt::Write as _;

use super::esc;

/// A plot area: data bounds mapped onto a `w` × `h` SVG with margins for the axes.
pub struct Frame {
    pub w: f64,
    pub h: f64,
    left: f64,
    right: f64,
    top: f64,
    bottom: f64,
    x: (f64, f64),
    y: (f64, f64),
    log_y: bool,
    /// Categories along x (wires): no numeric ticks, the caller labels them.
    categorical: bool,
}

impl Frame {
    /// A linear frame; the y range is stretched so that one metre is as long on both axes
    /// when `equal` (geometry views).
    pub fn new(w: f64, h: f64, x: (f64, f64), y: (f64, f64), equal: bool) -> Frame {
        let mut f = Frame {
            w,
            h,
            left: 52.0,
            right: 12.0,
            top: 12.0,
            bottom: 36.0,
            x,
            y,
            log_y: false,
            categorical: false,
        };
        if equal {
            let sx = f.plot_w() / (x.1 - x.0).max(1e-9);
            let sy = f.plot_h() / (y.1 - y.0).max(1e-9);
            let s = sx.min(sy);
            let (cx, cy) = ((x.0 + x.1) / 2.0, (y.0 + y.1) / 2.0);
            let (hx, hy) = (f.plot_w() / s / 2.0, f.plot_h() / s / 2.0);
            f.x = (cx - hx, cx + hx);
            f.y = (cy - hy, cy + hy);
        }
        f
    }

    /// A frame whose y axis is logarithmic over `y` (both > 0).
    pub fn log(w: f64, h: f64, x: (f64, f64), y: (f64, f64)) -> Frame {
        let mut f = Frame::new(w, h, x, (y.0.log10(), y.1.log10()), false);
        f.log_y = true;
        f
    }

    /// The same frame with categories along x instead of numeric ticks.
    pub fn categorical(mut self) -> Frame {
        self.categorical = true;
        self
    }

    fn plot_w(&self) -> f64 {
        self.w - self.left - self.right
    }

    fn plot_h(&self) -> f64 {
        self.h - self.top - self.bottom
    }

    pub fn px(&self, x: f64) -> f64 {
        self.left + (x - self.x.0) / (self.x.1 - self.x.0) * self.plot_w()
    }

    pub fn py(&self, y: f64) -> f64 {
        let y = if self.log_y {
            y.max(10f64.powf(self.y.0)).log10()
        } else {
            y
        };
        self.top + (self.y.1 - y) / (self.y.1 - self.y.0) * self.plot_h()
    }

    /// Data units per pixel along x (for lengths drawn to scale).
    pub fn scale(&self) -> f64 {
        self.plot_w() / (self.x.1 - self.x.0)
    }

    /// The SVG's opening tag, the axes with ticks and their labels.
    pub fn open(&self, out: &mut String, title: &str, x_label: &str, y_label: &str) {
        let _ = write!(
            out,
            r#"<svg xmlns="http://www.w3.org/2000/svg" viewBox="0 0 {w} {h}" width="100%" role="img" aria-label="{t}" font-family="sans-serif" font-size="10"><title>{t}</title>"#,
            w = self.w,
            h = self.h,
            t = esc(title)
        );
        let (x0, x1) = (self.left, self.w - self.right);
        let (y0, y1) = (self.top, self.h - self.bottom);
        let _ = write!(
            out,
            r##"<rect x="{x0}" y="{y0}" width="{}" height="{}" fill="none" stroke="#444" stroke-width="0.8"/>"##,
            x1 - x0,
            y1 - y0
        );
        let x_ticks = if self.categorical {
            Vec::new()
        } else {
            ticks(self.x.0, self.x.1, 6)
        };
        for v in x_ticks {
            let x = self.px(v);
            let _ = write!(
                out,
                r##"<line x1="{x:.1}" y1="{y1}" x2="{x:.1}" y2="{:.1}" stroke="#444"/><text x="{x:.1}" y="{:.1}" text-anchor="middle">{}</text>"##,
                y1 + 4.0,
                y1 + 14.0,
                num(v)
            );
        }
        let y_ticks: Vec<(f64, String)> = if self.log_y {
            (self.y.0.ceil() as i32..=self.y.1.floor() as i32)
                .map(|e| (10f64.powi(e), format!("1e{e}")))
                .collect()
        } else {
            ticks(self.y.0, self.y.1, 5)
                .into_iter()
                .map(|v| (v, num(v)))
                .collect()
        };
        for (v, text) in y_ticks {
            let y = self.py(v);
            let _ = write!(
                out,
                r##"<line x1="{:.1}" y1="{y:.1}" x2="{x0}" y2="{y:.1}" stroke="#444"/><text x="{:.1}" y="{:.1}" text-anchor="end">{text}</text>"##,
                x0 - 4.0,
                x0 - 6.0,
                y + 3.5
            );
        }
        let _ = write!(
            out,
            r#"<text x="{:.1}" y="{:.1}" text-anchor="middle">{}</text><text transform="translate(12 {:.1}) rotate(-90)" text-anchor="middle">{}</text>"#,
            (x0 + x1) / 2.0,
            self.h - 6.0,
            esc(x_label),
            (y0 + y1) / 2.0,
            esc(y_label)
        );
    }
}

/// About `n` round tick values covering `[lo, hi]`.
pub fn ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    if hi <= lo || !lo.is_finite() || !hi.is_finite() {
        return Vec::new();
    }
    let raw = (hi - lo) / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|k| k * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let mut v = (lo / step).ceil() * step;
    let mut out = Vec::new();
    while v <= hi + step * 1e-9 {
        out.push(if v.abs() < step * 1e-9 { 0.0 } else { v });
        v += step;
    }
    out
}

/// A tick label: as few digits as the value needs.
pub fn num(v: f64) -> String {
    let s = format!("{v:.3}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" { "0".into() } else { s.into() }
}

/// A round factor (1, 2 or 5 × 10ⁿ) near `k`, at least 1.
pub fn round_factor(k: f64) -> f64 {
    if k.is_nan() || k <= 1.0 || !k.is_finite() {
        return 1.0;
    }
    let mag = 10f64.powf(k.log10().floor());
    [1.0, 2.0, 5.0, 10.0]
        .into_iter()
        .map(|f| f * mag)
        .rfind(|f| *f <= k)
        .unwrap_or(mag)
}

pub fn text(out: &mut String, x: f64, y: f64, anchor: &str, s: &str) {
    let _ = write!(
        out,
        r#"<text x="{x:.1}" y="{y:.1}" text-anchor="{anchor}">{}</text>"#,
        esc(s)
    );
}

/// An arrow from (x1, y1) to (x2, y2) in pixels, with a drawn head.
pub fn arrow(out: &mut String, x1: f64, y1: f64, x2: f64, y2: f64, colour: &str) {
    let _ = write!(
        out,
        r#"<line x1="{x1:.1}" y1="{y1:.1}" x2="{x2:.1}" y2="{y2:.1}" stroke="{colour}" stroke-width="1.4"/>"#
    );
    let (dx, dy) = (x2 - x1, y2 - y1);
    let len = (dx * dx + dy * dy).sqrt();
    if len < 1.0 {
        return;
    }
    let (ux, uy) = (dx / len, dy / len);
    let head = 5.0f64.min(len * 0.6);
    let (bx, by) = (x2 - ux * head, y2 - uy * head);
    let _ = write!(
        out,
        r#"<polygon points="{x2:.1},{y2:.1} {:.1},{:.1} {:.1},{:.1}" fill="{colour}"/>"#,
        bx - uy * head * 0.45,
        by + ux * head * 0.45,
        bx + uy * head * 0.45,
        by - ux * head * 0.45
    );
}

pub fn close(out: &mut String) {
    out.push_str("</svg>");
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_round_and_cover_the_range() {
        assert_eq!(ticks(-2.2, 2.2, 5), vec![-2.0, -1.0, 0.0, 1.0, 2.0]);
        assert_eq!(ticks(-2.2, 2.2, 4), vec![-2.0, 0.0, 2.0]);
        let t = ticks(0.0, 0.5, 5);
        assert_eq!(t.len(), 6);
        for (k, v) in t.iter().enumerate() {
            assert!((v - 0.1 * k as f64).abs() < 1e-12, "{t:?}");
        }
        assert!(ticks(1.0, 1.0, 5).is_empty());
        assert!(ticks(f64::NAN, 1.0, 5).is_empty());
    }

    #[test]
    fn round_factors() {
        assert_eq!(round_factor(0.3), 1.0);
        assert_eq!(round_factor(3.7), 2.0);
        assert_eq!(round_factor(12.0), 10.0);
        assert_eq!(round_factor(60.0), 50.0);
    }

    #[test]
    fn log_frame_maps_decades_evenly() {
        let f = Frame::log(300.0, 200.0, (0.0, 1.0), (1e-3, 1e1));
        let a = f.py(1e-3) - f.py(1e-2);
        let b = f.py(1.0) - f.py(1e1);
        assert!((a - b).abs() < 1e-9);
        // Below the floor is drawn at the floor, never off the plot.
        assert_eq!(f.py(1e-20), f.py(1e-3));
    }
}
