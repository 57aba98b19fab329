//! The simulated head camera as the robot's image server would send it: [`HeadCamera`] renders
//! and encodes a [`Sim`]'s view in lockstep; [`CameraPublisher`] does the same on its own
//! `sim-camera` thread for the real-time peer and puts each frame on a Zenoh key, prefixed by the
//! image server's 12-byte header (`dI`: capture time, frame id).
//!
//! The physics thread never waits on the renderer: it fills a [`Scene`] (a few dozen boxes),
//! swaps it into a one-slot mailbox and goes on. A scene the camera thread had not taken yet is
//! replaced and counted as dropped, so a slow renderer lowers the frame rate, never the physics
//! rate.

use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};
use std::sync::{Arc, Condvar, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use zenoh::Wait;
use zenoh::pubsub::Publisher;

use super::Sim;
use super::render::{JpegWriter, RenderError, Renderer, Scene};
use crate::camera::decode::HEADER_LEN;
use crate::sync::lock;

/// The image server's frame rate.
pub const CAMERA_HZ: f64 = 30.0;

/// The image server's 12-byte header: capture time (s since the epoch, f64) and frame id (u32),
/// little-endian.
pub fn frame_header(timestamp: f64, frame_id: u32) -> [u8; HEADER_LEN] {
    let mut h = [0u8; HEADER_LEN];
    h[..8].copy_from_slice(&timestamp.to_le_bytes());
    h[8..].copy_from_slice(&frame_id.to_le_bytes());
    h
}

fn unix_now() -> f64 {
    SystemTime::now().duration_since(UNIX_EPOCH).map_or(0.0, |d| d.as_secs_f64())
}

/// Renders and encodes a simulator's head view on the calling thread.
#[derive(Debug)]
pub struct HeadCamera {
    renderer: Renderer,
    scene: Scene,
    jpeg: JpegWriter,
}

impl HeadCamera {
    /// Opens the renderer.
    pub fn new() -> Result<HeadCamera, RenderError> {
        Ok(HeadCamera { renderer: Renderer::new()?, scene: Scene::default(), jpeg: JpegWriter::default() })
    }

    /// The graphics adapter in use.
    pub fn adapter(&self) -> &str {
        self.renderer.adapter()
    }

    /// The scene of the last frame.
    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    /// Renders the view now: RGBA, 640×480, top row first.
    pub fn render(&mut self, sim: &Sim) -> Result<&[u8], RenderError> {
        sim.scene(&mut self.scene);
        self.renderer.render(&self.scene)
    }

    /// Renders and encodes the view now, after `prefix` (empty, or a [`frame_header`]).
    pub fn jpeg(&mut self, sim: &Sim, prefix: &[u8]) -> Result<&[u8], RenderError> {
        sim.scene(&mut self.scene);
        let rgba = self.renderer.render(&self.scene)?;
        self.jpeg.encode(prefix, rgba)
    }
}

/// Counters of the camera thread.
#[derive(Debug, Default)]
pub struct CameraPublisherStats {
    /// Frames published.
    pub frames: AtomicU64,
    /// Scenes replaced before the camera thread took them.
    pub dropped: AtomicU64,
    /// Frames that failed to render, encode or publish.
    pub errors: AtomicU64,
    /// Render + encode time of the last frame, µs.
    pub last_frame_us: AtomicU64,
}

#[derive(Debug)]
struct Slot {
    scene: Scene,
    fresh: bool,
}

#[derive(Debug)]
struct Shared {
    slot: Mutex<Slot>,
    ready: Condvar,
    stop: AtomicBool,
    alive: AtomicBool,
    failure: Mutex<Option<String>>,
    stats: Arc<CameraPublisherStats>,
}

/// The peer's camera: a `sim-camera` thread that renders offered scenes and publishes JPEGs.
#[derive(Debug)]
pub struct CameraPublisher {
    shared: Arc<Shared>,
    spare: Scene,
    next_frame: f64,
    thread: Option<JoinHandle<()>>,
}

impl CameraPublisher {
    /// Starts the thread; it opens the renderer itself (GL contexts belong to one thread) and
    /// waits up to `startup` for it, so a machine without a graphics adapter is reported here.
    pub fn start(publisher: Publisher<'static>, startup: Duration) -> Result<CameraPublisher, RenderError> {
        let shared = Arc::new(Shared {
            slot: Mutex::new(Slot { scene: Scene::default(), fresh: false }),
            ready: Condvar::new(),
            stop: AtomicBool::new(false),
            alive: AtomicBool::new(true),
            failure: Mutex::new(None),
            stats: Arc::default(),
        });
        let (opened_tx, opened_rx) = std::sync::mpsc::sync_channel::<Result<(), RenderError>>(1);
        let thread = {
            let shared = Arc::clone(&shared);
            std::thread::Builder::new()
                .name("sim-camera".into())
                .spawn(move || {
                    let renderer = match Renderer::new() {
                        Ok(r) => {
                            let _ = opened_tx.send(Ok(()));
                            r
                        }
                        Err(e) => {
                            shared.alive.store(false, Ordering::Release);
                            let _ = opened_tx.send(Err(e));
                            return;
                        }
                    };
                    camera_loop(&shared, renderer, &publisher);
                    shared.alive.store(false, Ordering::Release);
                })
                .map_err(|e| RenderError::Readback(format!("spawning the sim-camera thread: {e}")))?
        };
        match opened_rx.recv_timeout(startup) {
            Ok(Ok(())) => {}
            Ok(Err(e)) => {
                let _ = thread.join();
                return Err(e);
            }
            Err(_) => {
                return Err(RenderError::Readback(format!("the renderer did not open within {startup:?}")));
            }
        }
        Ok(CameraPublisher { shared, spare: Scene::default(), next_frame: 0.0, thread: Some(thread) })
    }

    /// Called by the physics thread after each step: at 30 Hz of simulated time it hands the
    /// current view to the camera thread. Never blocks on rendering.
    pub fn offer(&mut self, sim: &Sim) {
        if sim.time() + 1.0 / CAMERA_HZ < self.next_frame {
            // A new episode: simulated time restarted.
            self.next_frame = sim.time();
        }
        if sim.time() + 1e-9 < self.next_frame || !self.shared.alive.load(Ordering::Acquire) {
            return;
        }
        self.next_frame = sim.time() + 1.0 / CAMERA_HZ;
        sim.scene(&mut self.spare);
        {
            let mut slot = lock(&self.shared.slot);
            std::mem::swap(&mut slot.scene, &mut self.spare);
            if slot.fresh {
                self.shared.stats.dropped.fetch_add(1, Ordering::Relaxed);
            }
            slot.fresh = true;
        }
        self.shared.ready.notify_one();
    }

    /// The counters (shared: they stay readable after the publisher moves to another thread).
    pub fn stats(&self) -> Arc<CameraPublisherStats> {
        Arc::clone(&self.shared.stats)
    }

    /// Why the camera thread stopped, if it did.
    pub fn failure(&self) -> Option<String> {
        lock(&self.shared.failure).clone()
    }
}

fn camera_loop(shared: &Shared, mut renderer: Renderer, publisher: &Publisher<'static>) {
    let mut scene = Scene::default();
    let mut jpeg = JpegWriter::default();
    let mut frame_id: u32 = 0;
    let mut consecutive_errors = 0u32;
    loop {
        {
            let mut slot = lock(&shared.slot);
            while !slot.fresh && !shared.stop.load(Ordering::Acquire) {
                slot = shared.ready.wait(slot).unwrap_or_else(std::sync::PoisonError::into_inner);
            }
            if shared.stop.load(Ordering::Acquire) {
                return;
            }
            std::mem::swap(&mut slot.scene, &mut scene);
            slot.fresh = false;
        }
        let started = Instant::now();
        let captured = unix_now();
        let result =
            renderer.render(&scene).and_then(|rgba| jpeg.encode(&frame_header(captured, frame_id), rgba)).and_then(
                |bytes| publisher.put(bytes).wait().map_err(|e| RenderError::Readback(format!("publishing: {e}"))),
            );
        match result {
            Ok(()) => {
                consecutive_errors = 0;
                frame_id = frame_id.wrapping_add(1);
                shared.stats.frames.fetch_add(1, Ordering::Relaxed);
                shared.stats.last_frame_us.store(started.elapsed().as_micros() as u64, Ordering::Relaxed);
            }
            Err(e) => {
                shared.stats.errors.fetch_add(1, Ordering::Relaxed);
                consecutive_errors += 1;
                if consecutive_errors >= 30 {
                    *lock(&shared.failure) = Some(format!("30 frames in a row failed; last: {e}"));
                    return;
                }
            }
        }
    }
}

impl Drop for CameraPublisher {
    fn drop(&mut self) {
        {
            // Under the lock, so the thread cannot miss the wake-up between its check and its wait.
            let _slot = lock(&self.shared.slot);
            self.shared.stop.store(true, Ordering::Release);
        }
        self.shared.ready.notify_all();
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
