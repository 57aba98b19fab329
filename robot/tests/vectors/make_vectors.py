#!/usr/bin/env python3
"""Writes the CDR test vectors in this folder with an implementation independent of ours.

The messages are serialised by Eclipse Cyclone DDS's Python binding (`pip install cyclonedds`);
the IDL classes below are declared by hand from the public field lists of the Unitree hg and
unitree_api messages (all @final, so XCDR1). The LowCmd_/LowState_ CRC is computed here too, from
the C struct packing and the bitwise algorithm, so the Rust side can check its own CRC against it.

Every field gets a distinct, non-trivial value from the formulas below (floats are exact in f32);
`robot/tests/cdr_vectors.rs` repeats the formulas and checks the decoded fields against them.

Regenerate (from the repository root):

    /work/venv/bin/pip install cyclonedds   # any venv with cyclonedds
    /work/venv/bin/python robot/tests/vectors/make_vectors.py
"""

import json
import struct
import sys
from dataclasses import dataclass
from pathlib import Path

import cyclonedds.idl as idl
import cyclonedds.idl.annotations as annotate
import cyclonedds.idl.types as t
from cyclonedds.idl._support import Endianness

OUT = Path(__file__).resolve().parent

# --- IDL: unitree_hg ------------------------------------------------------------------------


@dataclass
@annotate.final
class MotorCmd_(idl.IdlStruct, typename="unitree_hg.msg.dds_.MotorCmd_"):
    mode: t.uint8
    q: t.float32
    dq: t.float32
    tau: t.float32
    kp: t.float32
    kd: t.float32
    reserve: t.uint32


@dataclass
@annotate.final
class MotorState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.MotorState_"):
    mode: t.uint8
    q: t.float32
    dq: t.float32
    ddq: t.float32
    tau_est: t.float32
    temperature: t.array[t.int16, 2]
    vol: t.float32
    sensor: t.array[t.uint32, 2]
    motorstate: t.uint32
    reserve: t.array[t.uint32, 4]


@dataclass
@annotate.final
class IMUState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.IMUState_"):
    quaternion: t.array[t.float32, 4]
    gyroscope: t.array[t.float32, 3]
    accelerometer: t.array[t.float32, 3]
    rpy: t.array[t.float32, 3]
    temperature: t.int16


@dataclass
@annotate.final
class LowCmd_(idl.IdlStruct, typename="unitree_hg.msg.dds_.LowCmd_"):
    mode_pr: t.uint8
    mode_machine: t.uint8
    motor_cmd: t.array[MotorCmd_, 35]
    reserve: t.array[t.uint32, 4]
    crc: t.uint32


@dataclass
@annotate.final
class LowState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.LowState_"):
    version: t.array[t.uint32, 2]
    mode_pr: t.uint8
    mode_machine: t.uint8
    tick: t.uint32
    imu_state: IMUState_
    motor_state: t.array[MotorState_, 35]
    wireless_remote: t.array[t.uint8, 40]
    reserve: t.array[t.uint32, 4]
    crc: t.uint32


@dataclass
@annotate.final
class PressSensorState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.PressSensorState_"):
    pressure: t.array[t.float32, 12]
    temperature: t.array[t.float32, 12]
    lost: t.uint32
    reserve: t.uint32


@dataclass
@annotate.final
class HandCmd_(idl.IdlStruct, typename="unitree_hg.msg.dds_.HandCmd_"):
    motor_cmd: t.sequence[MotorCmd_]
    reserve: t.array[t.uint32, 4]


@dataclass
@annotate.final
class HandState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.HandState_"):
    motor_state: t.sequence[MotorState_]
    press_sensor_state: t.sequence[PressSensorState_]
    imu_state: IMUState_
    power_v: t.float32
    power_a: t.float32
    system_v: t.float32
    device_v: t.float32
    error: t.array[t.uint32, 2]
    reserve: t.array[t.uint32, 2]


