//! A Zenoh key as a camera source: one JPEG per sample, optionally prefixed by the image server's
//! 12-byte header (capture time, frame id), which is how the simulator stamps its frames. The
//! subscriber callback only copies the payload into the feed's mailbox; decoding happens on the
//! `camera-decode` thread.

use std::sync::Arc;

use bytes::Bytes;
use zenoh::sample::Sample;
use zenoh::{Session, Wait};

use super::{CameraError, CameraFeed};

/// Declares the subscriber (undeclared when the returned handle drops).
pub fn subscribe(
    session: &Session,
    key: &str,
    feed: Arc<CameraFeed>,
) -> Result<zenoh::pubsub::Subscriber<()>, CameraError> {
    feed.note_connect();
    session
        .declare_subscriber(key.to_owned())
        .callback(move |sample: Sample| feed.push(Bytes::copy_from_slice(&sample.payload().to_bytes())))
        .wait()
        .map_err(|source| CameraError::Zenoh { key: key.to_owned(), source })
}
