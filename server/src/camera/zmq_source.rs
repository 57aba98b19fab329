//! The Unitree image server as a source: a ZeroMQ SUB socket connected to its PUB
//! (`tcp://192.168.123.164:5555` on the robot's PC2), subscribed to everything, one JPEG per
//! message (`shared/reference/g1-interface.md` §5.1).
//!
//! The `zeromq` crate is a pure-Rust ZMTP implementation on tokio, so this runs a small
//! single-threaded tokio runtime on its own `camera-zmq` thread. The socket reconnects by itself
//! after the server restarts; the first connection is retried until it succeeds or the camera
//! is dropped.

use std::sync::Arc;
use std::thread::JoinHandle;
use std::time::Duration;

use zeromq::{Socket, SocketRecv, SubSocket};

use super::{CameraError, CameraFeed};

/// How often the receive loop looks at the shutdown flag.
const POLL: Duration = Duration::from_millis(100);

/// Starts the receiver thread.
pub fn spawn(endpoint: String, feed: Arc<CameraFeed>) -> Result<JoinHandle<()>, CameraError> {
    std::thread::Builder::new()
        .name("camera-zmq".into())
        .spawn(move || {
            let rt = match tokio::runtime::Builder::new_current_thread().enable_all().build() {
                Ok(rt) => rt,
                Err(e) => return feed.set_error(format!("camera {endpoint}: starting tokio: {e}")),
            };
            rt.block_on(receive(&endpoint, &feed));
        })
        .map_err(|source| CameraError::Thread { name: "camera-zmq", source })
}

async fn receive(endpoint: &str, feed: &CameraFeed) {
    let mut socket = SubSocket::new();
    loop {
        if feed.is_shutdown() {
            return;
        }
        match tokio::time::timeout(Duration::from_secs(2), socket.connect(endpoint)).await {
            Ok(Ok(())) => break,
            Ok(Err(e)) => feed.set_error(format!("camera {endpoint}: connect: {e}")),
            Err(_) => feed.set_error(format!("camera {endpoint}: connect timed out")),
        }
        tokio::time::sleep(Duration::from_millis(500)).await;
    }
    feed.note_connect();
    if let Err(e) = socket.subscribe("").await {
        return feed.set_error(format!("camera {endpoint}: subscribe: {e}"));
    }
    while !feed.is_shutdown() {
        match tokio::time::timeout(POLL, socket.recv()).await {
            Err(_) => {}
            Ok(Ok(msg)) => {
                // One JPEG per message; a multipart message would be unusual: take its last part.
                if let Some(part) = msg.get(msg.len().saturating_sub(1)) {
                    feed.push(part.clone());
                }
            }
            Ok(Err(e)) => {
                // The peer went away; the socket reconnects in the background.
                feed.set_error(format!("camera {endpoint}: receive: {e}"));
                tokio::time::sleep(POLL).await;
            }
        }
    }
}
