//! The `unitree_hg` messages of the G1: plain Rust structs with the IDL's field names, fixed
//! arrays where the IDL has fixed arrays, `Vec` where it has sequences, and their CDR codecs.
//!
//! Layouts are those of `reference/g1-interface.md` §2 (all `@final`): `LowCmd_` is 1004 bytes on
//! the wire (header included), `LowState_` 2092, `IMUState_` 58, `HandCmd_` with 7 motors 220,
//! `HandState_` with 7 motors and m pressure sensors 492 + 104·m. The serde derives give the JSON
//! of `stageact bridge decode` / `encode`, with the same field names.

use serde::{Deserialize, Serialize};

use super::cdr::{CdrStruct, DecodeError, Message, Reader, Writer};

/// Motor slots in `LowCmd_` / `LowState_`: the 29 body joints and 6 unused slots (slot 29
/// carries the `rt/arm_sdk` weight in `q`).
pub const NUM_MOTORS: usize = 35;

/// Index of the slot whose `q` is the `rt/arm_sdk` weight (`kNotUsedJoint0`).
pub const ARM_SDK_WEIGHT_SLOT: usize = 29;

/// Payload size of a `LowCmd_` (4-byte header + 1000-byte body).
pub const LOW_CMD_SIZE: usize = 1004;

/// Payload size of a `LowState_` (4-byte header + 2088-byte body).
pub const LOW_STATE_SIZE: usize = 2092;

/// `unitree_hg::msg::dds_::MotorCmd_`: one motor's target (28 bytes as an array element).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotorCmd {
    /// Body motors: 1 enable, 0 disable. Dex-3: motor id | status << 4 | timeout << 7.
    pub mode: u8,
    /// Position target, rad.
    pub q: f32,
    /// Velocity target, rad/s.
    pub dq: f32,
    /// Feed-forward torque, N·m.
    pub tau: f32,
    /// Stiffness.
    pub kp: f32,
    /// Damping.
    pub kd: f32,
    /// Reserved.
    pub reserve: u32,
}

/// `unitree_hg::msg::dds_::MotorState_`: one motor's measured state (56 bytes as an element).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MotorState {
    /// Mode byte.
    pub mode: u8,
    /// Position, rad.
    pub q: f32,
    /// Velocity, rad/s.
    pub dq: f32,
    /// Acceleration, rad/s².
    pub ddq: f32,
    /// Estimated torque, N·m.
    pub tau_est: f32,
    /// Two temperatures (casing and winding, by a third-party account).
    pub temperature: [i16; 2],
    /// Voltage.
    pub vol: f32,
    /// Sensor words.
    pub sensor: [u32; 2],
    /// Error bits; non-zero means a motor error.
    pub motorstate: u32,
    /// Reserved.
    pub reserve: [u32; 4],
}

/// `unitree_hg::msg::dds_::IMUState_` (54-byte body; the torso IMU on `rt/secondary_imu`).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ImuState {
    /// Orientation quaternion, **w, x, y, z**.
    pub quaternion: [f32; 4],
    /// Angular velocity, rad/s.
    pub gyroscope: [f32; 3],
    /// Linear acceleration.
    pub accelerometer: [f32; 3],
    /// Roll, pitch, yaw, rad.
    pub rpy: [f32; 3],
    /// Temperature (`int16` in hg; the go2 type has `uint8`).
    pub temperature: i16,
}

/// `unitree_hg::msg::dds_::LowCmd_`: the whole-body command of `rt/lowcmd` and `rt/arm_sdk`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LowCmd {
    /// 0 = PR (serial pitch/roll ankles and waist), 1 = AB (parallel).
    pub mode_pr: u8,
    /// Copy it from the latest `LowState_` (0 = simulator).
    pub mode_machine: u8,
    /// One command per motor slot.
    #[serde(with = "big_array")]
    pub motor_cmd: [MotorCmd; NUM_MOTORS],
    /// Reserved.
    pub reserve: [u32; 4],
    /// CRC over the C struct layout; see [`LowCmd::fill_crc`] and [`Message::encode_with_crc`].
    pub crc: u32,
}

