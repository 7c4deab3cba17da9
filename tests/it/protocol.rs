//! The link protocol codec: every message round-trips, the checksum is CRC-16/XMODEM, and the
//! decoder recovers the frames inside noise, counts what it drops and never panics.

use crate::common::{Rng, repo_path};
use wirecal::link::protocol::{
    Address, Decoder, EncodeError, Faults, Frame, FrameError, LinkCounters, MAX_FRAME_LEN,
    MAX_HOST_FRAME_LEN, MAX_TOKEN_LEN, Malformed, Message, Mode, NakCode, PoseReading, SensorInfo,
    Telemetry, Token, WinchInfo, checksum, keys,
};
use wirecal::sim::{Scenario, SimRig};

fn token(text: &str) -> Token {
    Token::new(text).unwrap()
}

fn frame(seq: u16, body: Message) -> Frame {
    Frame {
        dst: Address::HOST,
        src: Address(3),
        seq,
        body,
    }
}

fn telemetry(i: u64) -> Message {
    Message::Telemetry(Telemetry {
        time_us: 1_000_000 + 4_000 * i,
        length: 2.5 + 1e-4 * i as f64,
        speed: -0.0125,
        tension: Some(350.25 + i as f64 * 0.5),
        mode: Mode::Impedance,
        faults: Faults::NONE,
    })
}

/// One of every message type, with awkward numbers where there are numbers.
fn every_message() -> Vec<Message> {
    let mut all = vec![
        Message::Hello { protocol: 1 },
        Message::WinchInfo(WinchInfo {
            protocol: 1,
            firmware: token("wc-2.3.1+g1a2b3c"),
            serial: token("SN-000417"),
            drum_radius: 0.0625,
            speed_max: 2.0,
            tension_min: 20.0,
            tension_max: 5000.0,
            tension_sensor: true,
            rate_max: Some(1000),
        }),
        Message::WinchInfo(WinchInfo {
            protocol: 1,
            firmware: token("wc-2.2"),
            serial: token("SN-000001"),
            drum_radius: 0.05,
            speed_max: 1.0,
            tension_min: 10.0,
            tension_max: 800.0,
            tension_sensor: false,
            rate_max: None,
        }),
        Message::SensorInfo(SensorInfo {
            protocol: 1,
            firmware: token("lt-1.0"),
            serial: token("LT#9"),
            rate_max: 500,
        }),
        Message::Idle,
        Message::Hold,
        Message::Impedance {
            stiffness: 150.0,
            damping: 12.5,
            pretension: 40.0,
        },
        Message::Tension { setpoint: 123.456 },
        Message::Velocity { speed: -0.1 },
        Message::Position {
            length: std::f64::consts::PI,
        },
        Message::Rate { hz: 250 },
        Message::Rate { hz: 0 },
        Message::Poll,
        Message::Heartbeat,
        Message::Estop,
        Message::ClearFaults {
            mask: Faults::ESTOP | Faults::WATCHDOG,
        },
        Message::ClearFaults { mask: Faults::ALL },
        Message::Get {
            key: token(keys::ENCODER_OFFSET),
        },
        Message::Set {
            key: token(keys::ANCHOR_Z),
            value: 25.000000000000004,
        },
        Message::SetWord {
            key: token(keys::ROBOT_NAME),
            word: Some(token("lab-8x4m")),
        },
        Message::SetWord {
            key: token(keys::WIRE_NAME),
            word: None,
        },
        Message::Word {
            key: token(keys::WIRE_NAME),
            word: Some(token("w3")),
        },
        Message::Word {
            key: token(keys::ROBOT_NAME),
            word: None,
        },
        Message::Save,
        Message::Value {
            key: token(keys::WATCHDOG_TIMEOUT),
            value: 0.25,
        },
        Message::Ack,
        Message::Nak {
            code: NakCode::Other(200),
        },
        Message::Telemetry(Telemetry {
            time_us: u64::MAX,
            length: -1e-7,
            speed: 0.0,
            tension: None,
            mode: Mode::Hold,
            faults: Faults::WATCHDOG | Faults::SLACK,
        }),
        Message::Pose(PoseReading {
            time_us: 17,
            pose: [0.3, -0.2, 1.2, 0.05, -0.02, 0.1],
            sigma: [1e-4, 1e-4, 2e-4, 1e-3, 1e-3, 5e-3],
        }),
    ];
    all.extend(NakCode::KNOWN.map(|code| Message::Nak { code }));
    all.extend(Mode::ALL.map(|mode| {
        let Message::Telemetry(t) = telemetry(1) else {
            unreachable!()
        };
        Message::Telemetry(Telemetry { mode, ..t })
    }));
    all
}