@dataclass
@annotate.final
class SportModeState_(idl.IdlStruct, typename="unitree_hg.msg.dds_.SportModeState_"):
    fsm_id: t.uint32
    fsm_mode: t.uint32
    task_id: t.uint32
    task_time: t.float32


# --- IDL: unitree_api -----------------------------------------------------------------------


@dataclass
@annotate.final
class RequestIdentity_(idl.IdlStruct, typename="unitree_api.msg.dds_.RequestIdentity_"):
    id: t.int64
    api_id: t.int64


@dataclass
@annotate.final
class RequestLease_(idl.IdlStruct, typename="unitree_api.msg.dds_.RequestLease_"):
    id: t.int64


@dataclass
@annotate.final
class RequestPolicy_(idl.IdlStruct, typename="unitree_api.msg.dds_.RequestPolicy_"):
    priority: t.int32
    noreply: bool


@dataclass
@annotate.final
class RequestHeader_(idl.IdlStruct, typename="unitree_api.msg.dds_.RequestHeader_"):
    identity: RequestIdentity_
    lease: RequestLease_
    policy: RequestPolicy_


@dataclass
@annotate.final
class Request_(idl.IdlStruct, typename="unitree_api.msg.dds_.Request_"):
    header: RequestHeader_
    parameter: str
    binary: t.sequence[t.uint8]


@dataclass
@annotate.final
class ResponseStatus_(idl.IdlStruct, typename="unitree_api.msg.dds_.ResponseStatus_"):
    code: t.int32


@dataclass
@annotate.final
class ResponseHeader_(idl.IdlStruct, typename="unitree_api.msg.dds_.ResponseHeader_"):
    identity: RequestIdentity_
    status: ResponseStatus_


@dataclass
@annotate.final
class Response_(idl.IdlStruct, typename="unitree_api.msg.dds_.Response_"):
    header: ResponseHeader_
    data: str
    binary: t.sequence[t.uint8]


# --- CRC over the C struct layout ------------------------------------------------------------

LOWCMD_C = "<2B2x" + "B3x5fI" * 35 + "5I"
LOWSTATE_C = "<2I2B2xI" + "13fh2x" + "B3x4f2hf7I" * 35 + "40B5I"


def crc32_core(words: list[int]) -> int:
    """Unitree's CRC-32: poly 0x04C11DB7, init all ones, each word MSB first, bit by bit."""
    crc = 0xFFFFFFFF
    for data in words:
        for bit in range(31, -1, -1):
            top = crc & 0x80000000
            crc = (crc << 1) & 0xFFFFFFFF
            if top:
                crc ^= 0x04C11DB7
            if (data >> bit) & 1:
                crc ^= 0x04C11DB7
    return crc


def crc_of_packed(packed: bytes) -> int:
    n = len(packed) // 4 - 1  # every word but the trailing crc
    return crc32_core(list(struct.unpack(f"<{n}I", packed[: 4 * n])))


def lowcmd_crc(m: LowCmd_) -> int:
    vals: list = [m.mode_pr, m.mode_machine]
    for c in m.motor_cmd:
        vals += [c.mode, c.q, c.dq, c.tau, c.kp, c.kd, c.reserve]
    vals += list(m.reserve) + [0]
    packed = struct.pack(LOWCMD_C, *vals)
    assert len(packed) == 1004
    return crc_of_packed(packed)


def lowstate_crc(m: LowState_) -> int:
    imu = m.imu_state
    vals: list = [*m.version, m.mode_pr, m.mode_machine, m.tick]
    vals += [*imu.quaternion, *imu.gyroscope, *imu.accelerometer, *imu.rpy, imu.temperature]
    for s in m.motor_state:
        vals += [s.mode, s.q, s.dq, s.ddq, s.tau_est, *s.temperature, s.vol, *s.sensor, s.motorstate, *s.reserve]
    vals += [*m.wireless_remote, *m.reserve, 0]
    packed = struct.pack(LOWSTATE_C, *vals)
    assert len(packed) == 2092
    return crc_of_packed(packed)


