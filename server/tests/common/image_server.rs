//! A stand-in for Unitree's image server in tests (shared through `#[path]`): a ZeroMQ PUB
//! sending one JPEG at ~30 Hz until dropped.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::thread::JoinHandle;
use std::time::Duration;

pub struct ImageServer {
    /// Where it listens, `tcp://127.0.0.1:PORT`.
    pub endpoint: String,
    stop: Arc<AtomicBool>,
    thread: Option<JoinHandle<()>>,
}

impl ImageServer {
    /// Publishes `jpeg` on `port` (0: a free one, see [`ImageServer::endpoint`]).
    pub fn start(port: u16, jpeg: Vec<u8>) -> ImageServer {
        let stop = Arc::new(AtomicBool::new(false));
        let (tx, rx) = std::sync::mpsc::sync_channel(1);
        let flag = Arc::clone(&stop);
        let thread = std::thread::Builder::new()
            .name("image-server".into())
            .spawn(move || {
                let rt = tokio::runtime::Builder::new_current_thread().enable_all().build().unwrap();
                rt.block_on(async move {
                    use zeromq::{Socket as _, SocketSend as _};
                    let mut socket = zeromq::PubSocket::new();
                    // The port may still be held for a moment after the last server closed.
                    let mut tries = 0;
                    let endpoint = loop {
                        match socket.bind(&format!("tcp://127.0.0.1:{port}")).await {
                            Ok(e) => break e,
                            Err(e) => {
                                tries += 1;
                                assert!(tries < 100, "binding the image server to {port}: {e}");
                                tokio::time::sleep(Duration::from_millis(50)).await;
                            }
                        }
                    };
                    tx.send(endpoint.to_string()).unwrap();
                    while !flag.load(Ordering::Relaxed) {
                        let _ = socket.send(zeromq::ZmqMessage::from(jpeg.clone())).await;
                        tokio::time::sleep(Duration::from_millis(33)).await;
                    }
                    let _ = socket.close().await;
                });
            })
            .unwrap();
        let endpoint = rx.recv().unwrap();
        ImageServer { endpoint, stop, thread: Some(thread) }
    }
}

impl Drop for ImageServer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
        if let Some(t) = self.thread.take() {
            let _ = t.join();
        }
    }
}
