// The server's text messages as the Rust side serialises them (`server/src/http/messages.rs`
// writes `fixtures/server-messages.json` and fails when it is stale): each parses with the page's
// parser and carries every field the page reads, with the type the page expects.
import { describe, expect, it } from "vitest";
import fixture from "./fixtures/server-messages.json";
import { Hello, ServerEvent, Status, Tick, describeCameraImage, describeLocomotion, describeModel, parseServerMessage } from "./protocol";

const messages = (fixture as unknown[]).map((m) => parseServerMessage(JSON.stringify(m)));
const of = <T>(type: string): T => {
  const m = messages.find((x) => x.type === type);
  expect(m, `a ${type} in the fixture`).toBeDefined();
  return m as unknown as T;
};

describe("the server's messages, from the Rust side", () => {
  it("are one of each kind the page handles, and every one parses", () => {
    expect(messages.map((m) => m.type).sort()).toEqual(["error", "event", "hello", "status", "tick"]);
  });

  it("hello: the model, its names and the models on offer", () => {
    const h = of<Hello>("hello");
    expect(typeof h.client_id).toBe("number");
    expect(["controller", "viewer"]).toContain(h.role);
    expect(h.simulator).toBe(true);
    expect(typeof h.model.path).toBe("string");
    expect(typeof h.model.chunk_size).toBe("number");
    expect(h.model.num_stages).toBe(5);
    expect(h.stage_names).toEqual(["S1", "S2", "S3", "S4", "S5"]);
    expect(h.action_names.every((a) => typeof a === "string")).toBe(true);
    expect(h.joint_names.length).toBeGreaterThan(0);
    const current = h.models?.find((m) => m.current);
    expect(current?.name).toBe("stageact_door");
    expect(describeModel(current!)).toBe("takes the stage (5: S1 S2 S3 S4 S5) · chunk 100 · image 60x80 · stageact-console");
  });

  it("status: the run, the lease, the loop and the streams", () => {
    const s = of<Status>("status");
    expect(s.control.holder).toEqual({ id: 3, name: "alice" });
    expect(s.control.you).toBe(true);
    expect(s.viewers).toBe(2);
    expect(s.run?.state).toBe("finished");
    expect(s.run?.end?.result).toBe("aborted");
    expect(s.run?.end?.reason).toBe("aborted by alice");
    expect(typeof s.run?.elapsed_s).toBe("number");
    for (const k of ["hz", "ticks", "overruns", "tick_p99_ms", "inference_ms", "starved"] as const) {
      expect(typeof s.loop[k], `loop.${k}`).toBe("number");
    }
    expect(typeof s.streams.arm_phase).toBe("string");
    expect(typeof s.streams.arm_weight).toBe("number");
    expect(describeLocomotion(s.streams)).toBe("FSM 500 (mode 0): walking, arms accepted");
    expect(describeCameraImage(s.streams)).toBe("640×480");
    expect(s.recorder?.dropped).toBe(0);
    expect(s.recorder?.error).toBeNull();
  });

  it("tick: the state, the stage, the action in the model's order and the velocity sent", () => {
    const t = of<Tick>("tick");
    expect(t.state).toBe("running");
    expect(t.stage).toBe("S1");
    expect(t.q.length).toBe(29);
    expect(t.action.length).toBe(32);
    expect(t.action[31]).toBe(0.25);
    expect(t.velocity).toEqual([0.1, 0, -0.2]);
    expect(typeof t.inference_ms).toBe("number");
    expect(typeof t.lateness_ms).toBe("number");
  });

  it("event: the kind, the stage change and who made it", () => {
    const e = of<ServerEvent>("event");
    expect(e.kind).toBe("stage_change");
    expect([e.previous, e.stage]).toEqual(["S1", "S4"]);
    expect(e.source).toBe("operator:alice");
    expect(e.run).toBe(7);
  });
});
