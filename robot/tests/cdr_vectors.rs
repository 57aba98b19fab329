//! The codec against an independent implementation: payloads serialised by Cyclone DDS's Python
//! binding (`tests/vectors/make_vectors.py`, which also computes the CRCs its own way) decode
//! field by field to the values the script set, and re-encode byte for byte. Then property tests:
//! random bytes and mutated valid payloads give a value or a typed error, never a panic.

use std::path::PathBuf;

use proptest::prelude::*;
use stageact_robot::{
    AnyMessage, DecodeError, HandCmd, HandState, ImuState, LowCmd, LowState, Message, MessageType, MotorCmd,
    MotorState, PressSensorState, Request, Response, SportModeState,
};

fn vector(name: &str) -> Vec<u8> {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/vectors").join(name);
    std::fs::read(&path).unwrap_or_else(|e| panic!("read {}: {e}", path.display()))
}

/// Decodes a vector (CRC checked where there is one) and checks that encoding gives it back.
fn decode_and_reencode<T: Message + std::fmt::Debug>(name: &str) -> T {
    let bytes = vector(name);
    let msg = T::decode_checked(&bytes).unwrap_or_else(|e| panic!("{name}: {e}"));
    assert_eq!(msg.to_bytes(), bytes, "{name}: re-encoding differs");
    let mut again = Vec::new();
    msg.encode_with_crc(&mut again);
    assert_eq!(again, bytes, "{name}: encode_with_crc differs");
    msg
}

// The formulas of make_vectors.py, repeated.

fn motor_cmd_hg(k: usize) -> MotorCmd {
    let f = k as f32;
    MotorCmd {
        mode: k as u8 + 1,
        q: 0.25 * f - 4.0,
        dq: 0.125 * f - 0.5,
        tau: 1.5 - 0.25 * f,
        kp: 40.0 + f,
        kd: 0.5 + 0.0625 * f,
        reserve: 0x0100_0000 + k as u32,
    }
}

fn motor_state_hg(k: usize) -> MotorState {
    let f = k as f32;
    let r = 3_000_000 + 4 * k as u32;
    MotorState {
        mode: k as u8 + 1,
        q: 0.5 * f - 3.25,
        dq: 0.25 * f + 0.125,
        ddq: -0.0625 * f - 1.0,
        tau_est: 10.5 - f,
        temperature: [20 + k as i16, -(k as i16 + 1)],
        vol: 24.0 + 0.125 * f,
        sensor: [1000 + k as u32, 2_000_000 + k as u32],
        motorstate: 0x100 * k as u32 + 7,
        reserve: [r + 1, r + 2, r + 3, r + 4],
    }
}

fn imu(scale: f32) -> ImuState {
    ImuState {
        quaternion: [0.5 * scale, -0.5 * scale, 0.25 * scale, -0.75 * scale],
        gyroscope: [0.125 * scale, -1.5 * scale, 2.75 * scale],
        accelerometer: [-9.8125 * scale, 0.0625 * scale, 3.5 * scale],
        rpy: [0.375 * scale, -0.625 * scale, 1.875 * scale],
        temperature: (-12.0 * scale) as i16,
    }
}

fn press_sensor(j: usize) -> PressSensorState {
    PressSensorState {
        pressure: std::array::from_fn(|i| 100.0 * j as f32 + i as f32 + 0.5),
        temperature: std::array::from_fn(|i| 30.0 + j as f32 + 0.25 * i as f32),
        lost: j as u32 + 1,
        reserve: 100 + j as u32,
    }
}

fn check_hand_state(h: &HandState, sensors: usize) {
    assert_eq!(h.motor_state.len(), 7);
    for (k, m) in h.motor_state.iter().enumerate() {
        assert_eq!(*m, motor_state_hg(k + 40), "motor_state[{k}]");
    }
    assert_eq!(h.press_sensor_state.len(), sensors);
    for (j, p) in h.press_sensor_state.iter().enumerate() {
        assert_eq!(*p, press_sensor(j), "press_sensor_state[{j}]");
    }
    assert_eq!(h.imu_state, imu(2.0));
    assert_eq!((h.power_v, h.power_a, h.system_v, h.device_v), (24.5, 1.25, 5.125, 3.375));
    assert_eq!((h.error, h.reserve), ([0xE1, 0xE2], [0xAB, 0xCD]));
}

