//! The codec: numbers, frames and the streaming decoder.

use super::frame_decode::{parse_decimal, parse_hex, parse_real};
use super::message::push_real;

#[test]
fn reals_keep_their_bits_and_stay_short() {
    for v in [
        0.0,
        -0.0,
        1.0,
        -2.5,
        0.1,
        1e-5,
        9.999e-6,
        1e16,
        123456789.125,
        f64::MIN_POSITIVE,
        f64::MAX,
        -f64::MAX,
        5e-324,
    ] {
        let mut out = Vec::new();
        push_real(&mut out, v);
        assert!(out.len() <= 24, "{v}: {}", String::from_utf8_lossy(&out));
        let back = parse_real(&out).unwrap();
        assert_eq!(back.to_bits(), v.to_bits(), "{v}");
    }
}

#[test]
fn printf_style_numbers_are_read() {
    for (text, v) in [
        ("1.500000", 1.5),
        ("1.5e+02", 150.0),
        ("-3E-3", -0.003),
        ("+2", 2.0),
    ] {
        assert_eq!(parse_real(text.as_bytes()), Ok(v));
    }
    for text in ["nan", "inf", "-infinity", "", "1,5", "0x10"] {
        assert!(parse_real(text.as_bytes()).is_err(), "{text}");
    }
}

#[test]
fn integers_are_bounded() {
    assert_eq!(parse_decimal(b"18446744073709551615"), Some(u64::MAX));
    assert_eq!(parse_decimal(b"18446744073709551616"), None);
    assert_eq!(parse_decimal(b"-1"), None);
    assert_eq!(parse_hex(b"ffFF", 4), Some(0xFFFF));
    assert_eq!(parse_hex(b"+FFF", 4), None);
}