fn decode_all(decoder: &mut Decoder) -> Vec<Result<Frame, FrameError>> {
    std::iter::from_fn(|| decoder.next_frame()).collect()
}

fn frames_only(decoder: &mut Decoder) -> Vec<Frame> {
    decode_all(decoder)
        .into_iter()
        .filter_map(Result::ok)
        .collect()
}

fn line(frame: &Frame) -> Vec<u8> {
    let mut out = Vec::new();
    frame.encode(&mut out).unwrap();
    out
}

#[test]
fn crc_is_xmodem() {
    assert_eq!(checksum(b"123456789"), 0x31C3);
    assert_eq!(checksum(b""), 0);
}

#[test]
fn manual_example_frame_is_what_the_encoder_writes() {
    // The worked example of wirecal-protocol(7): keep them in step.
    let tlm = Frame {
        dst: Address::HOST,
        src: Address(3),
        seq: 812,
        body: Message::Telemetry(Telemetry {
            time_us: 5_123_456,
            length: 2.5,
            speed: -0.0125,
            tension: Some(350.5),
            mode: Mode::Impedance,
            faults: Faults::NONE,
        }),
    };
    let text = tlm.to_line().unwrap();
    let body = "$0,3,812,TLM,5123456,2.5,-0.0125,350.5,IMP,0";
    assert_eq!(text, format!("{body}*{:04X}\n", checksum(body.as_bytes())));
    assert_eq!(text, "$0,3,812,TLM,5123456,2.5,-0.0125,350.5,IMP,0*6756\n");
    let manual = std::fs::read_to_string(
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("man/wirecal-protocol.7"),
    )
    .unwrap();
    assert!(
        manual.contains("*6756"),
        "the manual's worked example is stale"
    );
}

#[test]
fn every_message_round_trips() {
    for (i, body) in every_message().into_iter().enumerate() {
        let sent = Frame {
            dst: Address(i as u8 + 1),
            src: Address::HOST,
            seq: 65_535 - i as u16,
            body,
        };
        let bytes = line(&sent);
        assert!(bytes.ends_with(b"\n") && bytes.is_ascii());
        let mut decoder = Decoder::new();
        decoder.feed(&bytes);
        let got = decode_all(&mut decoder);
        assert_eq!(
            got,
            vec![Ok(sent)],
            "{}",
            String::from_utf8_lossy(&bytes).trim_end()
        );
        // The same line with a CRLF ending, and decoded without the decoder.
        let mut crlf = bytes.clone();
        crlf.insert(crlf.len() - 1, b'\r');
        decoder.feed(&crlf);
        assert_eq!(decode_all(&mut decoder), vec![Ok(sent)]);
        assert_eq!(Frame::decode(&bytes[..bytes.len() - 1]), Ok(sent));
    }
}

#[test]
fn message_words_are_distinct() {
    let mut words: Vec<_> = every_message().iter().map(Message::mnemonic).collect();
    words.sort();
    words.dedup();
    // 22 message types; mode words double as command words by design.
    assert_eq!(words.len(), 22);
}

#[test]
fn random_numbers_round_trip_bit_for_bit() {
    let mut rng = Rng::new(7);
    let mut decoder = Decoder::new();
    for _ in 0..20_000 {
        let v = loop {
            let v = f64::from_bits(rng.next_u64());
            if v.is_finite() {
                break v;
            }
        };
        let sent = frame(1, Message::Position { length: v });
        let bytes = line(&sent);
        assert!(bytes.len() <= MAX_HOST_FRAME_LEN);
        decoder.feed(&bytes);
        match decoder.next_frame() {
            Some(Ok(Frame {
                body: Message::Position { length },
                ..
            })) => assert_eq!(length.to_bits(), v.to_bits(), "{v:e}"),
            other => panic!("{v:e}: {other:?}"),
        }
    }
}