/// `unitree_hg::msg::dds_::LowState_`: the body state of `rt/lowstate`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LowState {
    /// Version words.
    pub version: [u32; 2],
    /// 0 = PR, 1 = AB.
    pub mode_pr: u8,
    /// The machine type code (the MuJoCo sim reports 4 for 23-DoF, 5 for 29-DoF).
    pub mode_machine: u8,
    /// Tick counter (1 ms in the simulator).
    pub tick: u32,
    /// The pelvis IMU.
    pub imu_state: ImuState,
    /// One state per motor slot.
    #[serde(with = "big_array")]
    pub motor_state: [MotorState; NUM_MOTORS],
    /// The wireless remote's raw bytes (buttons at 2–3, sticks as floats at 4–23).
    #[serde(with = "big_array")]
    pub wireless_remote: [u8; 40],
    /// Reserved.
    pub reserve: [u32; 4],
    /// CRC over the C struct layout; checked by [`Message::decode_checked`].
    pub crc: u32,
}

/// `unitree_hg::msg::dds_::PressSensorState_`: one Dex-3 pressure pad (104 bytes).
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PressSensorState {
    /// Pressure per cell.
    pub pressure: [f32; 12],
    /// Temperature per cell.
    pub temperature: [f32; 12],
    /// Lost-frame counter.
    pub lost: u32,
    /// Reserved.
    pub reserve: u32,
}

/// `unitree_hg::msg::dds_::HandCmd_`: a Dex-3 command (`rt/dex3/{left,right}/cmd`), 7 motors.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandCmd {
    /// One command per hand motor (slot order 0–6); mode = slot | 0x10 for normal control.
    pub motor_cmd: Vec<MotorCmd>,
    /// Reserved.
    pub reserve: [u32; 4],
}

/// `unitree_hg::msg::dds_::HandState_`: a Dex-3 state (`rt/dex3/{left,right}/state`).
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HandState {
    /// One state per hand motor.
    pub motor_state: Vec<MotorState>,
    /// The pressure pads; their number on the real hand is unconfirmed, so it is read from the
    /// count (7 in sdk2py, 9 in the sdk2 C++ example).
    pub press_sensor_state: Vec<PressSensorState>,
    /// The hand's IMU.
    pub imu_state: ImuState,
    /// Power voltage.
    pub power_v: f32,
    /// Power current.
    pub power_a: f32,
    /// System voltage.
    pub system_v: f32,
    /// Device voltage.
    pub device_v: f32,
    /// Error words.
    pub error: [u32; 2],
    /// Reserved.
    pub reserve: [u32; 2],
}

/// `unitree_hg::msg::dds_::SportModeState_` (hg, 16-byte body): the locomotion FSM status of
/// `rt/sportmodestate`.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SportModeState {
    /// FSM id (500 = the walking controller).
    pub fsm_id: u32,
    /// FSM mode.
    pub fsm_mode: u32,
    /// Task id.
    pub task_id: u32,
    /// Task time.
    pub task_time: f32,
}

// Arrays longer than 32 have no `Default` in std.

impl Default for LowCmd {
    fn default() -> Self {
        LowCmd { mode_pr: 0, mode_machine: 0, motor_cmd: [MotorCmd::default(); NUM_MOTORS], reserve: [0; 4], crc: 0 }
    }
}

impl Default for LowState {
    fn default() -> Self {
        LowState {
            version: [0; 2],
            mode_pr: 0,
            mode_machine: 0,
            tick: 0,
            imu_state: ImuState::default(),
            motor_state: [MotorState::default(); NUM_MOTORS],
            wireless_remote: [0; 40],
            reserve: [0; 4],
            crc: 0,
        }
    }
}

impl LowCmd {
    fn write_with_crc(&self, w: &mut Writer<'_>, crc: u32) {
        w.u8(self.mode_pr);
        w.u8(self.mode_machine);
        for m in &self.motor_cmd {
            m.write_cdr(w);
        }
        w.u32_array(&self.reserve);
        w.u32(crc);
    }
}

