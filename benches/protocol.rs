//! Protocol codec budget (DESIGN.md §6): decode ≥ 1 M telemetry frames/s on one core.
//! Run: `cargo bench --bench protocol`; criterion prints frames/s as "elem/s".

use std::hint::black_box;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use wirecal::link::protocol::{Address, Decoder, Faults, Frame, Message, Mode, Telemetry};

/// Telemetry as a winch streams it: a slowly moving cable under impedance control.
fn telemetry(i: u64) -> Frame {
    Frame {
        dst: Address::HOST,
        src: Address(1 + (i % 8) as u8),
        seq: i as u16,
        body: Message::Telemetry(Telemetry {
            time_us: 10_000_000 + 2_000 * i,
            length: 2.5 + 1.234_567e-5 * i as f64,
            speed: 0.006_172_835 * (i as f64 * 0.01).sin(),
            tension: Some(350.0 + 0.125 * (i % 400) as f64),
            mode: Mode::Impedance,
            faults: Faults::NONE,
        }),
    }
}

const FRAMES: u64 = 1000;

fn protocol(c: &mut Criterion) {
    let frames: Vec<Frame> = (0..FRAMES).map(telemetry).collect();
    let mut stream = Vec::new();
    for f in &frames {
        f.encode(&mut stream).unwrap();
    }
    eprintln!(
        "telemetry frames of {} bytes on average",
        stream.len() as u64 / FRAMES
    );
    let mut group = c.benchmark_group("protocol");
    group.throughput(Throughput::Elements(FRAMES));

    // Serial reads deliver a few hundred bytes at a time; feed in such pieces.
    group.bench_function("decode telemetry, 256-byte reads", |b| {
        let mut decoder = Decoder::new();
        b.iter(|| {
            let mut n = 0u32;
            for chunk in black_box(&stream).chunks(256) {
                decoder.feed(chunk);
                while let Some(r) = decoder.next_frame() {
                    n += r.is_ok() as u32;
                }
            }
            n
        })
    });

    group.bench_function("decode telemetry, one line at a time", |b| {
        let lines: Vec<&[u8]> = stream.split_inclusive(|&c| c == b'\n').collect();
        let mut decoder = Decoder::new();
        b.iter(|| {
            let mut n = 0u32;
            for line in black_box(&lines) {
                decoder.feed(line);
                while let Some(r) = decoder.next_frame() {
                    n += r.is_ok() as u32;
                }
            }
            n
        })
    });

    group.bench_function("encode telemetry", |b| {
        let mut out = Vec::with_capacity(stream.len());
        b.iter(|| {
            out.clear();
            for f in black_box(&frames) {
                f.encode(&mut out).unwrap();
            }
            out.len()
        })
    });
    group.finish();
}

criterion_group!(benches, protocol);
criterion_main!(benches);