#[test]
fn host_frames_fit_a_small_receive_buffer() {
    let long_key = token(&"k".repeat(MAX_TOKEN_LEN));
    let wide = -1.2345678901234567e-300;
    for body in [
        Message::Impedance {
            stiffness: wide,
            damping: wide,
            pretension: wide,
        },
        Message::Set {
            key: long_key,
            value: wide,
        },
        Message::Get { key: long_key },
        Message::ClearFaults {
            mask: Faults(0xFFFF),
        },
        Message::Hello { protocol: u16::MAX },
    ] {
        let sent = Frame {
            dst: Address::BROADCAST,
            src: Address(255),
            seq: u16::MAX,
            body,
        };
        let bytes = line(&sent);
        assert!(
            bytes.len() - 1 <= MAX_HOST_FRAME_LEN,
            "{} bytes",
            bytes.len()
        );
    }
}

#[test]
fn non_finite_numbers_are_not_encoded() {
    let mut out = b"kept".to_vec();
    let bad = frame(
        1,
        Message::Impedance {
            stiffness: 1.0,
            damping: f64::NAN,
            pretension: 1.0,
        },
    );
    assert_eq!(
        bad.encode(&mut out),
        Err(EncodeError::NotFinite {
            message: "IMP",
            field: "damping"
        })
    );
    assert_eq!(out, b"kept");
}

#[test]
fn tokens_refuse_delimiters_and_length() {
    assert!(Token::new("").is_err());
    assert!(Token::new("a,b").is_err());
    assert!(Token::new("a*b").is_err());
    assert!(Token::new("a$b").is_err());
    assert!(Token::new("a b").is_err());
    assert!(Token::new("ü").is_err());
    assert!(Token::new(&"x".repeat(MAX_TOKEN_LEN + 1)).is_err());
    assert_eq!(token("fw-1.2").as_str(), "fw-1.2");
    for key in keys::ALL {
        assert_eq!(token(key).as_str(), key);
    }
}

#[test]
fn frames_split_at_every_boundary_are_decoded() {
    let sent: Vec<Frame> = every_message()
        .into_iter()
        .enumerate()
        .map(|(i, m)| frame(i as u16, m))
        .collect();
    let stream: Vec<u8> = sent.iter().flat_map(line).collect();
    for piece in [1, 2, 3, 7, 64, 1000] {
        let mut decoder = Decoder::new();
        let mut got = Vec::new();
        for chunk in stream.chunks(piece) {
            decoder.feed(chunk);
            got.extend(frames_only(&mut decoder));
        }
        assert_eq!(got, sent, "pieces of {piece}");
        assert_eq!(decoder.buffered(), 0);
        let c = decoder.counters();
        assert_eq!(c.bytes_accepted, stream.len() as u64);
        assert_eq!(c.bytes_dropped, 0);
    }
    // And one split after every byte position.
    for cut in 0..stream.len() {
        let mut decoder = Decoder::new();
        decoder.feed(&stream[..cut]);
        let mut got = frames_only(&mut decoder);
        decoder.feed(&stream[cut..]);
        got.extend(frames_only(&mut decoder));
        assert_eq!(got.len(), sent.len(), "cut at {cut}");
    }
}

#[test]
fn noise_before_a_frame_on_its_line_is_skipped() {
    let sent = frame(9, telemetry(3));
    let mut stream = b"\x00\xff garbage $$ *1234 \r".to_vec();
    stream.extend(line(&sent));
    let mut decoder = Decoder::new();
    decoder.feed(&stream);
    assert_eq!(decode_all(&mut decoder), vec![Ok(sent)]);
    assert_eq!(decoder.counters().bytes_dropped, 21);
}

