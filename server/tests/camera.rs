//! Camera sources against local publishers: a ZeroMQ PUB socket standing in for the Unitree image
//! server (plain JPEG, then a binocular frame with the 12-byte header, then garbage), and a Zenoh
//! key carrying JPEG samples.

#![allow(clippy::unwrap_used)] // Test helpers outside #[test] functions panic on purpose.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicU8, Ordering};
use std::time::{Duration, Instant};

use stageact_server::bridge::SessionOptions;
use stageact_server::camera::{Camera, CameraFeed, CameraLayout, CameraSpec};
use zenoh::Wait;
use zeromq::{Socket, SocketSend, ZmqMessage};

/// A JPEG whose left half is red and right half blue.
fn jpeg(w: u32, h: u32) -> Vec<u8> {
    let img =
        image::RgbImage::from_fn(
            w,
            h,
            |x, _| if x >= w / 2 { image::Rgb([0, 0, 255]) } else { image::Rgb([255, 0, 0]) },
        );
    let mut out = Vec::new();
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut out, 90).encode_image(&img).unwrap();
    out
}

fn with_header(t: f64, id: u32, jpeg: &[u8]) -> Vec<u8> {
    let mut v = t.to_le_bytes().to_vec();
    v.extend(id.to_le_bytes());
    v.extend(jpeg);
    v
}

fn wait_for(what: &str, feed: &CameraFeed, mut f: impl FnMut(&CameraFeed) -> bool) {
    let start = Instant::now();
    while !f(feed) {
        assert!(
            start.elapsed() < Duration::from_secs(10),
            "timed out waiting for {what}: {:?} {:?}",
            feed.stats(),
            feed.last_error()
        );
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn image_server_over_zeromq_mono_binocular_and_garbage() {
    let phase = Arc::new(AtomicU8::new(0));
    let done = Arc::new(AtomicBool::new(false));
    let (tx, rx) = std::sync::mpsc::sync_channel::<String>(1);
    let mono = jpeg(64, 48);
    let bino = jpeg(256, 96);
    let server = {
        let (phase, done, mono, bino) = (Arc::clone(&phase), Arc::clone(&done), mono.clone(), bino.clone());
        std::thread::Builder::new()
            .name("fake-image-server".into())
            .spawn(move || {
                let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
                rt.block_on(async move {
                    let mut socket = zeromq::PubSocket::new();
                    let endpoint = socket.bind("tcp://127.0.0.1:0").await.unwrap();
                    tx.send(endpoint.to_string()).unwrap();
                    while !done.load(Ordering::Relaxed) {
                        let payload = match phase.load(Ordering::Relaxed) {
                            0 => mono.clone(),
                            1 => with_header(1_700_000_000.25, 42, &bino),
                            _ => b"definitely not a jpeg".to_vec(),
                        };
                        socket.send(ZmqMessage::from(payload)).await.unwrap();
                        tokio::time::sleep(Duration::from_millis(20)).await;
                    }
                });
            })
            .unwrap()
    };
    let endpoint = rx.recv().unwrap();
    let spec: CameraSpec = endpoint.replacen("tcp://", "zmq://", 1).parse().unwrap();
    let camera = Camera::start(&spec, CameraLayout::default(), None).unwrap();
    let feed = Arc::clone(camera.feed());

    // Plain JPEG: decoded whole, RGB, bytes kept as received, frame ids counted locally.
    wait_for("a mono frame", &feed, |f| f.latest().is_some());
    let f = feed.latest().unwrap();
    assert_eq!((f.width, f.height, f.source_size), (64, 48, (64, 48)));
    assert_eq!(f.rgb.len(), 64 * 48 * 3);
    assert!(f.rgb[0] > 200 && f.rgb[2] < 60, "red in RGB order: {:?}", &f.rgb[..3]);
    assert_eq!(&f.jpeg[..], &mono[..], "original JPEG bytes kept");
    assert_eq!(f.capture_time, None);
    let first_id = f.frame_id;
    wait_for("a second mono frame", &feed, |f| f.latest().is_some_and(|x| x.frame_id > first_id));

    // Binocular 96x256 with the header: the left eye (128 wide, red), the sender's id and time.
    phase.store(1, Ordering::Relaxed);
    wait_for("a binocular frame", &feed, |f| f.latest().is_some_and(|x| x.capture_time.is_some()));
    let f = feed.latest().unwrap();
    assert_eq!((f.width, f.height, f.source_size), (128, 96, (256, 96)));
    assert_eq!(f.frame_id, 42);
    assert_eq!(f.capture_time, Some(1_700_000_000.25));
    assert_eq!(&f.jpeg[..], &bino[..], "header stripped, JPEG intact");
    let px = |x: usize, y: usize| &f.rgb[(y * 128 + x) * 3..(y * 128 + x) * 3 + 3];
    assert!(px(127, 50)[0] > 200, "the left eye is red up to its edge: {:?}", px(127, 50));
    assert!(feed.age().unwrap() < Duration::from_secs(1));
    // The age is taken at the caller's time (the control loop's tick), not read off a clock here.
    let later = f.received + Duration::from_secs(5);
    assert_eq!(feed.age_at(later), Some(Duration::from_secs(5)));
    assert_eq!(feed.age_at(f.received), Some(Duration::ZERO));

    // Garbage: counted as decode errors, the last good frame stays.
    phase.store(2, Ordering::Relaxed);
    let errors = feed.stats().decode_errors;
    wait_for("decode errors", &feed, |f| f.stats().decode_errors > errors + 2);
    assert!(feed.last_error().unwrap().contains("not a JPEG"), "{:?}", feed.last_error());
    assert_eq!(feed.latest().unwrap().frame_id, 42);
    let s = feed.stats();
    assert_eq!(s.connects, 1);
    assert!(s.received >= s.decoded + s.decode_errors, "{s:?}");

    drop(camera); // stops its threads
    done.store(true, Ordering::Relaxed);
    server.join().unwrap();
}

#[test]
fn zenoh_key_carrying_jpeg_samples() {
    let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
    let endpoint = format!("tcp/127.0.0.1:{port}");
    let robot = SessionOptions::listen_on(&endpoint).open().unwrap();
    let console = SessionOptions::connect_to(&endpoint).open().unwrap();
    let spec: CameraSpec = "zenoh:rt/camera/head".parse().unwrap();
    let camera = Camera::start(&spec, CameraLayout::default(), Some(&console)).unwrap();
    let publisher = robot.declare_publisher("rt/camera/head").wait().unwrap();
    let frame = jpeg(80, 60);
    let feed = Arc::clone(camera.feed());
    let mut id = 0;
    wait_for("a zenoh frame", &feed, |f| {
        id += 1;
        publisher.put(with_header(12.5, id, &frame)).wait().unwrap();
        f.latest().is_some()
    });
    let f = feed.latest().unwrap();
    assert_eq!((f.width, f.height), (80, 60));
    assert_eq!(f.capture_time, Some(12.5));
    assert_eq!(&f.jpeg[..], &frame[..]);
    drop(camera);
    let e = Camera::start(&spec, CameraLayout::default(), None).unwrap_err().to_string();
    assert!(e.contains("rt/camera/head"), "{e}");
}
