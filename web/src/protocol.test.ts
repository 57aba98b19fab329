import { describe, expect, it } from "vitest";
import { ProtocolError, decodeCamera, describeCameraImage, describeLocomotion, describeModel, episodeChoice, parseSequence, parseServerMessage } from "./protocol";

function cameraFrame(kind: number, id: number, t: number, jpeg: number[]): ArrayBuffer {
  const buf = new ArrayBuffer(16 + jpeg.length);
  const v = new DataView(buf);
  v.setUint8(0, kind);
  v.setUint32(4, id, true);
  v.setFloat64(8, t, true);
  new Uint8Array(buf, 16).set(jpeg);
  return buf;
}

describe("decodeCamera", () => {
  it("reads the frame id, capture time and JPEG after the 16-byte header", () => {
    const f = decodeCamera(cameraFrame(1, 4242, 1765650000.25, [0xff, 0xd8, 1, 2, 0xff, 0xd9]));
    expect(f.frameId).toBe(4242);
    expect(f.captureTime).toBe(1765650000.25);
    expect(Array.from(f.jpeg)).toEqual([0xff, 0xd8, 1, 2, 0xff, 0xd9]);
  });

  it("refuses another kind, a short frame, and a payload that is not a JPEG", () => {
    expect(() => decodeCamera(cameraFrame(2, 1, 0, [0xff, 0xd8]))).toThrow(/expected kind 1.*found 2/);
    expect(() => decodeCamera(new ArrayBuffer(10))).toThrow(/at least 18 bytes, found 10/);
    expect(() => decodeCamera(cameraFrame(1, 1, 0, [0x89, 0x50, 0x4e]))).toThrow(/not a JPEG/);
  });
});

describe("parseServerMessage", () => {
  it("accepts a tick as the server sends it", () => {
    const m = parseServerMessage(
      JSON.stringify({
        type: "tick", tick: 9, t: 0.3, run: 1, state: "running", stage: "S2", q: [0, 1], action: [0.5],
        velocity: [0.1, 0, 0], inference_ms: 8.5, lateness_ms: 0.2,
      }),
    );
    expect(m.type).toBe("tick");
    if (m.type === "tick") expect(m.stage).toBe("S2");
  });

  it("names the field that is wrong", () => {
    const bad = { type: "tick", tick: 1, t: 0, state: "running", q: [0], action: [], velocity: [0, 0] };
    expect(() => parseServerMessage(JSON.stringify(bad))).toThrow(/tick.velocity: expected 3 numbers/);
    expect(() => parseServerMessage("{nope")).toThrow(ProtocolError);
    expect(() => parseServerMessage('{"type": "mystery"}')).toThrow(/unknown message type "mystery"/);
    expect(() => parseServerMessage("[1]")).toThrow(/JSON object/);
  });

  it("accepts events, statuses, hello and errors", () => {
    expect(parseServerMessage('{"type":"event","kind":"stage_change","t":1,"tick":3,"stage":"S4","previous":"S2","source":"operator:a","detail":""}').type).toBe("event");
    expect(parseServerMessage('{"type":"status","control":{"holder":null,"you":false},"loop":{},"streams":{},"run":null}').type).toBe("status");
    expect(parseServerMessage('{"type":"hello","stage_names":["S1"],"state_names":[],"action_names":[]}').type).toBe("hello");
    expect(parseServerMessage('{"type":"error","message":"no"}').type).toBe("error");
  });
});

describe("parseSequence", () => {
  it("reads stage lists in the forms operators type", () => {
    expect(parseSequence("S1 S4 S5")).toEqual(["S1", "S4", "S5"]);
    expect(parseSequence("s1, s4,s5")).toEqual(["S1", "S4", "S5"]);
    expect(parseSequence("S1→S4→S5")).toEqual(["S1", "S4", "S5"]);
  });

  it("names the entry that is not a stage", () => {
    expect(() => parseSequence("S1 S6")).toThrow(/"S6" is not a stage/);
    expect(() => parseSequence("  ")).toThrow(/expected stages/);
  });
});

describe("describeLocomotion", () => {
  const base = { lowstate_age_ms: 2, camera_age_ms: 30, arm_phase: "off", arm_weight: 0 };
  it("says whether the FSM walks with arm control, and why not", () => {
    expect(describeLocomotion({ ...base, fsm_id: 500, fsm_mode: 0, sport_state_age_ms: 40, locomotion_refusal: null })).toBe(
      "FSM 500 (mode 0): walking, arms accepted",
    );
    expect(describeLocomotion({ ...base, fsm_id: 1, fsm_mode: 0, sport_state_age_ms: 40, locomotion_refusal: "FSM 1 is damping" })).toBe(
      "FSM 1 (mode 0): NOT READY — FSM 1 is damping",
    );
    expect(describeLocomotion({ ...base, fsm_id: null, fsm_mode: null, sport_state_age_ms: null, locomotion_refusal: "none received" })).toBe(
      "no rt/sportmodestate: NOT READY — none received",
    );
    expect(describeLocomotion(base)).toBe("—");
  });
});

describe("describeCameraImage", () => {
  const base = { lowstate_age_ms: 2, camera_age_ms: 30, arm_phase: "off", arm_weight: 0 };
  it("shows the head image the policy gets, and the whole frame when wrist cameras widen it", () => {
    expect(describeCameraImage({ ...base, camera_size: [640, 480], camera_source_size: [640, 480] })).toBe("640×480");
    expect(describeCameraImage({ ...base, camera_size: [1280, 480], camera_source_size: [2560, 480] })).toBe("1280×480 of 2560×480");
    expect(describeCameraImage({ ...base, camera_size: null })).toBe("—");
  });
});

describe("describeModel", () => {
  it("says whether a model takes the stage, its chunk, image and source, or why it cannot be used", () => {
    const base = { name: "m", path: "m.onnx", current: false, chunk_size: 100, image: "60x80", history: 1, views: ["head"] };
    expect(describeModel({ ...base, num_stages: 5, stage_names: ["S1", "S2", "S3", "S4", "S5"], source: "stageact-console" })).toBe(
      "takes the stage (5: S1 S2 S3 S4 S5) · chunk 100 · image 60x80 · stageact-console",
    );
    expect(describeModel({ ...base, num_stages: 0, views: ["head_left", "head_right"], history: 2 })).toBe(
      "no stage input (a baseline) · chunk 100 · image 60x80 × 2 views (head_left, head_right) · history 2",
    );
    expect(describeModel({ ...base, error: "input `qpos`: expected f32 [1, 29], found [1, 28]" })).toBe(
      "cannot be used: input `qpos`: expected f32 [1, 29], found [1, 28]",
    );
  });
});

describe("episodeChoice", () => {
  it("adds the door and seed the operator chose, nothing for the defaults", () => {
    expect(episodeChoice("", "")).toEqual({});
    expect(episodeChoice("no_latch", " 12 ")).toEqual({ door: "no_latch", episode_seed: 12 });
    expect(episodeChoice("latched", "")).toEqual({ door: "latched" });
  });
  it("names what is wrong with a bad seed", () => {
    expect(() => episodeChoice("", "-3")).toThrow('episode seed: expected a whole number ≥ 0 (blank = the next), found "-3"');
    expect(() => episodeChoice("", "1.5")).toThrow(/episode seed/);
  });
});