#[test]
fn low_state_decodes_field_by_field() {
    let s: LowState = decode_and_reencode("lowstate.cdr");
    assert_eq!(s.version, [0x0102_0304, 0xA0B0_C0D0]);
    assert_eq!((s.mode_pr, s.mode_machine, s.tick), (1, 5, 123_456_789));
    assert_eq!(s.imu_state.quaternion, [0.5, -0.5, 0.25, -0.75]);
    assert_eq!(s.imu_state.accelerometer[0], -9.8125);
    assert_eq!(s.imu_state.temperature, -12);
    assert_eq!(s.motor_state[0].mode, 1);
    assert_eq!(s.motor_state[12].q, 2.75);
    assert_eq!(s.motor_state[34].temperature, [54, -35]);
    assert_eq!(s.motor_state[34].reserve[3], 3_000_140);
    for (k, m) in s.motor_state.iter().enumerate() {
        assert_eq!(*m, motor_state_hg(k), "motor_state[{k}]");
    }
    assert_eq!(s.wireless_remote[..4], [3, 10, 17, 24]);
    assert!(s.wireless_remote.iter().enumerate().all(|(i, &b)| b == ((7 * i + 3) % 256) as u8));
    assert_eq!(s.reserve, [0xDEAD_BEEF, 1, 0xFFFF_FFFF, 0x8000_0000]);
    // Cyclone DDS's script computed the CRC with its own C-layout packing.
    assert_eq!(s.crc, s.compute_crc());
    assert_eq!(s.crc, 0xC17E_98C0);
}

#[test]
fn big_endian_payloads_decode_to_the_same_values() {
    let le = LowState::decode_checked(&vector("lowstate.cdr")).unwrap();
    let be_bytes = vector("lowstate_be.cdr");
    assert_eq!(&be_bytes[..4], &[0, 0, 0, 0]);
    let be = LowState::decode_checked(&be_bytes).unwrap();
    assert_eq!(be, le);
    assert_eq!(be.to_bytes(), vector("lowstate.cdr"), "we always write little-endian");

    let hand = HandState::decode(&vector("handstate_be.cdr")).unwrap();
    check_hand_state(&hand, 9);
    assert_eq!(hand.to_bytes(), vector("handstate.cdr"));

    let req = Request::decode(&vector("request_be.cdr")).unwrap();
    assert_eq!(req, Request::decode(&vector("request.cdr")).unwrap());
    assert_eq!(req.to_bytes(), vector("request.cdr"));
}

#[test]
fn low_cmd_decodes_field_by_field() {
    let c: LowCmd = decode_and_reencode("lowcmd.cdr");
    assert_eq!(c.to_bytes().len(), 1004);
    assert_eq!((c.mode_pr, c.mode_machine), (1, 5));
    assert_eq!(c.motor_cmd[29].q, 3.25);
    assert_eq!(c.motor_cmd[34].kp, 74.0);
    for (k, m) in c.motor_cmd.iter().enumerate() {
        assert_eq!(*m, motor_cmd_hg(k), "motor_cmd[{k}]");
    }
    assert_eq!(c.reserve, [7, 8, 9, 0xFFFF_FFFE]);
    assert_eq!(c.crc, 0x8194_9D2A);
    assert_eq!(c.compute_crc(), c.crc);
}

#[test]
fn the_interface_note_crc_vectors_agree_with_cyclone_and_the_script() {
    for (name, crc) in
        [("lowcmd_zero.cdr", 0xFE17_2F9F), ("lowcmd_gains.cdr", 0x9F6B_DEC3), ("lowcmd_weight.cdr", 0xC6E5_768D)]
    {
        let c: LowCmd = decode_and_reencode(name);
        assert_eq!(c.crc, crc, "{name}");
        let mut rebuilt = c.clone();
        rebuilt.crc = 0;
        let mut out = Vec::new();
        rebuilt.encode_with_crc(&mut out);
        assert_eq!(out, vector(name), "{name}: filling the crc gives the vector");
    }
    let gains = LowCmd::decode(&vector("lowcmd_gains.cdr")).unwrap();
    assert_eq!((gains.mode_machine, gains.motor_cmd[28].kp, gains.motor_cmd[29].kp), (5, 40.0, 0.0));
    assert_eq!(LowCmd::decode(&vector("lowcmd_weight.cdr")).unwrap().motor_cmd[29].q, 1.0);
}

