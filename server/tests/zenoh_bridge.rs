//! The Zenoh bridge end to end, in process: a "robot" session listening on
//! `tcp/127.0.0.1:<port>` publishes `rt/lowstate` and the Dex-3 states as CDR and answers
//! LocoClient requests; the console's [`ZenohRobot`] connects to it. Checks that state reaches the
//! observation snapshot, that commands appear on `rt/arm_sdk`, `rt/dex3/*/cmd` and
//! `rt/api/sport/request` with the right bytes and CRC, that the weight ramps up and down, that
//! ages grow when a stream stops, that bad samples are counted, and that nothing else — in
//! particular `rt/lowcmd` — is ever published.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use stageact_server::bridge::rpc::parse_set_velocity;
use stageact_server::bridge::{
    ArmConfig, ArmPhase, BridgeConfig, Command, Keys, Observation, Robot, SessionOptions, ZenohRobot, remote_stop_chord,
};
use stageact_server::robot::{
    HandCmd, HandState, LowCmd, LowState, Message, MotorState, Request, Response, ResponseHeader, ResponseStatus,
};
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Everything the robot side received, in order.
type Inbox = Arc<Mutex<Vec<(String, Vec<u8>, Instant)>>>;

fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < timeout, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn lowstate(tick: u32) -> Vec<u8> {
    let mut s = LowState { mode_machine: 5, tick, ..LowState::default() };
    for (i, m) in s.motor_state.iter_mut().enumerate() {
        m.q = 0.01 * i as f32;
        m.dq = -0.001 * i as f32;
        m.tau_est = 0.1;
    }
    s.motor_state[18].q = 0.5; // left elbow
    s.wireless_remote[2] = 0x20;
    let mut out = Vec::new();
    s.encode_with_crc(&mut out);
    out
}

/// [`lowstate`] with B held too: L2+B, the remote's stop chord.
fn lowstate_with_stop_chord(tick: u32) -> Vec<u8> {
    let mut s = LowState::decode(&lowstate(tick)).unwrap();
    s.wireless_remote[3] = 0x02; // B (bit 9); L2 (bit 5) is already held
    let mut out = Vec::new();
    s.encode_with_crc(&mut out);
    out
}

fn hand_state(q0: f32) -> Vec<u8> {
    let h = HandState {
        motor_state: (0..7).map(|i| MotorState { q: q0 + 0.01 * i as f32, ..MotorState::default() }).collect(),
        ..HandState::default()
    };
    h.to_bytes()
}

fn received(inbox: &Inbox, key: &str) -> Vec<Vec<u8>> {
    inbox.lock().unwrap().iter().filter(|(k, _, _)| k == key).map(|(_, b, _)| b.clone()).collect()
}

