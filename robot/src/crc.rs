//! Unitree's CRC-32 for `LowCmd_` and `LowState_`.
//!
//! The CRC covers the **C in-memory struct**, not the CDR bytes: the fields are re-packed into the
//! C layout (natural alignment, zero padding), read as little-endian `u32` words, and every word
//! but the trailing `crc` goes through a CRC-32 with polynomial `0x04C11DB7`, initial value
//! all ones, no reflection and no final XOR, each word most significant bit first. That is
//! CRC-32/MPEG-2 over the bytes of each word in reverse order (b3 b2 b1 b0), which is how the
//! table-driven [`crc32_words`] computes it, eight table look-ups per pair of words.
//!
//! The C layouts, as `struct` formats: `LowCmd_` is `<2B2x` + 35 × `B3x5fI` + `5I` (1004 bytes,
//! 250 words covered); `LowState_` is `<2I2B2xI` + `13fh2x` + 35 × `B3x4f2hf7I` + `40B5I`
//! (2092 bytes, 522 words covered). The words are laid out in a stack array
//! ([`low_cmd_words`], [`low_state_words`]), so nothing is allocated.
//!
//! The CRC is computed the same way on both ends, so fields that are NaN keep their bit patterns
//! (the words are `f32::to_bits`, never a float comparison).

use super::hg::{ImuState, LowCmd, LowState, MotorCmd, MotorState, NUM_MOTORS};

const POLY: u32 = 0x04C1_1DB7;

/// Words in the C layout of `LowCmd_` (the last one is `crc`).
pub const LOW_CMD_WORDS: usize = 251;

/// Words in the C layout of `LowState_` (the last one is `crc`).
pub const LOW_STATE_WORDS: usize = 523;

/// `TABLES[j][b]`: what byte `b` at byte position `j` of a 64-bit block (0 = least significant)
/// contributes to the register after the block's 64 bits are shifted through. Eight look-ups
/// then consume two words at once ("slicing by 8").
const TABLES: [[u32; 256]; 8] = tables();

/// The register after 32 zero bits are shifted in, starting from `v` (i.e. `v · x³² mod P`).
const fn shift32(mut v: u32) -> u32 {
    let mut i = 0;
    while i < 32 {
        v = if v & 0x8000_0000 != 0 { (v << 1) ^ POLY } else { v << 1 };
        i += 1;
    }
    v
}

const fn tables() -> [[u32; 256]; 8] {
    let mut t = [[0u32; 256]; 8];
    let mut b = 0;
    while b < 256 {
        let mut j = 0;
        while j < 4 {
            let once = shift32((b as u32) << (8 * j));
            t[j][b] = once;
            t[j + 4][b] = shift32(once);
            j += 1;
        }
        b += 1;
    }
    t
}

#[inline]
fn step32(crc: u32, w: u32) -> u32 {
    let v = crc ^ w;
    TABLES[3][(v >> 24) as usize]
        ^ TABLES[2][((v >> 16) & 0xff) as usize]
        ^ TABLES[1][((v >> 8) & 0xff) as usize]
        ^ TABLES[0][(v & 0xff) as usize]
}

#[inline]
fn step64(crc: u32, w0: u32, w1: u32) -> u32 {
    let v = crc ^ w0;
    TABLES[7][(v >> 24) as usize]
        ^ TABLES[6][((v >> 16) & 0xff) as usize]
        ^ TABLES[5][((v >> 8) & 0xff) as usize]
        ^ TABLES[4][(v & 0xff) as usize]
        ^ TABLES[3][(w1 >> 24) as usize]
        ^ TABLES[2][((w1 >> 16) & 0xff) as usize]
        ^ TABLES[1][((w1 >> 8) & 0xff) as usize]
        ^ TABLES[0][(w1 & 0xff) as usize]
}

/// Unitree's `crc32_core` over `words`: CRC-32, polynomial `0x04C11DB7`, initial value all
/// ones, each word most significant bit first, no final XOR.
pub fn crc32_words(words: &[u32]) -> u32 {
    let mut crc = 0xFFFF_FFFF;
    let mut pairs = words.chunks_exact(2);
    for pair in &mut pairs {
        crc = step64(crc, pair[0], pair[1]);
    }
    for &w in pairs.remainder() {
        crc = step32(crc, w);
    }
    crc
}

/// Two bytes (or one `u16`) in the low half of a word, as `B B 2x` / `h 2x` pack.
fn pair(lo: u8, hi: u8) -> u32 {
    u32::from(lo) | (u32::from(hi) << 8)
}

/// Words per `MotorCmd_` in C (`B3x5fI`).
const MOTOR_CMD_WORDS: usize = 7;
/// Words per `MotorState_` in C (`B3x4f2hf7I`).
const MOTOR_STATE_WORDS: usize = 14;