#[test]
fn a_wrong_crc_is_refused_on_receive() {
    let mut bytes = vector("lowstate.cdr");
    bytes[4 + 12] ^= 1; // tick
    let err = LowState::decode_checked(&bytes).unwrap_err();
    assert!(matches!(err, DecodeError::Crc { found: 0xC17E_98C0, .. }), "{err}");
    assert!(err.to_string().starts_with("LowState_: crc mismatch: the message carries 0xc17e98c0"), "{err}");
    assert_eq!(LowState::decode(&bytes).unwrap().tick, 123_456_789 ^ 1);
}

#[test]
fn small_hg_types_decode_field_by_field() {
    assert_eq!(decode_and_reencode::<MotorCmd>("motorcmd.cdr"), motor_cmd_hg(3));
    assert_eq!(decode_and_reencode::<MotorState>("motorstate.cdr"), motor_state_hg(5));
    let imu_msg: ImuState = decode_and_reencode("imustate.cdr");
    assert_eq!(imu_msg, imu(1.0));
    assert_eq!(vector("imustate.cdr").len(), 58);
    assert_eq!(decode_and_reencode::<PressSensorState>("presssensorstate.cdr").pressure[11], 411.5);
    assert_eq!(decode_and_reencode::<PressSensorState>("presssensorstate.cdr"), press_sensor(4));
    let sport: SportModeState = decode_and_reencode("sportmodestate.cdr");
    assert_eq!(sport, SportModeState { fsm_id: 500, fsm_mode: 2, task_id: 7, task_time: 1.75 });
}

#[test]
fn hand_messages_decode_with_any_sequence_length() {
    let cmd: HandCmd = decode_and_reencode("handcmd.cdr");
    assert_eq!(vector("handcmd.cdr").len(), 220);
    assert_eq!(cmd.motor_cmd.len(), 7);
    for (k, m) in cmd.motor_cmd.iter().enumerate() {
        let f = k as f32;
        assert_eq!(m.mode, k as u8 | 0x10);
        assert_eq!((m.q, m.dq, m.tau), (0.25 * f - 1.0, -0.125 * f, 0.0625 * f + 0.5));
        assert_eq!((m.kp, m.kd, m.reserve), (1.5 + f, 0.25 + 0.125 * f, 77 + k as u32));
    }
    assert_eq!(cmd.reserve, [0x11, 0x22, 0x33, 0x44]);

    check_hand_state(&decode_and_reencode("handstate.cdr"), 9);
    check_hand_state(&decode_and_reencode("handstate_m7.cdr"), 7);
    assert_eq!(vector("handstate_m7.cdr").len(), 1220);
    let empty: HandState = decode_and_reencode("handstate_empty.cdr");
    assert!(empty.motor_state.is_empty() && empty.press_sensor_state.is_empty());
    assert_eq!(empty.imu_state, imu(0.5));
}