#[test]
fn bad_checksums_are_counted_and_skipped() {
    let a = frame(1, telemetry(1));
    let b = frame(2, telemetry(2));
    let c = frame(3, telemetry(3));
    let mut corrupted = line(&b);
    corrupted[12] ^= 0x01; // a digit of the time field
    let stream = [line(&a), corrupted.clone(), line(&c)].concat();
    let mut decoder = Decoder::new();
    decoder.feed(&stream);
    let got = decode_all(&mut decoder);
    assert_eq!(got.len(), 3);
    assert_eq!(got[0], Ok(a));
    assert!(matches!(got[1], Err(FrameError::Checksum { .. })));
    assert_eq!(got[2], Ok(c));
    let counters = decoder.counters();
    assert_eq!(counters.frames_ok, 2);
    assert_eq!(counters.checksum_errors, 1);
    assert_eq!(counters.bytes_dropped, corrupted.len() as u64);
}

#[test]
fn frames_that_check_but_do_not_parse_are_malformed() {
    let cases: [(&str, Malformed); 9] = [
        ("$0,3,1,FOO", Malformed::UnknownMessage),
        ("$0,3,1,TEN", Malformed::MissingField),
        ("$0,3,1,TEN,1,2", Malformed::ExtraField),
        ("$0,3,1,TEN,nan", Malformed::NotFinite),
        ("$0,3,1,TEN,1.2.3", Malformed::Number),
        ("$256,3,1,ACK", Malformed::Address),
        ("$0,3,65536,ACK", Malformed::Sequence),
        ("$0,3,1,TLM,1,2,3,4,SPIN,0", Malformed::Word),
        ("$0,3,1,CLR,12345", Malformed::Number),
    ];
    let mut decoder = Decoder::new();
    for (body, why) in cases {
        let text = format!("{body}*{:04X}\n", checksum(body.as_bytes()));
        decoder.feed(text.as_bytes());
        assert_eq!(
            decode_all(&mut decoder),
            vec![Err(FrameError::Malformed(why))],
            "{body}"
        );
    }
    decoder.feed(b"$0,3,1,ACK\n$0,3,1,ACK*zzzz\n");
    assert_eq!(
        decode_all(&mut decoder),
        vec![Err(Malformed::NoChecksum.into()); 2]
    );
    assert_eq!(decoder.counters().malformed, cases.len() as u64 + 2);
}

#[test]
fn over_long_lines_are_dropped_with_bounded_memory() {
    let good = frame(5, telemetry(5));
    let mut decoder = Decoder::new();
    // A frame-like line far longer than any frame, fed a little at a time.
    decoder.feed(b"$0,3,1,TLM,");
    for _ in 0..10_000 {
        decoder.feed(b"1234567890");
        assert!(decode_all(&mut decoder).iter().all(|r| r.is_err()));
        assert!(decoder.buffered() <= MAX_FRAME_LEN + 1 + 10);
    }
    decoder.feed(b"*0000\n");
    decoder.feed(&line(&good));
    assert_eq!(decode_all(&mut decoder), vec![Ok(good)]);
    let c = decoder.counters();
    assert_eq!(c.too_long, 1);
    assert_eq!(c.frames_ok, 1);
    assert_eq!(c.bytes_dropped, 11 + 100_000 + 6);

    // The same line arriving in one piece, newline included.
    let mut long = b"$0,3,1,TLM,".to_vec();
    long.extend(std::iter::repeat_n(b'7', MAX_FRAME_LEN));
    long.extend(b"*0000\n");
    decoder.feed(&long);
    assert_eq!(decode_all(&mut decoder), vec![Err(FrameError::TooLong)]);
    assert_eq!(decoder.counters().too_long, 2);

    // Noise without newlines is dropped as it comes, and a frame after it still decodes.
    let mut noise_then_frame = vec![b'x'; 5 * MAX_FRAME_LEN];
    noise_then_frame.extend(line(&good));
    for chunk in noise_then_frame.chunks(97) {
        decoder.feed(chunk);
        for r in decode_all(&mut decoder) {
            assert_eq!(r, Ok(good));
        }
        assert!(decoder.buffered() <= MAX_FRAME_LEN + 1 + 97);
    }
    assert_eq!(decoder.counters().too_long, 2, "noise is not a long frame");
    assert_eq!(decoder.counters().frames_ok, 2);
}

/// Noise of every kind: random bytes, with the protocol's own delimiters made common.
fn noise(rng: &mut Rng, len: usize) -> Vec<u8> {
    (0..len)
        .map(|_| match rng.next_u64() % 10 {
            0 => b'\n',
            1 => b'$',
            2 => b'*',
            3 => b',',
            4 => b'\r',
            _ => rng.next_u64() as u8,
        })
        .collect()
}