impl LowState {
    fn write_with_crc(&self, w: &mut Writer<'_>, crc: u32) {
        w.u32_array(&self.version);
        w.u8(self.mode_pr);
        w.u8(self.mode_machine);
        w.u32(self.tick);
        self.imu_state.write_cdr(w);
        for m in &self.motor_state {
            m.write_cdr(w);
        }
        w.u8_array(&self.wireless_remote);
        w.u32_array(&self.reserve);
        w.u32(crc);
    }
}

fn crc_check(msg: &'static str, found: u32, computed: u32) -> Result<(), DecodeError> {
    if found == computed { Ok(()) } else { Err(DecodeError::Crc { msg, found, computed }) }
}

impl CdrStruct for MotorCmd {
    const MIN_CDR_SIZE: usize = 1 + 5 * 4 + 4;

    #[inline]
    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(MotorCmd {
            mode: r.u8("mode")?,
            q: r.f32("q")?,
            dq: r.f32("dq")?,
            tau: r.f32("tau")?,
            kp: r.f32("kp")?,
            kd: r.f32("kd")?,
            reserve: r.u32("reserve")?,
        })
    }

    #[inline]
    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.u8(self.mode);
        w.f32(self.q);
        w.f32(self.dq);
        w.f32(self.tau);
        w.f32(self.kp);
        w.f32(self.kd);
        w.u32(self.reserve);
    }
}

impl CdrStruct for MotorState {
    const MIN_CDR_SIZE: usize = 1 + 4 * 4 + 2 * 2 + 4 + 2 * 4 + 4 + 4 * 4;

    #[inline]
    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(MotorState {
            mode: r.u8("mode")?,
            q: r.f32("q")?,
            dq: r.f32("dq")?,
            ddq: r.f32("ddq")?,
            tau_est: r.f32("tau_est")?,
            temperature: r.i16_array("temperature")?,
            vol: r.f32("vol")?,
            sensor: r.u32_array("sensor")?,
            motorstate: r.u32("motorstate")?,
            reserve: r.u32_array("reserve")?,
        })
    }

    #[inline]
    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.u8(self.mode);
        w.f32(self.q);
        w.f32(self.dq);
        w.f32(self.ddq);
        w.f32(self.tau_est);
        w.i16_array(&self.temperature);
        w.f32(self.vol);
        w.u32_array(&self.sensor);
        w.u32(self.motorstate);
        w.u32_array(&self.reserve);
    }
}

impl CdrStruct for ImuState {
    const MIN_CDR_SIZE: usize = 13 * 4 + 2;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(ImuState {
            quaternion: r.f32_array("quaternion")?,
            gyroscope: r.f32_array("gyroscope")?,
            accelerometer: r.f32_array("accelerometer")?,
            rpy: r.f32_array("rpy")?,
            temperature: r.i16("temperature")?,
        })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.f32_array(&self.quaternion);
        w.f32_array(&self.gyroscope);
        w.f32_array(&self.accelerometer);
        w.f32_array(&self.rpy);
        w.i16(self.temperature);
    }
}

impl CdrStruct for LowCmd {
    const MIN_CDR_SIZE: usize = LOW_CMD_SIZE - 4;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(LowCmd {
            mode_pr: r.u8("mode_pr")?,
            mode_machine: r.u8("mode_machine")?,
            motor_cmd: r.read_struct_array("motor_cmd")?,
            reserve: r.u32_array("reserve")?,
            crc: r.u32("crc")?,
        })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        self.write_with_crc(w, self.crc);
    }
}

impl CdrStruct for LowState {
    const MIN_CDR_SIZE: usize = LOW_STATE_SIZE - 4;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(LowState {
            version: r.u32_array("version")?,
            mode_pr: r.u8("mode_pr")?,
            mode_machine: r.u8("mode_machine")?,
            tick: r.u32("tick")?,
            imu_state: r.read_struct("imu_state")?,
            motor_state: r.read_struct_array("motor_state")?,
            wireless_remote: r.u8_array("wireless_remote")?,
            reserve: r.u32_array("reserve")?,
            crc: r.u32("crc")?,
        })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        self.write_with_crc(w, self.crc);
    }
}