#[test]
fn rpc_messages_decode_field_by_field() {
    let req: Request = decode_and_reencode("request.cdr");
    assert_eq!((req.header.identity.id, req.header.identity.api_id), (1_234_567_890_123_456_789, 7105));
    assert_eq!(req.header.lease.id, -42);
    assert_eq!((req.header.policy.priority, req.header.policy.noreply), (3, true));
    assert_eq!(req.parameter, r#"{"velocity": [0.3, 0.0, -0.2], "duration": 1.0}"#);
    assert_eq!(req.binary, [0xDE, 0xAD, 0x01]);

    let sv: Request = decode_and_reencode("request_set_velocity.cdr");
    assert_eq!(vector("request_set_velocity.cdr").len(), 92);
    assert!(sv.binary.is_empty());

    let res: Response = decode_and_reencode("response.cdr");
    assert_eq!((res.header.identity.id, res.header.identity.api_id), (-987_654_321_012, 7001));
    assert_eq!(res.header.status.code, -3);
    assert_eq!(res.data, r#"{"data": 500}"#);
    assert_eq!(res.binary, [9, 8, 7, 6, 5]);
}

#[test]
fn encoding_into_a_reused_buffer_does_not_reallocate() {
    let cmd = LowCmd::decode(&vector("lowcmd.cdr")).unwrap();
    let state = LowState::decode(&vector("lowstate.cdr")).unwrap();
    let hand = HandCmd::decode(&vector("handcmd.cdr")).unwrap();
    let mut buf = Vec::with_capacity(4096);
    let ptr = buf.as_ptr();
    for _ in 0..3 {
        buf.clear();
        cmd.encode_with_crc(&mut buf);
        assert_eq!(buf.len(), 1004);
        buf.clear();
        state.encode_with_crc(&mut buf);
        assert_eq!(buf.len(), 2092);
        buf.clear();
        hand.encode(&mut buf);
        assert_eq!(buf.len(), 220);
    }
    assert_eq!((buf.as_ptr(), buf.capacity()), (ptr, 4096));
}

#[test]
fn malformed_payloads_give_messages_that_name_type_field_and_offset() {
    type Corrupt = fn(&mut Vec<u8>);
    let cases: [(MessageType, &str, Corrupt, &str); 5] = [
        (
            MessageType::LowState,
            "lowstate.cdr",
            |b| b.truncate(4 + 72 + 56 * 12 + 3),
            "LowState_: truncated at motor_state[12].q: need 4 bytes at offset 748, have 3",
        ),
        (
            MessageType::LowCmd,
            "lowcmd.cdr",
            |b| b[1] = 7,
            "LowCmd_: unsupported encapsulation 00 07 (XCDR2 little-endian): expected 00 01 (XCDR1 little-endian) \
             or 00 00 (XCDR1 big-endian)",
        ),
        (
            MessageType::HandState,
            "handstate.cdr",
            |b| b[4..8].copy_from_slice(&0x4000_0000u32.to_le_bytes()),
            "HandState_: sequence motor_state claims 1073741824 elements of at least 53 bytes each (count at offset \
             4), but only 1420 bytes remain",
        ),
        (
            MessageType::Request,
            "request.cdr",
            |b| b[4 + 32..4 + 36].copy_from_slice(&1000u32.to_le_bytes()),
            "Request_: truncated at parameter: need 1000 bytes at offset 40, have 55",
        ),
        (
            MessageType::HandCmd,
            "handstate.cdr",
            |_| (),
            "HandCmd_: 1208 unexpected bytes after the last field at offset 220, expected at most 3 bytes of padding \
             (is it another message type?)",
        ),
    ];
    for (ty, name, mutate, want) in cases {
        let mut bytes = vector(name);
        mutate(&mut bytes);
        let err = AnyMessage::decode(ty, &bytes, true).unwrap_err();
        assert_eq!(err.to_string(), want, "{ty} from mutated {name}");
    }
}

// --- Property tests ---------------------------------------------------------------------------

const VECTORS: &[(&str, MessageType)] = &[
    ("lowstate.cdr", MessageType::LowState),
    ("lowstate_be.cdr", MessageType::LowState),
    ("lowcmd.cdr", MessageType::LowCmd),
    ("motorcmd.cdr", MessageType::MotorCmd),
    ("motorstate.cdr", MessageType::MotorState),
    ("imustate.cdr", MessageType::ImuState),
    ("presssensorstate.cdr", MessageType::PressSensorState),
    ("handcmd.cdr", MessageType::HandCmd),
    ("handstate.cdr", MessageType::HandState),
    ("handstate_be.cdr", MessageType::HandState),
    ("sportmodestate.cdr", MessageType::SportModeState),
    ("request.cdr", MessageType::Request),
    ("request_be.cdr", MessageType::Request),
    ("response.cdr", MessageType::Response),
];

/// Whatever decodes must re-encode to bytes that decode to the same bytes again.
fn decode_is_stable(ty: MessageType, bytes: &[u8]) -> Result<(), TestCaseError> {
    for check in [false, true] {
        let Ok(msg) = AnyMessage::decode(ty, bytes, check) else { continue };
        let mut once = Vec::new();
        msg.encode(&mut once, false);
        let again = AnyMessage::decode(ty, &once, check).map_err(|e| TestCaseError::fail(e.to_string()))?;
        let mut twice = Vec::new();
        again.encode(&mut twice, false);
        prop_assert_eq!(once, twice);
    }
    Ok(())
}

#[derive(Debug, Clone)]
enum Mutation {
    Flip { at: usize, xor: u8 },
    Truncate { len: usize },
    Insert { at: usize, byte: u8 },
    Remove { at: usize },
    Count { at: usize, value: u32 },
}

fn mutation() -> impl Strategy<Value = Mutation> {
    prop_oneof![
        (any::<usize>(), 1..=255u8).prop_map(|(at, xor)| Mutation::Flip { at, xor }),
        any::<usize>().prop_map(|len| Mutation::Truncate { len }),
        (any::<usize>(), any::<u8>()).prop_map(|(at, byte)| Mutation::Insert { at, byte }),
        any::<usize>().prop_map(|at| Mutation::Remove { at }),
        (any::<usize>(), prop_oneof![Just(u32::MAX), Just(0x8000_0000), 0..64u32])
            .prop_map(|(at, value)| Mutation::Count { at, value }),
    ]
}

fn apply(bytes: &mut Vec<u8>, m: &Mutation) {
    let n = bytes.len();
    if n < 8 {
        return; // nothing left worth mutating (an earlier truncation)
    }
    match *m {
        Mutation::Flip { at, xor } => bytes[at % n] ^= xor,
        Mutation::Truncate { len } => bytes.truncate(len % (n + 1)),
        Mutation::Insert { at, byte } => bytes.insert(at % (n + 1), byte),
        Mutation::Remove { at } => {
            bytes.remove(at % n);
        }
        Mutation::Count { at, value } => {
            // Overwrite an aligned word: where the sequence counts and string lengths live.
            let at = 4 + 4 * (at % ((n - 4) / 4));
            bytes[at..at + 4].copy_from_slice(&value.to_le_bytes());
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 512, ..ProptestConfig::default() })]

    #[test]
    fn random_bytes_never_panic(
        header in prop_oneof![Just(vec![0u8, 1, 0, 0]), Just(vec![0u8, 0, 0, 0]), proptest::collection::vec(any::<u8>(), 0..=4)],
        body in proptest::collection::vec(any::<u8>(), 0..2200),
    ) {
        let bytes = [header, body].concat();
        for &ty in MessageType::ALL {
            decode_is_stable(ty, &bytes)?;
        }
    }

    #[test]
    fn mutated_vectors_never_panic(which in 0..VECTORS.len(), mutations in proptest::collection::vec(mutation(), 1..4)) {
        let (name, own) = VECTORS[which];
        let mut bytes = vector(name);
        for m in &mutations {
            apply(&mut bytes, m);
        }
        decode_is_stable(own, &bytes)?;
        // And as every other type, the way a wrong `--type` would.
        for &ty in MessageType::ALL {
            let _ = AnyMessage::decode(ty, &bytes, true);
        }
    }

    #[test]
    fn random_fixed_layouts_round_trip(body in proptest::collection::vec(any::<u8>(), 2088)) {
        // Every byte pattern is a valid LowState_ / LowCmd_ (no bools, no sequences): decoding and
        // re-encoding gives the input back with only its alignment padding zeroed.
        let state = [&[0u8, 1, 0, 0][..], &body].concat();
        let mut want = state.clone();
        for pad in [10, 11, 71].into_iter().chain((1..35).flat_map(|k| [69 + 56 * k, 70 + 56 * k, 71 + 56 * k])) {
            want[4 + pad] = 0;
        }
        let s = LowState::decode(&state).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(s.to_bytes(), want);

        let cmd = [&[0u8, 1, 0, 0][..], &body[..1000]].concat();
        let mut want = cmd.clone();
        for pad in [3].into_iter().chain((1..35).flat_map(|k| [28 * k + 1, 28 * k + 2, 28 * k + 3])) {
            want[4 + pad] = 0;
        }
        let c = LowCmd::decode(&cmd).map_err(|e| TestCaseError::fail(e.to_string()))?;
        prop_assert_eq!(c.to_bytes(), want);
    }
}