fn random_frame(rng: &mut Rng, seq: u16) -> Frame {
    let all = every_message();
    let body = all[(rng.next_u64() % all.len() as u64) as usize];
    Frame {
        dst: Address(rng.next_u64() as u8),
        src: Address(rng.next_u64() as u8),
        seq,
        body,
    }
}

#[test]
fn frames_inside_noise_are_recovered_and_nothing_panics() {
    let mut rng = Rng::new(0x5EED);
    for case in 0..400 {
        let mut stream = Vec::new();
        let mut sent = Vec::new();
        for i in 0..20 {
            // Half the time the noise shares the frame's line: the `$` resync must cope.
            let len = (rng.next_u64() % 64) as usize;
            stream.extend(noise(&mut rng, len));
            if rng.next_u64().is_multiple_of(2) {
                stream.push(b'\n');
            }
            let f = random_frame(&mut rng, i);
            stream.extend(line(&f));
            sent.push(f);
        }
        stream.extend(noise(&mut rng, 100));

        let mut decoder = Decoder::new();
        let mut got = Vec::new();
        let mut at = 0;
        while at < stream.len() {
            let piece = 1 + (rng.next_u64() % 80) as usize;
            let end = (at + piece).min(stream.len());
            decoder.feed(&stream[at..end]);
            got.extend(frames_only(&mut decoder));
            at = end;
        }
        // Noise may by chance hold a `$…*` line of its own, but not one with a good checksum
        // and a valid body, at these odds: every sent frame comes out, in order, alone.
        assert_eq!(got, sent, "case {case}");
        let c = decoder.counters();
        assert_eq!(
            c.bytes_accepted + c.bytes_dropped + decoder.buffered() as u64,
            stream.len() as u64,
            "case {case}: every byte is accounted for"
        );
    }
}

#[test]
fn pure_noise_never_panics_and_is_accounted_for() {
    let mut rng = Rng::new(42);
    for case in 0..300usize {
        let len = (rng.next_u64() % 4096) as usize;
        let bytes: Vec<u8> = if case.is_multiple_of(2) {
            noise(&mut rng, len)
        } else {
            (0..len).map(|_| rng.next_u64() as u8).collect()
        };
        let mut decoder = Decoder::new();
        for chunk in bytes.chunks(1 + case % 300) {
            decoder.feed(chunk);
            let _ = decode_all(&mut decoder);
            assert!(decoder.buffered() <= MAX_FRAME_LEN + 1 + 300);
        }
        let c: LinkCounters = decoder.counters();
        assert_eq!(
            c.bytes_accepted + c.bytes_dropped + decoder.buffered() as u64,
            bytes.len() as u64
        );
    }
}

#[test]
fn mutated_frames_never_panic() {
    // Flip, insert and delete bytes in valid frames: near-misses exercise the field parsers
    // far more than uniform noise does.
    let mut rng = Rng::new(99);
    let lines: Vec<Vec<u8>> = every_message()
        .into_iter()
        .map(|m| line(&frame(1, m)))
        .collect();
    let mut decoder = Decoder::new();
    for _ in 0..50_000 {
        let mut bytes = lines[(rng.next_u64() % lines.len() as u64) as usize].clone();
        for _ in 0..1 + rng.next_u64() % 3 {
            let at = (rng.next_u64() % bytes.len() as u64) as usize;
            match rng.next_u64() % 3 {
                0 => bytes[at] = rng.next_u64() as u8,
                1 => bytes.insert(at, rng.next_u64() as u8),
                _ => {
                    bytes.remove(at);
                }
            }
            if bytes.is_empty() {
                break;
            }
        }
        // Decode the mutated line with a checksum made to match, so the body parser runs.
        if let Some(star) = bytes.iter().rposition(|&b| b == b'*') {
            let crc = checksum(&bytes[..star]);
            bytes.truncate(star);
            bytes.extend(format!("*{crc:04X}\n").bytes());
        }
        let _ = Frame::decode(&bytes);
        decoder.feed(&bytes);
        let _ = decode_all(&mut decoder);
    }
    assert!(decoder.counters().malformed > 0);
}