fn motor_cmd_words(m: &MotorCmd) -> [u32; MOTOR_CMD_WORDS] {
    [u32::from(m.mode), m.q.to_bits(), m.dq.to_bits(), m.tau.to_bits(), m.kp.to_bits(), m.kd.to_bits(), m.reserve]
}

fn motor_state_words(m: &MotorState) -> [u32; MOTOR_STATE_WORDS] {
    let [t0, t1] = m.temperature;
    let [r0, r1, r2, r3] = m.reserve;
    [
        u32::from(m.mode),
        m.q.to_bits(),
        m.dq.to_bits(),
        m.ddq.to_bits(),
        m.tau_est.to_bits(),
        u32::from(t0 as u16) | (u32::from(t1 as u16) << 16),
        m.vol.to_bits(),
        m.sensor[0],
        m.sensor[1],
        m.motorstate,
        r0,
        r1,
        r2,
        r3,
    ]
}

/// `version`, the mode bytes, `tick` and the IMU (`2I2B2xI` + `13fh2x`).
fn low_state_head_words(s: &LowState) -> [u32; 18] {
    let imu: &ImuState = &s.imu_state;
    let [q0, q1, q2, q3] = imu.quaternion.map(f32::to_bits);
    let [g0, g1, g2] = imu.gyroscope.map(f32::to_bits);
    let [a0, a1, a2] = imu.accelerometer.map(f32::to_bits);
    let [e0, e1, e2] = imu.rpy.map(f32::to_bits);
    let temperature = u32::from(imu.temperature as u16);
    let [v0, v1] = s.version;
    [v0, v1, pair(s.mode_pr, s.mode_machine), s.tick, q0, q1, q2, q3, g0, g1, g2, a0, a1, a2, e0, e1, e2, temperature]
}

/// The C in-memory layout of a `LowCmd_` as little-endian words (`crc` last).
pub fn low_cmd_words(cmd: &LowCmd) -> [u32; LOW_CMD_WORDS] {
    let mut out = [0u32; LOW_CMD_WORDS];
    let (head, rest) = out.split_at_mut(1);
    let (motors, tail) = rest.split_at_mut(NUM_MOTORS * MOTOR_CMD_WORDS);
    head[0] = pair(cmd.mode_pr, cmd.mode_machine);
    for (m, w) in cmd.motor_cmd.iter().zip(motors.chunks_exact_mut(MOTOR_CMD_WORDS)) {
        w.copy_from_slice(&motor_cmd_words(m));
    }
    let [r0, r1, r2, r3] = cmd.reserve;
    tail.copy_from_slice(&[r0, r1, r2, r3, cmd.crc]);
    out
}

/// The C in-memory layout of a `LowState_` as little-endian words (`crc` last).
pub fn low_state_words(state: &LowState) -> [u32; LOW_STATE_WORDS] {
    let mut out = [0u32; LOW_STATE_WORDS];
    let (head, rest) = out.split_at_mut(18);
    let (motors, tail) = rest.split_at_mut(NUM_MOTORS * MOTOR_STATE_WORDS);
    head.copy_from_slice(&low_state_head_words(state));
    for (m, w) in state.motor_state.iter().zip(motors.chunks_exact_mut(MOTOR_STATE_WORDS)) {
        w.copy_from_slice(&motor_state_words(m));
    }
    let (remote, tail) = tail.split_at_mut(10);
    for (b, w) in state.wireless_remote.chunks_exact(4).zip(remote) {
        *w = u32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    }
    let [r0, r1, r2, r3] = state.reserve;
    tail.copy_from_slice(&[r0, r1, r2, r3, state.crc]);
    out
}

/// The CRC a `LowCmd_` must carry: over its C layout, `crc` itself excluded.
pub fn low_cmd_crc(cmd: &LowCmd) -> u32 {
    crc32_words(&low_cmd_words(cmd)[..LOW_CMD_WORDS - 1])
}

/// The CRC a `LowState_` must carry: over its C layout, `crc` itself excluded.
pub fn low_state_crc(state: &LowState) -> u32 {
    crc32_words(&low_state_words(state)[..LOW_STATE_WORDS - 1])
}

// The CRC methods live here, beside the layout they are computed over, so that the message
// types (`hg`) do not depend on this module and it alone depends on them.
impl LowCmd {
    /// The CRC this command must carry (over the C layout of every other field).
    pub fn compute_crc(&self) -> u32 {
        low_cmd_crc(self)
    }

    /// Sets `crc` from the other fields and returns it.
    pub fn fill_crc(&mut self) -> u32 {
        self.crc = self.compute_crc();
        self.crc
    }
}

impl LowState {
    /// The CRC this state must carry (over the C layout of every other field).
    pub fn compute_crc(&self) -> u32 {
        low_state_crc(self)
    }