# --- Samples (the formulas cdr_vectors.rs repeats) --------------------------------------------


def motor_cmd_hg(k: int) -> MotorCmd_:
    return MotorCmd_(
        mode=k + 1, q=0.25 * k - 4.0, dq=0.125 * k - 0.5, tau=1.5 - 0.25 * k, kp=40.0 + k, kd=0.5 + 0.0625 * k,
        reserve=0x01000000 + k,
    )


def motor_state_hg(k: int) -> MotorState_:
    return MotorState_(
        mode=k + 1, q=0.5 * k - 3.25, dq=0.25 * k + 0.125, ddq=-0.0625 * k - 1.0, tau_est=10.5 - k,
        temperature=[20 + k, -(k + 1)], vol=24.0 + 0.125 * k, sensor=[1000 + k, 2000000 + k],
        motorstate=0x100 * k + 7, reserve=[3000000 + 4 * k + 1, 3000000 + 4 * k + 2, 3000000 + 4 * k + 3, 3000000 + 4 * k + 4],
    )


def imu(scale: float) -> IMUState_:
    return IMUState_(
        quaternion=[0.5 * scale, -0.5 * scale, 0.25 * scale, -0.75 * scale],
        gyroscope=[0.125 * scale, -1.5 * scale, 2.75 * scale],
        accelerometer=[-9.8125 * scale, 0.0625 * scale, 3.5 * scale],
        rpy=[0.375 * scale, -0.625 * scale, 1.875 * scale],
        temperature=int(-12 * scale),
    )


def press_sensor(j: int) -> PressSensorState_:
    return PressSensorState_(
        pressure=[100.0 * j + i + 0.5 for i in range(12)], temperature=[30.0 + j + 0.25 * i for i in range(12)],
        lost=j + 1, reserve=100 + j,
    )


def low_state() -> LowState_:
    m = LowState_(
        version=[0x01020304, 0xA0B0C0D0], mode_pr=1, mode_machine=5, tick=123456789, imu_state=imu(1.0),
        motor_state=[motor_state_hg(k) for k in range(35)], wireless_remote=bytes((7 * i + 3) % 256 for i in range(40)),
        reserve=[0xDEADBEEF, 1, 0xFFFFFFFF, 0x80000000], crc=0,
    )
    m.crc = lowstate_crc(m)
    return m


def low_cmd() -> LowCmd_:
    m = LowCmd_(mode_pr=1, mode_machine=5, motor_cmd=[motor_cmd_hg(k) for k in range(35)], reserve=[7, 8, 9, 0xFFFFFFFE], crc=0)
    m.crc = lowcmd_crc(m)
    return m


def zero_cmd() -> MotorCmd_:
    return MotorCmd_(mode=0, q=0.0, dq=0.0, tau=0.0, kp=0.0, kd=0.0, reserve=0)


def low_cmd_reference(which: str) -> LowCmd_:
    """The three CRC vectors of the interface note (section 2.7)."""
    cmds = [zero_cmd() for _ in range(35)]
    mode_machine = 0
    if which == "gains":
        mode_machine = 5
        for k in range(29):
            cmds[k] = MotorCmd_(mode=1, q=0.0, dq=0.0, tau=0.0, kp=40.0, kd=1.0, reserve=0)
    elif which == "weight":
        cmds[29] = MotorCmd_(mode=0, q=1.0, dq=0.0, tau=0.0, kp=0.0, kd=0.0, reserve=0)
    m = LowCmd_(mode_pr=0, mode_machine=mode_machine, motor_cmd=cmds, reserve=[0, 0, 0, 0], crc=0)
    m.crc = lowcmd_crc(m)
    return m


def hand_cmd() -> HandCmd_:
    cmds = [
        MotorCmd_(mode=k | 0x10, q=0.25 * k - 1.0, dq=-0.125 * k, tau=0.0625 * k + 0.5, kp=1.5 + k, kd=0.25 + 0.125 * k, reserve=77 + k)
        for k in range(7)
    ]
    return HandCmd_(motor_cmd=cmds, reserve=[0x11, 0x22, 0x33, 0x44])