fn manual() -> String {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("man/wirecal-protocol.7");
    // roff writes a minus as `\-` and a backslash as `\e`.
    std::fs::read_to_string(path)
        .unwrap()
        .replace("\\-", "-")
        .replace("\\e", "\\")
}

#[test]
fn every_example_frame_in_the_manual_decodes() {
    let manual = manual();
    let examples: Vec<&str> = manual
        .lines()
        .filter(|l| l.starts_with('$') && l.contains('*'))
        .collect();
    assert!(examples.len() >= 25, "{} examples", examples.len());
    let mut seen = Vec::new();
    for example in examples {
        let frame = Frame::decode(example.as_bytes())
            .unwrap_or_else(|e| panic!("manual example `{example}`: {e}"));
        // The manual's examples are written the way the host writes them.
        assert_eq!(frame.to_line().unwrap(), format!("{example}\n"));
        seen.push(frame.body.mnemonic());
    }
    for body in every_message() {
        assert!(
            seen.contains(&body.mnemonic()),
            "the manual has no example of {}",
            body.mnemonic()
        );
    }
}

#[test]
fn the_manual_lists_every_key_code_and_fault() {
    let manual = manual();
    for key in keys::ALL {
        assert!(
            manual.lines().any(|l| l.starts_with(&format!("{key}\t"))),
            "parameter {key} missing from the manual's table"
        );
    }
    for code in NakCode::KNOWN {
        assert!(
            manual
                .lines()
                .any(|l| l.starts_with(&format!("{}\t", code.code()))),
            "NAK code {} missing",
            code.code()
        );
    }
    for bit in 0..11 {
        let mask = format!("{:X}", 1u16 << bit);
        assert!(
            manual
                .lines()
                .any(|l| l.starts_with(&format!("{bit}\t{mask}\t"))),
            "fault bit {bit} missing"
        );
    }
    assert_eq!(Faults::ALL, Faults(0x7FF));
}

#[test]
fn answers_echo_the_request_and_broadcasts_get_none() {
    let get = Frame::request(
        Address(3),
        41,
        Message::Get {
            key: token(keys::DRUM_RADIUS),
        },
    );
    let value = Message::Value {
        key: token(keys::DRUM_RADIUS),
        value: 0.0625,
    };
    assert_eq!(
        get.reply(value),
        Some(Frame {
            dst: Address::HOST,
            src: Address(3),
            seq: 41,
            body: value,
        })
    );
    let estop = Frame::request(Address::BROADCAST, 42, Message::Estop);
    assert_eq!(estop.reply(Message::Ack), None);
}

#[test]
fn lower_case_checksum_digits_are_accepted() {
    let body = "$0,3,41,ACK";
    let text = format!("{body}*{:04x}", checksum(body.as_bytes()));
    assert!(text.bytes().any(|b| b.is_ascii_lowercase()));
    assert_eq!(
        Frame::decode(text.as_bytes()).map(|f| f.body),
        Ok(Message::Ack)
    );
}

// ---------------------------------------------------------------------------------------------
// The simulated nodes answer what the page says
// ---------------------------------------------------------------------------------------------

fn lab_rig() -> SimRig {
    SimRig::new(&Scenario::load(&repo_path("fixtures/sim/lab-moved.yaml")).unwrap())
}

/// A line with a good checksum around any body text, e.g. `$3,0,7,FOO`.
fn checked(body: &str) -> Vec<u8> {
    format!("{body}*{:04X}\n", checksum(body.as_bytes())).into_bytes()
}

/// What the rig answers to these bytes.
fn answers(rig: &mut SimRig, bytes: &[u8]) -> Vec<Frame> {
    rig.receive(bytes);
    rig.step(0.001);
    let mut d = Decoder::new();
    d.feed(&rig.take_output());
    std::iter::from_fn(|| d.next_frame())
        .filter_map(Result::ok)
        .collect()
}

fn nak(seq: u16, src: u8, code: u8) -> Frame {
    Frame {
        dst: Address::HOST,
        src: Address(src),
        seq,
        body: Message::Nak {
            code: NakCode::from_code(code),
        },
    }
}