#[test]
fn state_in_commands_out_over_two_zenoh_sessions() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let robot: Session = SessionOptions::listen_on(&endpoint).open().unwrap();
    let console: Session = SessionOptions::connect_to(&endpoint).open().unwrap();
    let keys = Keys::new(None).unwrap();

    // The robot side: record everything published anywhere, answer sport requests.
    let inbox: Inbox = Arc::new(Mutex::new(Vec::new()));
    let sink = Arc::clone(&inbox);
    let _all = robot
        .declare_subscriber("**")
        .callback(move |s: Sample| {
            sink.lock().unwrap().push((s.key_expr().to_string(), s.payload().to_bytes().to_vec(), Instant::now()))
        })
        .wait()
        .unwrap();
    let responder = robot.declare_publisher(keys.sport_response.clone()).wait().unwrap();
    let answered = Arc::new(AtomicBool::new(true));
    let answer = Arc::clone(&answered);
    let _rpc = robot
        .declare_subscriber(keys.sport_request.clone())
        .callback(move |s: Sample| {
            let req = Request::decode(&s.payload().to_bytes()).unwrap();
            if answer.load(Ordering::Relaxed) {
                let resp = Response {
                    header: ResponseHeader { identity: req.header.identity, status: ResponseStatus { code: 0 } },
                    ..Response::default()
                };
                responder.put(resp.to_bytes()).wait().unwrap();
            }
        })
        .wait()
        .unwrap();

    // The robot publishes its state at ~200 Hz, from when it is told to start (after the bridge
    // has been asked to engage without state) until told to stop.
    let publishing = Arc::new(AtomicBool::new(true));
    let started = Arc::new(AtomicBool::new(false));
    let state_pub = {
        let keys = keys.clone();
        let robot = robot.clone();
        let publishing = Arc::clone(&publishing);
        let started = Arc::clone(&started);
        std::thread::Builder::new()
            .name("fake-robot".into())
            .spawn(move || {
                let low = robot.declare_publisher(keys.lowstate.clone()).wait().unwrap();
                let left = robot.declare_publisher(keys.hand_state[0].clone()).wait().unwrap();
                let right = robot.declare_publisher(keys.hand_state[1].clone()).wait().unwrap();
                let mut tick = 0;
                while !started.load(Ordering::Acquire) {
                    std::thread::sleep(Duration::from_millis(2));
                }
                while publishing.load(Ordering::Relaxed) {
                    tick += 1;
                    low.put(lowstate(tick)).wait().unwrap();
                    left.put(hand_state(-0.2)).wait().unwrap();
                    right.put(hand_state(0.3)).wait().unwrap();
                    std::thread::sleep(Duration::from_millis(5));
                }
            })
            .unwrap()
    };

    let cfg = BridgeConfig {
        arm: ArmConfig {
            ramp_up: Duration::from_millis(200),
            ramp_down: Duration::from_millis(200),
            ..ArmConfig::default()
        },
        ..BridgeConfig::default()
    };
    let bridge = ZenohRobot::start(&console, &keys, cfg).unwrap();
    let mut obs = Observation::default();

    // Before any state (the robot has not started publishing), engaging is refused with a reason.
    bridge.observe(Instant::now(), &mut obs);
    assert!(obs.lowstate_age.is_none(), "no state has been published yet");
    let e = bridge.engage().unwrap_err().to_string();
    assert!(e.contains("rt/lowstate"), "{e}");
    started.store(true, Ordering::Release);

    // State reaches the snapshot.
    wait_for("rt/lowstate in the observation", Duration::from_secs(10), || {
        bridge.observe(Instant::now(), &mut obs);
        obs.lowstate_age.is_some() && obs.hand_age.iter().all(Option::is_some)
    });
    // Ages are measured at the time the caller passes (the control loop's tick), not read here.
    let age = obs.lowstate_age.unwrap();
    let mut later = Observation::default();
    bridge.observe(Instant::now() + Duration::from_secs(3), &mut later);
    let later_age = later.lowstate_age.unwrap();
    assert!(
        later_age >= age + Duration::from_secs(3) && later_age < age + Duration::from_secs(4),
        "{age:?} then {later_age:?}"
    );
    assert_eq!(obs.mode_machine, 5);
    assert_eq!(obs.body_q[18], 0.5);
    assert!((obs.body_q[3] - 0.03).abs() < 1e-6);
    assert!((obs.body_dq[3] + 0.003).abs() < 1e-6);
    assert_eq!(obs.body_tau[0], 0.1);
    assert_eq!(obs.wireless_remote[2], 0x20);
    assert!((obs.hand_q[0][1] + 0.19).abs() < 1e-6 && (obs.hand_q[1][0] - 0.3).abs() < 1e-6);
    assert!(obs.lowstate_age.unwrap() < Duration::from_millis(500));
    assert_eq!(obs.arm_phase, ArmPhase::Released);
    assert!(received(&inbox, &keys.arm_sdk).is_empty(), "nothing on rt/arm_sdk before engaging");

    // Engage: the weight ramps 0 → 1 from the measured pose; every sample has a valid CRC.
    bridge.engage().unwrap();
    wait_for("the weight to reach 1", Duration::from_secs(5), || {
        bridge.observe(Instant::now(), &mut obs);
        obs.arm_phase == ArmPhase::Engaged
    });
    std::thread::sleep(Duration::from_millis(50));
    let arm: Vec<LowCmd> =
        received(&inbox, &keys.arm_sdk).iter().map(|b| LowCmd::decode_checked(b).expect("CRC valid")).collect();
    assert!(arm.len() >= 40, "about 250 Hz for 200 ms: {}", arm.len());
    let weights: Vec<f32> = arm.iter().map(|c| c.motor_cmd[29].q).collect();
    assert!(weights[0] > 0.0 && weights[0] < 0.1, "starts near 0: {}", weights[0]);
    assert!(weights.windows(2).all(|w| w[1] >= w[0]), "ramps monotonically");
    assert_eq!(*weights.last().unwrap(), 1.0);
    assert!(arm.iter().all(|c| c.mode_machine == 5), "mode_machine copied from the state");
    assert_eq!(arm[0].motor_cmd[18].q, 0.5, "starts at the measured elbow angle: no jump");
    assert_eq!((arm[0].motor_cmd[18].mode, arm[0].motor_cmd[18].kp), (1, 80.0));
    assert_eq!((arm[0].motor_cmd[0].mode, arm[0].motor_cmd[0].kp), (0, 0.0), "legs not commanded");
    let bytes = &received(&inbox, &keys.arm_sdk)[0];
    assert_eq!(bytes.len(), 1004);
    assert_eq!(&bytes[..4], &[0, 1, 0, 0]);

    // Hands are held at their measured pose, at ~100 Hz, mode = slot | 0x10.
    let left: Vec<HandCmd> = received(&inbox, &keys.hand_cmd[0]).iter().map(|b| HandCmd::decode(b).unwrap()).collect();
    assert!(left.len() >= 10, "{}", left.len());
    assert!(received(&inbox, &keys.hand_cmd[0]).iter().all(|b| b.len() == 220));
    for (slot, m) in left[0].motor_cmd.iter().enumerate() {
        assert_eq!(m.mode, slot as u8 | 0x10);
        assert!((m.q - (-0.2 + 0.01 * slot as f32)).abs() < 1e-6);
    }

    // A command: arm target moves under the velocity limit; hands; one SetVelocity per command.
    let mut cmd = Command { body_q: obs.body_q, ..Command::default() };
    cmd.body_q[18] = 0.6;
    cmd.hand_q = [[-0.1; 7], [0.2; 7]];
    cmd.hand_q[0][2] = 0.5;
    cmd.velocity = [0.2, 0.0, -0.1];
    let t_cmd = Instant::now();
    bridge.command(&cmd);
    wait_for("the SetVelocity request", Duration::from_secs(5), || {
        received(&inbox, &keys.sport_request).iter().any(|b| {
            let r = Request::decode(b).unwrap();
            parse_set_velocity(&r.parameter).unwrap().0 == [0.2, 0.0, -0.1]
        })
    });
    let first_request_at =
        inbox.lock().unwrap().iter().find(|(k, _, t)| k == &keys.sport_request && *t >= t_cmd).unwrap().2;
    assert!(first_request_at - t_cmd < Duration::from_millis(100), "sent at once, not at the next 250 Hz slot");
    wait_for("the response to be matched", Duration::from_secs(5), || bridge.stats().responses_ok >= 1);
    wait_for("the elbow to reach its target", Duration::from_secs(5), || {
        received(&inbox, &keys.arm_sdk).last().is_some_and(|b| LowCmd::decode(b).unwrap().motor_cmd[18].q == 0.6)
    });
    let arm: Vec<LowCmd> = received(&inbox, &keys.arm_sdk).iter().map(|b| LowCmd::decode(b).unwrap()).collect();
    let steps: Vec<f32> = arm.windows(2).map(|w| (w[1].motor_cmd[18].q - w[0].motor_cmd[18].q).abs()).collect();
    let max_step = steps.iter().copied().fold(0.0, f32::max);
    assert!(max_step <= 4.0 * 0.004 + 1e-6, "velocity-limited: {max_step}");
    let r = Request::decode(&received(&inbox, &keys.sport_request)[0]).unwrap();
    assert_eq!(r.header.identity.api_id, 7105);
    assert_eq!(parse_set_velocity(&r.parameter).unwrap().1, 0.3, "short duration: the robot-side dead-man");
    wait_for("the hand target", Duration::from_secs(5), || {
        received(&inbox, &keys.hand_cmd[0]).last().is_some_and(|b| HandCmd::decode(b).unwrap().motor_cmd[2].q == 0.5)
    });
    // Not answered → counted as unanswered after the timeout; an unknown id → unmatched.
    answered.store(false, Ordering::Relaxed);
    bridge.command(&cmd);
    let bogus = Response {
        header: ResponseHeader {
            identity: stageact_server::robot::RequestIdentity { id: 7, api_id: 7105 },
            ..Default::default()
        },
        ..Response::default()
    };
    robot.put(keys.sport_response.clone(), bogus.to_bytes()).wait().unwrap();
    wait_for("unmatched response", Duration::from_secs(5), || bridge.stats().responses_unmatched >= 1);
    wait_for("unanswered request", Duration::from_secs(5), || bridge.stats().requests_unanswered >= 1);

    // Bad samples: truncated, wrong CRC, wrong header, random bytes → counted, state unchanged.
    publishing.store(false, Ordering::Relaxed);
    state_pub.join().unwrap();
    // Samples already on the wire still arrive (a loaded machine delivers them late): wait until
    // the count has settled for 200 ms.
    let mut settled = (bridge.stats().lowstate.received, Instant::now());
    wait_for("the state stream to settle", Duration::from_secs(10), || {
        let n = bridge.stats().lowstate.received;
        if n != settled.0 {
            settled = (n, Instant::now());
        }
        settled.1.elapsed() > Duration::from_millis(200)
    });
    let before = bridge.stats();
    let good = lowstate(99);
    let mut bad_crc = good.clone();
    bad_crc[100] ^= 0xff;
    let mut bad_header = good.clone();
    bad_header[1] = 7;
    for bad in [&good[..500], &bad_crc[..], &bad_header[..], &[0x5a; 37][..]] {
        robot.put(keys.lowstate.clone(), bad.to_vec()).wait().unwrap();
    }
    let mut absurd = HandState { motor_state: vec![MotorState::default(); 7], ..HandState::default() }.to_bytes();
    absurd[4..8].copy_from_slice(&u32::MAX.to_le_bytes()); // sequence length 4 billion
    robot.put(keys.hand_state[0].clone(), absurd).wait().unwrap();
    wait_for("bad samples to be counted", Duration::from_secs(5), || {
        let s = bridge.stats();
        s.lowstate.crc_errors > before.lowstate.crc_errors
            && s.lowstate.decode_errors >= before.lowstate.decode_errors + 3
            && s.hand_state[0].decode_errors > before.hand_state[0].decode_errors
    });
    assert_eq!(bridge.stats().lowstate.received, before.lowstate.received, "no bad sample applied");

    // Ages grow once the state stops.
    bridge.observe(Instant::now(), &mut obs);
    let a0 = obs.lowstate_age.unwrap();
    std::thread::sleep(Duration::from_millis(300));
    bridge.observe(Instant::now(), &mut obs);
    assert!(obs.lowstate_age.unwrap() >= a0 + Duration::from_millis(300));
    assert!(obs.hand_age[1].unwrap() >= Duration::from_millis(300));

    // Stop: an explicit StopMove at once, the arms hold the measured pose, commands are ignored.
    let n_req = received(&inbox, &keys.sport_request).len();
    bridge.stop();
    wait_for("StopMove", Duration::from_secs(5), || received(&inbox, &keys.sport_request).len() > n_req);
    let stop = Request::decode(&received(&inbox, &keys.sport_request)[n_req]).unwrap();
    assert_eq!(parse_set_velocity(&stop.parameter).unwrap().0, [0.0; 3]);
    wait_for("the arm to return to the measured pose", Duration::from_secs(5), || {
        received(&inbox, &keys.arm_sdk).last().is_some_and(|b| LowCmd::decode(b).unwrap().motor_cmd[18].q == 0.5)
    });
    bridge.command(&cmd);
    assert_eq!(bridge.stats().commands_ignored, 1);
    assert!(bridge.stats().stop_sent >= 1);

    // Release: the weight ramps to 0, then rt/arm_sdk and the hands go quiet.
    bridge.release();
    wait_for("release", Duration::from_secs(5), || {
        bridge.observe(Instant::now(), &mut obs);
        obs.arm_phase == ArmPhase::Released
    });
    std::thread::sleep(Duration::from_millis(100));
    let arm = received(&inbox, &keys.arm_sdk);
    assert_eq!(LowCmd::decode(arm.last().unwrap()).unwrap().motor_cmd[29].q, 0.0, "last sample: weight 0");
    let zeros = arm.iter().rev().take_while(|b| LowCmd::decode(b).unwrap().motor_cmd[29].q == 0.0).count();
    assert!(zeros >= 2, "weight 0 is repeated at the end (one may be dropped on the way): {zeros}");
    let n_arm = arm.len();
    let n_hand = received(&inbox, &keys.hand_cmd[1]).len();
    std::thread::sleep(Duration::from_millis(100));
    assert_eq!(received(&inbox, &keys.arm_sdk).len(), n_arm, "quiet after release");
    assert_eq!(received(&inbox, &keys.hand_cmd[1]).len(), n_hand);

    // Only the four command keys were ever published by the console; never rt/lowcmd.
    let console_keys = [&keys.arm_sdk, &keys.hand_cmd[0], &keys.hand_cmd[1], &keys.sport_request];
    let robot_keys = [&keys.lowstate, &keys.hand_state[0], &keys.hand_state[1], &keys.sport_response];
    for (k, _, _) in inbox.lock().unwrap().iter() {
        assert!(console_keys.contains(&k) || robot_keys.contains(&k), "unexpected key {k}");
    }
    assert!(received(&inbox, &keys.lowcmd).is_empty());
    let s = bridge.stats();
    assert_eq!(s.put_errors, 0);
    // Command publishers drop rather than queue under congestion (a loaded CI machine can lose a
    // few samples on loopback); the bridge counts what it sent.
    let sent = s.arm_sdk_sent as usize;
    assert!(sent >= n_arm && n_arm * 100 >= sent * 95, "sent {sent}, received {n_arm}");

    // Dropping an engaged bridge — the console's exit on every path: Ctrl-C, SIGTERM, an error —
    // stops walking and ramps the weight to 0 before the stream ends, never cuts it at 1.
    // (The robot publishes its state again: engaging needs a fresh one.)
    let low = robot.declare_publisher(keys.lowstate.clone()).wait().unwrap();
    wait_for("a fresh rt/lowstate", Duration::from_secs(5), || {
        low.put(lowstate(10_000)).wait().unwrap();
        std::thread::sleep(Duration::from_millis(5));
        bridge.engage().is_ok()
    });
    wait_for("engaged again", Duration::from_secs(5), || {
        low.put(lowstate(10_001)).wait().unwrap();
        bridge.observe(Instant::now(), &mut obs);
        obs.arm_phase == ArmPhase::Engaged
    });

    // The remote's stop chord (L2+B) stops the robot from the state callback: a zero SetVelocity
    // goes out at once and the policy's commands are ignored until the next engage.
    let ignored = bridge.stats().commands_ignored;
    let t_chord = Instant::now();
    low.put(lowstate_with_stop_chord(10_002)).wait().unwrap();
    wait_for("the remote stop", Duration::from_secs(5), || bridge.stats().remote_stops == 1);
    wait_for("a zero SetVelocity after the chord", Duration::from_secs(5), || {
        inbox.lock().unwrap().iter().any(|(k, b, t)| {
            k == &keys.sport_request
                && *t >= t_chord
                && parse_set_velocity(&Request::decode(b).unwrap().parameter).unwrap().0 == [0.0; 3]
        })
    });
    bridge.observe(Instant::now(), &mut obs);
    assert!(remote_stop_chord(&obs.wireless_remote), "the observation says the chord is held");
    bridge.command(&cmd);
    assert_eq!(bridge.stats().commands_ignored, ignored + 1, "stopped: the policy's command is ignored");
    low.put(lowstate_with_stop_chord(10_003)).wait().unwrap();
    std::thread::sleep(Duration::from_millis(50));
    assert_eq!(bridge.stats().remote_stops, 1, "held, not pressed again: one stop");

    let before = received(&inbox, &keys.arm_sdk).len();
    drop(bridge);
    std::thread::sleep(Duration::from_millis(100));
    let arm = received(&inbox, &keys.arm_sdk);
    let ramp: Vec<f32> = arm[before..].iter().map(|b| LowCmd::decode(b).unwrap().motor_cmd[29].q).collect();
    assert!(ramp.len() >= 25, "a 200 ms ramp at 250 Hz, not a cut: {} samples", ramp.len());
    assert!(ramp.windows(2).all(|w| w[1] <= w[0]), "ramps down monotonically");
    assert_eq!(*ramp.last().unwrap(), 0.0, "the last arm_sdk sample says weight 0");
    let requests = received(&inbox, &keys.sport_request);
    let last = Request::decode(requests.last().unwrap()).unwrap();
    assert_eq!(last.header.identity.api_id, 7105, "walking stopped: {last:?}");
    assert_eq!(parse_set_velocity(&last.parameter).unwrap().0, [0.0; 3], "the last SetVelocity is zero");
    console.close().wait().unwrap();
    robot.close().wait().unwrap();
}