def hand_state(sensors: int) -> HandState_:
    return HandState_(
        motor_state=[motor_state_hg(k + 40) for k in range(7)], press_sensor_state=[press_sensor(j) for j in range(sensors)],
        imu_state=imu(2.0), power_v=24.5, power_a=1.25, system_v=5.125, device_v=3.375, error=[0xE1, 0xE2], reserve=[0xAB, 0xCD],
    )


def request(binary: list) -> Request_:
    parameter = json.dumps({"velocity": [0.3, 0.0, -0.2], "duration": 1.0})
    header = RequestHeader_(
        identity=RequestIdentity_(id=1234567890123456789, api_id=7105), lease=RequestLease_(id=-42),
        policy=RequestPolicy_(priority=3, noreply=True),
    )
    return Request_(header=header, parameter=parameter, binary=binary)


def response() -> Response_:
    header = ResponseHeader_(identity=RequestIdentity_(id=-987654321012, api_id=7001), status=ResponseStatus_(code=-3))
    return Response_(header=header, data='{"data": 500}', binary=[9, 8, 7, 6, 5])


# --- Output -------------------------------------------------------------------------------------

BE = Endianness.Big
LE = Endianness.Little


def main() -> int:
    # The CRC implementation must reproduce the note's published vectors first.
    for which, want in (("zero", 0xFE172F9F), ("gains", 0x9F6BDEC3), ("weight", 0xC6E5768D)):
        got = low_cmd_reference(which).crc
        assert got == want, f"crc vector {which}: got {got:#010x}, want {want:#010x}"

    vectors = {
        "lowstate.cdr": (low_state(), LE, 2092),
        "lowstate_be.cdr": (low_state(), BE, 2092),
        "lowcmd.cdr": (low_cmd(), LE, 1004),
        "lowcmd_zero.cdr": (low_cmd_reference("zero"), LE, 1004),
        "lowcmd_gains.cdr": (low_cmd_reference("gains"), LE, 1004),
        "lowcmd_weight.cdr": (low_cmd_reference("weight"), LE, 1004),
        "motorcmd.cdr": (motor_cmd_hg(3), LE, None),
        "motorstate.cdr": (motor_state_hg(5), LE, None),
        "imustate.cdr": (imu(1.0), LE, 58),
        "presssensorstate.cdr": (press_sensor(4), LE, None),
        "handcmd.cdr": (hand_cmd(), LE, 220),
        "handstate.cdr": (hand_state(9), LE, 4 + 488 + 104 * 9),
        "handstate_m7.cdr": (hand_state(7), LE, 1220),
        "handstate_be.cdr": (hand_state(9), BE, 4 + 488 + 104 * 9),
        "handstate_empty.cdr": (HandState_([], [], imu(0.5), 0.0, 0.0, 0.0, 0.0, [0, 0], [0, 0]), LE, None),
        "sportmodestate.cdr": (SportModeState_(fsm_id=500, fsm_mode=2, task_id=7, task_time=1.75), LE, 20),
        "request.cdr": (request([0xDE, 0xAD, 0x01]), LE, None),
        "request_set_velocity.cdr": (request([]), LE, 92),
        "request_be.cdr": (request([0xDE, 0xAD, 0x01]), BE, None),
        "response.cdr": (response(), LE, None),
    }
    for name, (sample, endian, size) in vectors.items():
        data = sample.serialize(endianness=endian)
        if size is not None:
            assert len(data) == size, f"{name}: {len(data)} bytes, expected {size}"
        assert type(sample).deserialize(data) == sample, f"{name}: cyclonedds round trip differs"
        (OUT / name).write_bytes(data)
        print(f"{name:26} {len(data):5} B  header {data[:4].hex(' ')}")
    print(f"lowstate crc {low_state().crc:#010x}, lowcmd crc {low_cmd().crc:#010x}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
