//! The bridge's per-message cost on the control path: decode a `LowState_` (CRC checked, as a
//! receiver does) and encode a `LowCmd_` with its CRC into a reused buffer (as a sender does).
//! Budget: 5 µs each.
//!
//! Run with `cargo bench -p stageact-robot --bench codec`.

use std::hint::black_box;

use criterion::{Criterion, criterion_group, criterion_main};
use stageact_robot::{LowCmd, LowState, Message};

const LOW_STATE: &[u8] = include_bytes!("../tests/vectors/lowstate.cdr");
const LOW_CMD: &[u8] = include_bytes!("../tests/vectors/lowcmd.cdr");

fn bridge(c: &mut Criterion) {
    c.bench_function("decode LowState_ (crc checked)", |b| {
        b.iter(|| LowState::decode_checked(black_box(LOW_STATE)).map(|s| s.tick))
    });
    c.bench_function("decode LowState_ (no crc)", |b| {
        b.iter(|| LowState::decode(black_box(LOW_STATE)).map(|s| s.tick))
    });

    let Ok(cmd) = LowCmd::decode(LOW_CMD) else { panic!("the LowCmd_ vector decodes") };
    let mut buf = Vec::with_capacity(LOW_CMD.len());
    c.bench_function("encode LowCmd_ + crc", |b| {
        b.iter(|| {
            buf.clear();
            black_box(&cmd).encode_with_crc(&mut buf);
            black_box(buf.len())
        })
    });
    c.bench_function("crc LowCmd_", |b| b.iter(|| black_box(&cmd).compute_crc()));
}

criterion_group!(benches, bridge);
criterion_main!(benches);