#[test]
fn the_simulated_node_naks_what_it_cannot_read() {
    let long_word = "k".repeat(MAX_TOKEN_LEN + 1);
    let cases: Vec<(String, u8)> = vec![
        ("$3,0,7,FOO".into(), 1),
        ("$3,0,7,TEN".into(), 2),
        ("$3,0,7,TEN,1,2".into(), 2),
        ("$3,0,7,IDLE,1".into(), 2),
        ("$3,0,7,TEN,abc".into(), 2),
        ("$3,0,7,TEN,nan".into(), 2),
        ("$3,0,7,SET,anchor.x,nan".into(), 2),
        (format!("$3,0,7,GET,{long_word}"), 2),
        (format!("$3,0,7,SET,{long_word},1"), 2),
        ("$3,0,7,RATE,-5".into(), 2),
        ("$3,0,7,CLR,12345".into(), 2),
        // Integers are 16 bits wide where the page says so; wider is out of range.
        ("$3,0,7,RATE,65536".into(), 3),
        ("$3,0,7,RATE,70000".into(), 3),
        ("$3,0,7,HELLO,99999999999999999999999".into(), 3),
        // The pose sensor (address 100) answers the same way.
        ("$100,0,7,FOO".into(), 1),
        ("$100,0,7,RATE,x".into(), 2),
    ];
    for (body, code) in cases {
        let mut rig = lab_rig();
        let dst: u8 = body[1..].split(',').next().unwrap().parse().unwrap();
        assert_eq!(
            answers(&mut rig, &checked(&body)),
            vec![nak(7, dst, code)],
            "{body}"
        );
    }
    // Broadcast, another node's address, a bad checksum or a sender other than the host:
    // no answer.
    let mut rig = lab_rig();
    for body in ["$255,0,7,FOO", "$77,0,7,FOO", "$3,5,7,FOO"] {
        assert_eq!(answers(&mut rig, &checked(body)), vec![], "{body}");
    }
    assert_eq!(answers(&mut rig, b"$3,0,7,FOO*0000\n"), vec![]);
}

#[test]
fn the_simulated_winch_validates_what_is_set() {
    let set = |rig: &mut SimRig, seq: u16, key: &str, value: f64| {
        answers(
            rig,
            &line(&Frame::request(
                Address(1),
                seq,
                Message::Set {
                    key: token(key),
                    value,
                },
            )),
        )
        .into_iter()
        .map(|f| f.body)
        .collect::<Vec<_>>()
    };
    let out_of_range = vec![Message::Nak {
        code: NakCode::OutOfRange,
    }];
    let mut rig = lab_rig();
    let tension_max = rig.saved_parameter(0, keys::TENSION_MAX).unwrap();
    let tension_min = rig.saved_parameter(0, keys::TENSION_MIN).unwrap();
    for (key, value) in [
        (keys::PULLEY_RADIUS, -1.0),
        (keys::TENSION_MIN, tension_max + 1.0),
        (keys::TENSION_MAX, tension_min - 1.0),
        (keys::TENSION_MIN, -1.0),
        (keys::WATCHDOG_TIMEOUT, 1e308),
        (keys::WATCHDOG_TIMEOUT, 0.01),
        (keys::AXIS_X, 1.5),
        (keys::ANCHOR_X, 1e300),
        (keys::ADDRESS, 300.0),
    ] {
        assert_eq!(set(&mut rig, 1, key, value), out_of_range, "{key} {value}");
    }
    // An axis component that would leave no axis: zero the others, then x.
    let mut rig = lab_rig();
    let ax = rig.saved_parameter(0, keys::AXIS_X).unwrap();
    let ay = rig.saved_parameter(0, keys::AXIS_Y).unwrap();
    let az = rig.saved_parameter(0, keys::AXIS_Z).unwrap();
    // Set the axis to x alone, the larger component first, so it is never degenerate.
    assert_eq!(
        set(&mut rig, 2, keys::AXIS_X, 1.0),
        vec![Message::Ack],
        "{ax}"
    );
    assert_eq!(
        set(&mut rig, 3, keys::AXIS_Y, 0.0),
        vec![Message::Ack],
        "{ay}"
    );
    assert_eq!(
        set(&mut rig, 4, keys::AXIS_Z, 0.0),
        vec![Message::Ack],
        "{az}"
    );
    assert_eq!(set(&mut rig, 5, keys::AXIS_X, 0.0), out_of_range);
    // SAVE refuses an axis that is not a unit vector.
    assert_eq!(set(&mut rig, 6, keys::AXIS_Y, 0.6), vec![Message::Ack]);
    let save = answers(
        &mut rig,
        &line(&Frame::request(Address(1), 7, Message::Save)),
    );
    assert_eq!(
        save.into_iter().map(|f| f.body).collect::<Vec<_>>(),
        out_of_range
    );
    assert_eq!(set(&mut rig, 8, keys::AXIS_X, 0.8), vec![Message::Ack]);
    let save = answers(
        &mut rig,
        &line(&Frame::request(Address(1), 9, Message::Save)),
    );
    assert_eq!(
        save.into_iter().map(|f| f.body).collect::<Vec<_>>(),
        vec![Message::Ack]
    );
    // Nothing refused was stored.
    assert_eq!(rig.saved_parameter(0, keys::WATCHDOG_TIMEOUT), Some(0.25));
    assert_eq!(rig.saved_parameter(0, keys::TENSION_MIN), Some(tension_min));
}