impl CdrStruct for PressSensorState {
    const MIN_CDR_SIZE: usize = 104;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(PressSensorState {
            pressure: r.f32_array("pressure")?,
            temperature: r.f32_array("temperature")?,
            lost: r.u32("lost")?,
            reserve: r.u32("reserve")?,
        })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.f32_array(&self.pressure);
        w.f32_array(&self.temperature);
        w.u32(self.lost);
        w.u32(self.reserve);
    }
}

impl CdrStruct for HandCmd {
    const MIN_CDR_SIZE: usize = 4 + 16;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(HandCmd { motor_cmd: r.read_struct_seq("motor_cmd")?, reserve: r.u32_array("reserve")? })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.struct_seq(&self.motor_cmd);
        w.u32_array(&self.reserve);
    }
}

impl CdrStruct for HandState {
    const MIN_CDR_SIZE: usize = 4 + 4 + ImuState::MIN_CDR_SIZE + 4 * 4 + 2 * 4 + 2 * 4;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(HandState {
            motor_state: r.read_struct_seq("motor_state")?,
            press_sensor_state: r.read_struct_seq("press_sensor_state")?,
            imu_state: r.read_struct("imu_state")?,
            power_v: r.f32("power_v")?,
            power_a: r.f32("power_a")?,
            system_v: r.f32("system_v")?,
            device_v: r.f32("device_v")?,
            error: r.u32_array("error")?,
            reserve: r.u32_array("reserve")?,
        })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.struct_seq(&self.motor_state);
        w.struct_seq(&self.press_sensor_state);
        self.imu_state.write_cdr(w);
        w.f32(self.power_v);
        w.f32(self.power_a);
        w.f32(self.system_v);
        w.f32(self.device_v);
        w.u32_array(&self.error);
        w.u32_array(&self.reserve);
    }
}

impl CdrStruct for SportModeState {
    const MIN_CDR_SIZE: usize = 16;

    fn read_cdr(r: &mut Reader<'_>) -> Result<Self, DecodeError> {
        Ok(SportModeState {
            fsm_id: r.u32("fsm_id")?,
            fsm_mode: r.u32("fsm_mode")?,
            task_id: r.u32("task_id")?,
            task_time: r.f32("task_time")?,
        })
    }

    fn write_cdr(&self, w: &mut Writer<'_>) {
        w.u32(self.fsm_id);
        w.u32(self.fsm_mode);
        w.u32(self.task_id);
        w.f32(self.task_time);
    }
}

macro_rules! fixed_message {
    ($($t:ty => $name:literal, $size:expr;)*) => {$(
        impl Message for $t {
            const NAME: &'static str = $name;
            const TYPE_NAME: &'static str = concat!("unitree_hg::msg::dds_::", $name);

            fn size_hint(&self) -> usize {
                $size
            }
        }
    )*};
}

fixed_message! {
    MotorCmd => "MotorCmd_", 32;
    MotorState => "MotorState_", 60;
    ImuState => "IMUState_", 58;
    PressSensorState => "PressSensorState_", 108;
    SportModeState => "SportModeState_", 20;
}

impl Message for LowCmd {
    const NAME: &'static str = "LowCmd_";
    const TYPE_NAME: &'static str = "unitree_hg::msg::dds_::LowCmd_";

    fn size_hint(&self) -> usize {
        LOW_CMD_SIZE
    }

    fn check(&self) -> Result<(), DecodeError> {
        crc_check(Self::NAME, self.crc, self.compute_crc())
    }

    fn encode_with_crc(&self, out: &mut Vec<u8>) {
        let crc = self.compute_crc();
        self.write_with_crc(&mut Writer::new(out, LOW_CMD_SIZE), crc);
    }
}

impl Message for LowState {
    const NAME: &'static str = "LowState_";
    const TYPE_NAME: &'static str = "unitree_hg::msg::dds_::LowState_";

    fn size_hint(&self) -> usize {
        LOW_STATE_SIZE
    }

    fn check(&self) -> Result<(), DecodeError> {
        crc_check(Self::NAME, self.crc, self.compute_crc())
    }

