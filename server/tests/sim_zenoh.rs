//! The simulator as a Zenoh peer against the console's bridge on loopback: the bridge reads the
//! simulated state and head camera, and its arm_sdk / SetVelocity commands move the simulated
//! robot.

#![cfg(feature = "sim")]
#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::time::{Duration, Instant};

use stageact_server::bridge::{
    ArmConfig, ArmPhase, BridgeConfig, Command, Keys, Observation, Robot, SessionOptions, ZenohRobot,
};
use stageact_server::camera::{Camera, CameraLayout, CameraSpec};
use stageact_server::sim::{DoorVariant, EpisodeParams, PeerOptions, Sim, SimPeer};

fn wait_for(what: &str, timeout: Duration, mut f: impl FnMut() -> bool) {
    let start = Instant::now();
    while !f() {
        assert!(start.elapsed() < timeout, "timed out after {timeout:?} waiting for {what}");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn the_bridge_drives_the_simulated_robot() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let sim_session = SessionOptions::listen_on(&endpoint).open().unwrap();
    let console = SessionOptions::connect_to(&endpoint).open().unwrap();
    let keys = Keys::new(Some("sim")).unwrap();
    let sim = SimPeer::start(
        &sim_session,
        &keys,
        Sim::new(EpisodeParams::from_seed(1, DoorVariant::Latched)),
        PeerOptions { camera: true, ..PeerOptions::default() },
    )
    .unwrap();
    let camera =
        Camera::start(&CameraSpec::Zenoh(keys.camera.clone()), CameraLayout::default(), Some(&console)).unwrap();
    let cfg = BridgeConfig {
        arm: ArmConfig {
            ramp_up: Duration::from_millis(300),
            ramp_down: Duration::from_millis(300),
            ..ArmConfig::default()
        },
        ..BridgeConfig::default()
    };
    let bridge = ZenohRobot::start(&console, &keys, cfg).unwrap();
    let mut obs = Observation::default();
    wait_for("the simulated state", Duration::from_secs(10), || {
        bridge.observe(Instant::now(), &mut obs);
        obs.lowstate_age.is_some() && obs.hand_age.iter().all(Option::is_some)
    });
    assert_eq!(obs.mode_machine, 5);
    assert!((obs.body_q[18] - 0.3).abs() < 0.02, "default pose: elbow bent 0.3 rad, got {}", obs.body_q[18]);
    assert_eq!(bridge.stats().lowstate.crc_errors, 0, "the simulator fills the CRC");

    // The head camera arrives as the image server sends it: JPEG 640×480 with the 12-byte header.
    wait_for("a camera frame", Duration::from_secs(20), || camera.feed().latest().is_some());
    let frame = camera.feed().latest().unwrap();
    assert_eq!((frame.width, frame.height), (640, 480));
    let captured = frame.capture_time.expect("the simulator stamps its frames");
    let now = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_secs_f64();
    assert!((now - captured).abs() < 5.0, "capture time is wall-clock time: {captured} vs {now}");
    let first_id = frame.frame_id;
    std::thread::sleep(Duration::from_millis(500));
    let later = camera.feed().latest().unwrap();
    assert!(later.frame_id >= first_id + 5, "frames keep coming: {first_id} → {}", later.frame_id);
    assert_eq!(camera.feed().stats().decode_errors, 0);

    // Lift the left arm forward through rt/arm_sdk.
    bridge.engage().unwrap();
    let mut cmd = Command { body_q: obs.body_q, ..Command::default() };
    cmd.body_q[15] = -0.8;
    let start_yaw = obs.imu.rpy[2];
    cmd.velocity = [0.0, 0.0, 0.4];
    for _ in 0..60 {
        bridge.command(&cmd);
        std::thread::sleep(Duration::from_millis(33));
    }
    bridge.observe(Instant::now(), &mut obs);
    assert_eq!(obs.arm_phase, ArmPhase::Engaged);
    assert!((obs.body_q[15] + 0.8).abs() < 0.05, "the simulated shoulder followed: {}", obs.body_q[15]);
    assert!(obs.imu.rpy[2] - start_yaw > 0.3, "the base turned: {} → {}", start_yaw, obs.imu.rpy[2]);
    assert!(bridge.stats().responses_ok > 10, "SetVelocity answered: {:?}", bridge.stats());
    assert_eq!(bridge.stats().responses_failed, 0);

    // Stop: the base stops turning; release: the arms go back to Unitree's default pose.
    bridge.stop();
    std::thread::sleep(Duration::from_millis(600));
    bridge.observe(Instant::now(), &mut obs);
    let yaw = obs.imu.rpy[2];
    std::thread::sleep(Duration::from_millis(500));
    bridge.observe(Instant::now(), &mut obs);
    assert!((obs.imu.rpy[2] - yaw).abs() < 0.02, "stopped: {yaw} → {}", obs.imu.rpy[2]);
    bridge.release();
    wait_for("release", Duration::from_secs(5), || {
        bridge.observe(Instant::now(), &mut obs);
        obs.arm_phase == ArmPhase::Released
    });
    std::thread::sleep(Duration::from_millis(500));
    bridge.observe(Instant::now(), &mut obs);
    assert!(obs.body_q[15].abs() < 0.05, "weight 0: back to the default pose, got {}", obs.body_q[15]);
    assert_eq!(sim.stats().rejected.load(std::sync::atomic::Ordering::Relaxed), 0);
    let camera_stats = sim.camera_stats().unwrap();
    assert_eq!(camera_stats.errors.load(std::sync::atomic::Ordering::Relaxed), 0);
    drop(camera);
    drop(bridge);
    drop(sim);
}