    /// Sets `crc` from the other fields and returns it.
    pub fn fill_crc(&mut self) -> u32 {
        self.crc = self.compute_crc();
        self.crc
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::hg::MotorCmd;

    /// The algorithm as Unitree writes it, one bit at a time: the oracle for the tables.
    fn crc32_core_bitwise(words: &[u32]) -> u32 {
        let mut crc = 0xFFFF_FFFFu32;
        for &data in words {
            for bit in (0..32).rev() {
                let top = crc & 0x8000_0000 != 0;
                crc <<= 1;
                if top {
                    crc ^= POLY;
                }
                if data >> bit & 1 == 1 {
                    crc ^= POLY;
                }
            }
        }
        crc
    }

    /// CRC-32/MPEG-2 over bytes, with the first table (which is the classic byte table).
    fn mpeg2(bytes: &[u8]) -> u32 {
        bytes.iter().fold(0xFFFF_FFFF, |crc, &b| (crc << 8) ^ TABLES[0][((crc >> 24) as u8 ^ b) as usize])
    }

    #[test]
    fn the_byte_table_is_crc32_mpeg2() {
        assert_eq!(mpeg2(b"123456789"), 0x0376_E6E7);
    }

    #[test]
    fn tables_match_the_bitwise_algorithm_and_mpeg2_on_reversed_words() {
        // A small xorshift so the test needs no RNG crate.
        let mut x = 0x9E37_79B9u32;
        let mut next = || {
            x ^= x << 13;
            x ^= x >> 17;
            x ^= x << 5;
            x
        };
        for len in [0, 1, 2, 7, 250, 522] {
            let words: Vec<u32> = (0..len).map(|_| next()).collect();
            let reversed: Vec<u8> = words.iter().flat_map(|w| w.to_be_bytes()).collect();
            assert_eq!(crc32_words(&words), crc32_core_bitwise(&words), "len {len}");
            assert_eq!(crc32_words(&words), mpeg2(&reversed), "len {len}");
        }
    }

    #[test]
    fn low_cmd_vectors_from_the_interface_note() {
        let mut cmd = LowCmd::default();
        assert_eq!(low_cmd_crc(&cmd), 0xFE17_2F9F);
        cmd.motor_cmd[29].q = 1.0;
        assert_eq!(low_cmd_crc(&cmd), 0xC6E5_768D);
        let mut cmd = LowCmd { mode_machine: 5, ..LowCmd::default() };
        for m in &mut cmd.motor_cmd[..29] {
            *m = MotorCmd { mode: 1, kp: 40.0, kd: 1.0, ..MotorCmd::default() };
        }
        assert_eq!(low_cmd_crc(&cmd), 0x9F6B_DEC3);
    }

    #[test]
    fn the_crc_field_is_not_covered() {
        let cmd = LowCmd { crc: 0x1234_5678, ..LowCmd::default() };
        assert_eq!(low_cmd_crc(&cmd), 0xFE17_2F9F);
        let mut state = LowState::default();
        let zero = low_state_crc(&state);
        state.crc = 1;
        assert_eq!(low_state_crc(&state), zero);
        state.motor_state[34].reserve[3] = 1;
        assert_ne!(low_state_crc(&state), zero);
    }

    #[test]
    fn the_c_layout_puts_fields_at_the_c_offsets() {
        let mut cmd = LowCmd { mode_pr: 1, mode_machine: 5, ..LowCmd::default() };
        cmd.motor_cmd[1].mode = 3;
        cmd.motor_cmd[1].kd = 2.0;
        cmd.crc = 9;
        let words = low_cmd_words(&cmd);
        // C offsets / 4: mode_pr|mode_machine 0, motor_cmd[k] at 4 + 28k, crc at 1000.
        assert_eq!(words[0], 0x0501);
        assert_eq!(words[(4 + 28) / 4], 3);
        assert_eq!(words[(4 + 28 + 20) / 4], 2.0f32.to_bits());
        assert_eq!(words[1000 / 4], 9);

        let mut s = LowState { tick: 7, ..LowState::default() };
        s.imu_state.temperature = -2;
        s.motor_state[1].temperature = [-1, 3];
        s.wireless_remote[..4].copy_from_slice(&[1, 2, 3, 4]);
        s.crc = 11;
        let words = low_state_words(&s);
        // tick at 12, imu temperature at 68, motor_state[k] at 72 + 56k (temperature +20),
        // wireless_remote at 2032, crc at 2088.
        assert_eq!(words[12 / 4], 7);
        assert_eq!(words[68 / 4], 0xfffe);
        assert_eq!(words[(72 + 56 + 20) / 4], 0x0003_ffff);
        assert_eq!(words[2032 / 4], 0x0403_0201);
        assert_eq!(words[2088 / 4], 11);
    }

    #[test]
    fn an_all_zero_low_state_is_522_zero_words() {
        assert_eq!(low_state_crc(&LowState::default()), crc32_core_bitwise(&[0; 522]));
        assert_eq!(low_cmd_crc(&LowCmd::default()), crc32_core_bitwise(&[0; 250]));
    }
}