    fn encode_with_crc(&self, out: &mut Vec<u8>) {
        let crc = self.compute_crc();
        self.write_with_crc(&mut Writer::new(out, LOW_STATE_SIZE), crc);
    }
}

impl Message for HandCmd {
    const NAME: &'static str = "HandCmd_";
    const TYPE_NAME: &'static str = "unitree_hg::msg::dds_::HandCmd_";

    fn size_hint(&self) -> usize {
        4 + 4 + 28 * self.motor_cmd.len() + 16
    }
}

impl Message for HandState {
    const NAME: &'static str = "HandState_";
    const TYPE_NAME: &'static str = "unitree_hg::msg::dds_::HandState_";

    fn size_hint(&self) -> usize {
        4 + 4 + 56 * self.motor_state.len() + 4 + 104 * self.press_sensor_state.len() + 88
    }
}

/// serde for arrays longer than 32 (which serde does not cover): a JSON list of exactly N items.
mod big_array {
    use serde::de::{Deserialize, Deserializer, Error};
    use serde::ser::{Serialize, Serializer};

    pub(super) fn serialize<S: Serializer, T: Serialize, const N: usize>(a: &[T; N], s: S) -> Result<S::Ok, S::Error> {
        s.collect_seq(a)
    }

    pub(super) fn deserialize<'de, D, T, const N: usize>(d: D) -> Result<[T; N], D::Error>
    where
        D: Deserializer<'de>,
        T: Deserialize<'de>,
    {
        let items = Vec::<T>::deserialize(d)?;
        let len = items.len();
        items.try_into().map_err(|_| D::Error::invalid_length(len, &format!("a list of {N} elements").as_str()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn f32_at(bytes: &[u8], body_offset: usize) -> f32 {
        let at = 4 + body_offset;
        f32::from_le_bytes(bytes[at..at + 4].try_into().unwrap())
    }

    #[test]
    fn sizes_match_the_wire() {
        assert_eq!(LowCmd::default().to_bytes().len(), 1004);
        assert_eq!(LowState::default().to_bytes().len(), 2092);
        assert_eq!(ImuState::default().to_bytes().len(), 58);
        let hand = HandCmd { motor_cmd: vec![MotorCmd::default(); 7], reserve: [0; 4] };
        assert_eq!(hand.to_bytes().len(), 220);
        let hand = HandState {
            motor_state: vec![MotorState::default(); 7],
            press_sensor_state: vec![PressSensorState::default(); 7],
            ..HandState::default()
        };
        assert_eq!(hand.to_bytes().len(), 1220);
        assert_eq!(SportModeState::default().to_bytes().len(), 20);
        for (hint, len) in [(hand.size_hint(), 1220), (LowCmd::default().size_hint(), 1004)] {
            assert!(hint >= len, "size hint {hint} < {len}");
        }
    }

    #[test]
    fn low_cmd_offsets_match_the_note() {
        let mut cmd = LowCmd::default();
        cmd.motor_cmd[0].q = 1.5;
        cmd.motor_cmd[1].mode = 9;
        cmd.motor_cmd[1].q = 2.5;
        cmd.motor_cmd[34].q = 3.5;
        cmd.crc = 0xA1B2_C3D4;
        let b = cmd.to_bytes();
        assert_eq!(&b[..4], &[0, 1, 0, 0]);
        assert_eq!(f32_at(&b, 4), 1.5);
        assert_eq!(b[4 + 28], 9);
        assert_eq!(f32_at(&b, 32), 2.5);
        assert_eq!(f32_at(&b, 956), 3.5);
        assert_eq!(&b[4 + 996..], &0xA1B2_C3D4u32.to_le_bytes());
    }

    #[test]
    fn low_state_offsets_match_the_note() {
        let mut s = LowState { tick: 77, ..LowState::default() };
        s.imu_state.quaternion[0] = 0.5;
        s.imu_state.temperature = -3;
        s.motor_state[0].mode = 4;
        s.motor_state[0].q = 1.25;
        s.motor_state[0].temperature = [-1, 2];
        s.motor_state[0].motorstate = 0xBEEF;
        s.motor_state[1].q = 2.25;
        s.motor_state[34].q = 3.25;
        s.wireless_remote[0] = 0x5A;
        s.crc = 0x0102_0304;
        let b = s.to_bytes();
        let body = &b[4..];
        assert_eq!(&body[12..16], &77u32.to_le_bytes());
        assert_eq!(f32_at(&b, 16), 0.5);
        assert_eq!(&body[68..70], &(-3i16).to_le_bytes());
        assert_eq!(body[70], 4);
        assert_eq!(f32_at(&b, 72), 1.25);
        assert_eq!(&body[88..92], &[0xff, 0xff, 2, 0]);
        assert_eq!(&body[104..108], &0xBEEFu32.to_le_bytes());
        assert_eq!(f32_at(&b, 128), 2.25);
        assert_eq!(f32_at(&b, 1976), 3.25);
        assert_eq!(body[2028], 0x5A);
        assert_eq!(&body[2084..], &0x0102_0304u32.to_le_bytes());
    }

    #[test]
    fn the_crc_is_filled_on_encode_and_checked_on_decode() {
        let mut cmd = LowCmd { mode_machine: 5, ..LowCmd::default() };
        cmd.motor_cmd[ARM_SDK_WEIGHT_SLOT].q = 0.5;
        let mut out = Vec::new();
        cmd.encode_with_crc(&mut out);
        let back = LowCmd::decode_checked(&out).unwrap();
        assert_eq!(back.crc, cmd.compute_crc());
        assert_eq!(cmd.crc, 0, "encode_with_crc leaves the value alone");

        let err = LowCmd::decode_checked(&cmd.to_bytes()).unwrap_err();
        assert_eq!(
            err.to_string(),
            format!("LowCmd_: crc mismatch: the message carries 0x00000000, its fields give {:#010x}", back.crc)
        );
        assert!(LowCmd::decode(&cmd.to_bytes()).is_ok(), "decode alone does not check");

        let mut state = LowState { tick: 9, ..LowState::default() };
        state.fill_crc();
        assert!(LowState::decode_checked(&state.to_bytes()).is_ok());
        state.tick += 1;
        assert!(matches!(LowState::decode_checked(&state.to_bytes()), Err(DecodeError::Crc { .. })));
    }

    #[test]
    fn errors_name_the_element_and_field() {
        let mut b = LowState::default().to_bytes();
        let q12 = 4 + 72 + 56 * 12;
        b.truncate(q12 + 3);
        assert_eq!(
            LowState::decode(&b).unwrap_err().to_string(),
            format!("LowState_: truncated at motor_state[12].q: need 4 bytes at offset {q12}, have 3")
        );
        let hand = HandState { motor_state: vec![MotorState::default(); 2], ..HandState::default() };
        let mut b = hand.to_bytes();
        b.truncate(4 + 4 + 56 + 54);
        assert_eq!(
            HandState::decode(&b).unwrap_err().to_string(),
            "HandState_: truncated at motor_state[1].reserve[3]: need 4 bytes at offset 116, have 2"
        );
        b.truncate(4 + 83);
        assert_eq!(
            HandState::decode(&b).unwrap_err().to_string(),
            "HandState_: sequence motor_state claims 2 elements of at least 53 bytes each (count at offset 4), but \
             only 79 bytes remain"
        );
    }

    #[test]
    fn json_uses_the_idl_field_names_and_round_trips() {
        let mut s = LowState { tick: 42, ..LowState::default() };
        s.motor_state[3].q = 0.25;
        let json = serde_json::to_value(&s).unwrap();
        assert_eq!(json["tick"], 42);
        assert_eq!(json["motor_state"][3]["q"], 0.25);
        assert_eq!(json["motor_state"].as_array().unwrap().len(), 35);
        assert_eq!(json["imu_state"]["quaternion"].as_array().unwrap().len(), 4);
        let back: LowState = serde_json::from_value(json.clone()).unwrap();
        assert_eq!(back, s);

        let mut short = json;
        short["motor_state"].as_array_mut().unwrap().pop();
        let err = serde_json::from_value::<LowState>(short).unwrap_err().to_string();
        assert!(err.contains("invalid length 34, expected a list of 35 elements"), "{err}");
    }
}