#[test]
fn the_simulated_winch_keeps_its_robot_and_wire_names_and_reports_its_rate() {
    let mut rig = lab_rig();
    let get = |rig: &mut SimRig, key: &str| {
        answers(
            rig,
            &line(&Frame::request(
                Address(2),
                1,
                Message::Get { key: token(key) },
            )),
        )
        .into_iter()
        .map(|f| f.body)
        .collect::<Vec<_>>()
    };
    assert_eq!(
        get(&mut rig, keys::ROBOT_NAME),
        vec![Message::Word {
            key: token(keys::ROBOT_NAME),
            word: Some(token("lab-8x4m")),
        }]
    );
    assert_eq!(
        get(&mut rig, keys::WIRE_NAME),
        vec![Message::Word {
            key: token(keys::WIRE_NAME),
            word: Some(token("w2")),
        }]
    );
    let set = Message::SetWord {
        key: token(keys::ROBOT_NAME),
        word: Some(token("crane-7")),
    };
    assert_eq!(
        answers(&mut rig, &line(&Frame::request(Address(2), 2, set)))[0].body,
        Message::Ack
    );
    assert_eq!(
        rig.saved_word(1, keys::ROBOT_NAME),
        Some(Some("lab-8x4m".into()))
    );
    answers(
        &mut rig,
        &line(&Frame::request(Address(2), 3, Message::Save)),
    );
    assert_eq!(
        rig.saved_word(1, keys::ROBOT_NAME),
        Some(Some("crane-7".into()))
    );
    let hello = answers(
        &mut rig,
        &line(&Frame::request(
            Address(2),
            4,
            Message::Hello { protocol: 1 },
        )),
    );
    let Message::WinchInfo(info) = hello[0].body else {
        panic!("{hello:?}")
    };
    assert_eq!(info.rate_max, Some(1000));
    let rate = |rig: &mut SimRig, hz| {
        answers(
            rig,
            &line(&Frame::request(Address(2), 5, Message::Rate { hz })),
        )[0]
        .body
    };
    assert_eq!(rate(&mut rig, 1000), Message::Ack);
    assert_eq!(
        rate(&mut rig, 1001),
        Message::Nak {
            code: NakCode::OutOfRange
        }
    );
}

#[test]
fn integers_wider_than_their_field_are_out_of_range_not_malformed_numbers() {
    let decode = |body: &str| Frame::decode(&checked(body)[..checked(body).len() - 1]);
    assert_eq!(
        decode("$0,3,1,RATE,65536"),
        Err(FrameError::Malformed(Malformed::OutOfRange))
    );
    assert_eq!(
        decode("$0,3,1,RATE,-1"),
        Err(FrameError::Malformed(Malformed::Number))
    );
    assert_eq!(
        decode("$0,3,1,NAK,256"),
        Err(FrameError::Malformed(Malformed::OutOfRange))
    );
}