#[test]
fn a_scope_prefixes_every_key() {
    let endpoint = format!("tcp/127.0.0.1:{}", free_port());
    let robot = SessionOptions::listen_on(&endpoint).open().unwrap();
    let console = SessionOptions::connect_to(&endpoint).open().unwrap();
    let keys = Keys::new(Some("lab/g1a")).unwrap();
    let inbox: Inbox = Arc::new(Mutex::new(Vec::new()));
    let sink = Arc::clone(&inbox);
    let _all = robot
        .declare_subscriber("**")
        .callback(move |s: Sample| sink.lock().unwrap().push((s.key_expr().to_string(), vec![], Instant::now())))
        .wait()
        .unwrap();
    let bridge = ZenohRobot::start(&console, &keys, BridgeConfig::default()).unwrap();
    let low = robot.declare_publisher("lab/g1a/rt/lowstate").wait().unwrap();
    let mut obs = Observation::default();
    wait_for("scoped state", Duration::from_secs(10), || {
        low.put(lowstate(1)).wait().unwrap();
        bridge.observe(Instant::now(), &mut obs);
        obs.lowstate_age.is_some()
    });
    bridge.engage().unwrap();
    wait_for("scoped arm_sdk", Duration::from_secs(5), || !received(&inbox, "lab/g1a/rt/arm_sdk").is_empty());
    assert!(received(&inbox, "rt/arm_sdk").is_empty());
    drop(bridge);
}
